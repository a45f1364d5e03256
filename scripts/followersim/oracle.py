"""A stand-in for the binary that uses ground truth: for testing the simulator itself.

It applies the flight core's control law (issue 3) to the *true* leader position: setpoint =
leader (body FRD) + formation offset, command = gain * setpoint, zero inside the dead zone,
saturated at the speed limit, zero while the leader is not visible or the autopilot is not in
OFFBOARD, and it streams like the binary (one setpoint per frame, frame 8, mask 3527, stamped
with the frame time). Figures measured with it are the floor set by the airframe dynamics and
the control law alone; they are never reported as the product's figures.

The gains are the binary's: :meth:`Oracle.from_config` reads ``[control]`` of the project's
config/follower.toml (the binary's defaults where a key is absent), and the dead zone is open
as in ``control.rs`` (zero when the distance is below the radius).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from followerml import flightbin

from .autopilot import MASK_VELOCITY, MAV_FRAME_BODY_NED, Setpoint


@dataclass
class Oracle:
    offset_m: np.ndarray
    gain_per_s: float = 0.5
    dead_zone_diameter_m: float = 0.16
    max_speed_mps: float = 0.2

    @classmethod
    def from_config(cls, offset_m: np.ndarray, control: Mapping[str, Any] | None = None) -> "Oracle":
        """With the gains of a ``[control]`` table (default: the project config's)."""
        c = flightbin.project_config().get("control", {}) if control is None else control
        d = cls(np.asarray(offset_m, float))
        return cls(d.offset_m, float(c.get("gain_per_s", d.gain_per_s)),
                   float(c.get("dead_zone_diameter_m", d.dead_zone_diameter_m)),
                   float(c.get("max_speed_mps", d.max_speed_mps)))

    def command(self, leader_body_m: np.ndarray | None, in_control: bool) -> np.ndarray:
        if leader_body_m is None or not in_control:
            return np.zeros(3)
        e = np.asarray(leader_body_m, float) + self.offset_m
        if not np.linalg.norm(e) >= self.dead_zone_diameter_m / 2:  # below the radius, or NaN
            return np.zeros(3)
        v = self.gain_per_s * e
        n = float(np.linalg.norm(v))
        if n > self.max_speed_mps:
            v *= self.max_speed_mps / n
        return v

    def setpoint(self, t: float, k_ms: int, v: np.ndarray) -> Setpoint:
        return Setpoint(t, k_ms, MAV_FRAME_BODY_NED, MASK_VELOCITY, v.astype(np.float32).astype(float), 0.0, True)
