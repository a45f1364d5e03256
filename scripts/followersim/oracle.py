"""A stand-in for the binary that uses ground truth: for testing the simulator itself.

It applies the flight core's control law (issue 3) to the *true* leader position: setpoint =
leader (body FRD) + formation offset, command = gain * setpoint, zero inside the dead zone,
saturated at the speed limit, zero while the leader is not visible or the autopilot is not in
OFFBOARD, and it streams like the binary (one setpoint per frame, frame 8, mask 3527, stamped
with the frame time). Figures measured with it are the floor set by the airframe dynamics and
the control law alone; they are never reported as the product's figures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .autopilot import MASK_VELOCITY, MAV_FRAME_BODY_NED, Setpoint


@dataclass
class Oracle:
    offset_m: np.ndarray
    gain_per_s: float = 0.5
    dead_zone_diameter_m: float = 0.16
    max_speed_mps: float = 0.2

    def command(self, leader_body_m: np.ndarray | None, in_control: bool) -> np.ndarray:
        if leader_body_m is None or not in_control:
            return np.zeros(3)
        e = np.asarray(leader_body_m, float) + self.offset_m
        if np.linalg.norm(e) <= self.dead_zone_diameter_m / 2:
            return np.zeros(3)
        v = self.gain_per_s * e
        n = float(np.linalg.norm(v))
        if n > self.max_speed_mps:
            v *= self.max_speed_mps / n
        return v

    def setpoint(self, t: float, k_ms: int, v: np.ndarray) -> Setpoint:
        return Setpoint(t, k_ms, MAV_FRAME_BODY_NED, MASK_VELOCITY, v.astype(np.float32).astype(float), 0.0, True)
