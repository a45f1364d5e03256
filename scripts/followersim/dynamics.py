"""The follower airframe: how it obeys (imperfectly) the autopilot's velocity target.

A multicopter under PX4's velocity controller is modelled as

- velocity tracking with a first-order lag ``tau_s`` toward the target velocity (world NED), with
  the acceleration clipped to ``max_accel_mps2`` in norm;
- wind: an Ornstein-Uhlenbeck gust velocity (``wind_std_mps``, ``wind_tau_s``) added to the
  ground velocity, which the velocity loop does not see;
- position noise: a small Ornstein-Uhlenbeck jitter (``pos_noise_m``, 0.5 s) on top of the
  integrated position (vibration, estimator noise of a real vehicle);
- attitude: the tilt that produces the commanded acceleration (``geometry.tilt_from_accel``),
  and the yaw integrated from a yaw-rate setpoint when the binary sends one (mask 1479).

It is integrated with a fixed sub-step (``SUBSTEPS`` per frame) so that results do not depend on
how fast the host runs. All noise comes from the generator it is given (seeded by the scenario).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import euler_to_matrix, tilt_from_accel
from .scenario import FollowerSpec

POS_NOISE_TAU_S = 0.5
SUBSTEPS = 10


@dataclass
class FollowerState:
    position: np.ndarray  # world NED, metres (including the jitter)
    velocity: np.ndarray  # world NED, m/s (ground velocity, including wind)
    accel: np.ndarray  # world NED, m/s^2 (commanded by the velocity loop)
    yaw: float  # radians
    yaw_rate: float  # rad/s

    @property
    def rotation(self) -> np.ndarray:
        roll, pitch = tilt_from_accel(self.accel, self.yaw)
        return euler_to_matrix(roll, pitch, self.yaw)

    @property
    def euler(self) -> tuple[float, float, float]:
        roll, pitch = tilt_from_accel(self.accel, self.yaw)
        return roll, pitch, self.yaw


@dataclass
class Follower:
    spec: FollowerSpec
    rng: np.random.Generator
    p_nom: np.ndarray  # integrated position, without jitter
    v_air: np.ndarray = field(default_factory=lambda: np.zeros(3))  # velocity-loop state
    wind: np.ndarray = field(default_factory=lambda: np.zeros(3))
    jitter: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    yaw_rate: float = 0.0

    @classmethod
    def at(cls, spec: FollowerSpec, rng: np.random.Generator, position: np.ndarray) -> "Follower":
        f = cls(spec, rng, np.asarray(position, float).copy(), yaw=math.radians(spec.yaw_deg))
        if spec.wind_std_mps > 0:
            f.wind = rng.normal(0, spec.wind_std_mps, 3) * np.array([1.0, 1.0, 0.5])
        return f

    def state(self) -> FollowerState:
        return FollowerState(self.p_nom + self.jitter, self.v_air + self.wind, self.accel.copy(),
                             self.yaw, self.yaw_rate)

    def step(self, dt: float, v_target: np.ndarray, yaw_rate_target: float = 0.0) -> None:
        """Advance ``dt`` seconds tracking the world-frame velocity target."""
        s = self.spec
        h = dt / SUBSTEPS
        for _ in range(SUBSTEPS):
            a = (np.asarray(v_target, float) - self.v_air) / s.tau_s
            n = float(np.linalg.norm(a))
            if n > s.max_accel_mps2:
                a *= s.max_accel_mps2 / n
            self.accel = a
            self.v_air = self.v_air + a * h
            self.yaw_rate = float(yaw_rate_target)
            self.yaw = (self.yaw + self.yaw_rate * h + math.pi) % (2 * math.pi) - math.pi
            self.p_nom = self.p_nom + (self.v_air + self.wind) * h
            if s.wind_std_mps > 0:
                k = h / s.wind_tau_s
                self.wind = self.wind * (1 - k) + self.rng.normal(0, 1, 3) * (
                    s.wind_std_mps * math.sqrt(2 * k)) * np.array([1.0, 1.0, 0.5])
            if s.pos_noise_m > 0:
                k = h / POS_NOISE_TAU_S
                self.jitter = self.jitter * (1 - k) + self.rng.normal(0, 1, 3) * (
                    s.pos_noise_m * math.sqrt(2 * k))
