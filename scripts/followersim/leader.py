"""Scripted leader paths and the leader's attitude.

Every path is a smooth function of time giving an offset (metres, world NED) from the scenario's
``leader.origin_m``; velocity and acceleration come from central differences, and the attitude
from the acceleration (a multicopter tilts to accelerate) plus a small seeded wobble:

- ``hover``: stays at the origin (the wobble and the follower's own noise still move the image);
- ``circle``: a circle of ``radius_m`` and ``period_s`` in the ``plane`` through the origin
  (``yz`` is the paper's vertical circle, facing the follower), with the angular speed ramped
  up from zero over ``ramp_s`` so the leader starts at rest;
- ``waypoints``: straight segments through ``waypoints_m`` with a trapezoidal speed profile
  (``speed_mps``, ``accel_mps2``), stopping and dwelling ``dwell_s`` at each one; optionally
  looping back to the first. Leaving and re-entering the field of view and fast manoeuvres are
  waypoint scenarios;
- ``pyramid``: the paper's pyramid-like path, a waypoint loop over a square base of side
  ``base_m`` (forward/back and left/right, so the range changes too) and an apex ``apex_m``
  above its centre: corner, apex, corner, corner, apex, corner, ...;
- ``random``: a seeded sum of sinusoids per axis (periods in [min_period_s, max_period_s],
  relative amplitudes ``amplitude_m``), scaled so the peak speed is ``max_speed_mps``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import euler_to_matrix, tilt_from_accel
from .scenario import LeaderSpec


class Path:
    """Offset from the origin (world NED, metres) as a function of time (s)."""

    def offset(self, t: float) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError


class Hover(Path):
    def offset(self, t: float) -> np.ndarray:
        return np.zeros(3)


def _ramped_phase(t: float, omega: float, ramp: float) -> float:
    """Angle whose rate rises linearly from 0 to omega over ``ramp`` seconds."""
    if t <= 0:
        return 0.0
    if ramp <= 0 or t >= ramp:
        return omega * (t - ramp / 2)
    return omega * t * t / (2 * ramp)


@dataclass
class Circle(Path):
    radius: float
    period: float
    plane: str
    phase: float
    ramp: float

    def offset(self, t: float) -> np.ndarray:
        a = self.phase + _ramped_phase(t, 2 * math.pi / self.period, self.ramp)
        # Start at the angle `phase` on the circle through the origin's side: the origin is the
        # centre, the leader starts at radius along the plane's first axis (rotated by phase).
        c, s = math.cos(a), math.sin(a)
        if self.plane == "yz":  # y right, z down: start to the right, go up first
            return np.array([0.0, self.radius * c, -self.radius * s])
        if self.plane == "xz":
            return np.array([self.radius * c, 0.0, -self.radius * s])
        return np.array([self.radius * c, self.radius * s, 0.0])


@dataclass
class _Segment:
    t0: float
    p0: np.ndarray
    p1: np.ndarray
    length: float
    t_acc: float  # time accelerating (= time braking)
    t_cruise: float
    v_peak: float
    accel: float

    @property
    def t_move(self) -> float:
        return 2 * self.t_acc + self.t_cruise

    def distance(self, tau: float) -> float:
        """Distance travelled tau seconds after the segment's start (clamped)."""
        a, ta, tc, vp = self.accel, self.t_acc, self.t_cruise, self.v_peak
        if tau <= 0:
            return 0.0
        if tau < ta:
            return 0.5 * a * tau * tau
        if tau < ta + tc:
            return 0.5 * a * ta * ta + vp * (tau - ta)
        if tau < 2 * ta + tc:
            tb = tau - ta - tc
            return 0.5 * a * ta * ta + vp * tc + vp * tb - 0.5 * a * tb * tb
        return self.length


class Waypoints(Path):
    """Trapezoidal-speed straight segments through the points, stopping at each one."""

    def __init__(self, points: list[np.ndarray], speed: float, accel: float, dwell: float,
                 loop: bool) -> None:
        pts = [np.asarray(p, float) for p in points]
        if loop and len(pts) > 1 and np.linalg.norm(pts[-1] - pts[0]) > 1e-9:
            pts = pts + [pts[0]]
        self.start = pts[0]
        self.loop = loop
        self.segments: list[_Segment] = []
        t = 0.0
        for p0, p1 in zip(pts[:-1], pts[1:]):
            length = float(np.linalg.norm(p1 - p0))
            if length < 1e-9:
                continue
            t_acc = speed / accel
            if accel * t_acc * t_acc >= length:  # triangle profile: never reaches speed
                t_acc = math.sqrt(length / accel)
                v_peak = accel * t_acc
                t_cruise = 0.0
            else:
                v_peak = speed
                t_cruise = (length - accel * t_acc * t_acc) / speed
            seg = _Segment(t, p0, p1, length, t_acc, t_cruise, v_peak, accel)
            self.segments.append(seg)
            t += seg.t_move + dwell
        self.period = t

    def offset(self, t: float) -> np.ndarray:
        if not self.segments:
            return self.start.copy()
        if self.loop and self.period > 0:
            t = t % self.period
        for seg in self.segments:
            if t < seg.t0:
                return seg.p0.copy()
            if t <= seg.t0 + seg.t_move:
                d = seg.distance(t - seg.t0)
                return seg.p0 + (seg.p1 - seg.p0) * (d / seg.length)
        return self.segments[-1].p1.copy()


def pyramid_points(base: float, apex: float) -> list[np.ndarray]:
    """The pyramid-like loop: base corners (x forward/back, y left/right) and the apex above."""
    h = base / 2
    c = [np.array([h, -h, 0.0]), np.array([h, h, 0.0]), np.array([-h, h, 0.0]),
         np.array([-h, -h, 0.0])]
    top = np.array([0.0, 0.0, -apex])
    return [np.zeros(3), c[0], top, c[1], c[2], top, c[3], c[0], np.zeros(3)]


class RandomSmooth(Path):
    def __init__(self, rng: np.random.Generator, amplitude: np.ndarray, max_speed: float,
                 min_period: float, max_period: float, ramp: float, n_terms: int = 4) -> None:
        self.freq = 1.0 / rng.uniform(min_period, max_period, (3, n_terms))
        self.phase = rng.uniform(0, 2 * math.pi, (3, n_terms))
        w = rng.uniform(0.5, 1.0, (3, n_terms))
        self.amp = w / w.sum(axis=1, keepdims=True) * np.asarray(amplitude, float)[:, None]
        self.ramp = ramp
        # Scale so the peak speed over a long window is max_speed.
        ts = np.linspace(0, 4 * max_period, 4000)
        v = np.stack([self._raw_velocity(t) for t in ts])
        peak = float(np.linalg.norm(v, axis=1).max())
        self.scale = max_speed / peak if peak > 0 else 0.0

    def _raw(self, t: float) -> np.ndarray:
        return (self.amp * (np.sin(2 * math.pi * self.freq * t + self.phase) - np.sin(self.phase))).sum(1)

    def _raw_velocity(self, t: float) -> np.ndarray:
        return (self.amp * 2 * math.pi * self.freq * np.cos(2 * math.pi * self.freq * t + self.phase)).sum(1)

    def offset(self, t: float) -> np.ndarray:
        # Time warp with a ramped rate, so the leader starts at rest.
        tw = _ramped_phase(t, 1.0, self.ramp)
        return self.scale * self._raw(tw)


def make_path(spec: LeaderSpec, rng: np.random.Generator) -> Path:
    if spec.path == "hover":
        return Hover()
    if spec.path == "circle":
        return Circle(spec.radius_m, spec.period_s, spec.plane, math.radians(spec.phase_deg),
                      spec.ramp_s)
    if spec.path == "waypoints":
        pts = [np.zeros(3)] + [np.asarray(p, float) for p in spec.waypoints_m]
        return Waypoints(pts, spec.speed_mps, spec.accel_mps2, spec.dwell_s, spec.loop)
    if spec.path == "pyramid":
        return Waypoints(pyramid_points(spec.base_m, spec.apex_m), spec.speed_mps, spec.accel_mps2,
                         spec.dwell_s, True)
    if spec.path == "random":
        return RandomSmooth(rng, np.asarray(spec.amplitude_m), spec.max_speed_mps,
                            spec.min_period_s, spec.max_period_s, spec.ramp_s)
    raise ValueError(f"unknown path {spec.path!r}")


@dataclass
class LeaderState:
    position: np.ndarray  # world NED, m (centre of the airframe's bounding box)
    velocity: np.ndarray  # m/s
    rotation: np.ndarray  # body-to-world
    hidden: bool  # absent from the image (occluded) by the scenario


class Leader:
    """The leader: path + heading + attitude from acceleration + wobble, and hidden intervals."""

    H = 1e-3  # finite-difference step, s

    def __init__(self, spec: LeaderSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self.path = make_path(spec, rng)
        self.origin = np.asarray(spec.origin_m, float)
        # Slow wobble: a few sinusoids with random phases (deterministic per seed).
        self.wob_f = rng.uniform(0.05, 0.3, (3, 3))
        self.wob_p = rng.uniform(0, 2 * math.pi, (3, 3))
        self.yaw_f = float(rng.uniform(0.02, 0.06))
        self.yaw_p = float(rng.uniform(0, 2 * math.pi))

    def position(self, t: float) -> np.ndarray:
        return self.origin + self.path.offset(t)

    def state(self, t: float) -> LeaderState:
        h = self.H
        p = self.position(t)
        pm, pp = self.position(max(0.0, t - h)), self.position(t + h)
        dt = (t + h) - max(0.0, t - h)
        v = (pp - pm) / dt
        acc = (pp - 2 * p + pm) / (h * h) if t >= h else np.zeros(3)
        sp = self.spec
        yaw = math.radians(sp.yaw_deg) + math.radians(sp.yaw_wobble_deg) * math.sin(
            2 * math.pi * self.yaw_f * t + self.yaw_p)
        roll, pitch = tilt_from_accel(acc, yaw)
        wob = math.radians(sp.wobble_deg) * np.sin(2 * math.pi * self.wob_f * t + self.wob_p).sum(1) / math.sqrt(1.5)
        r = euler_to_matrix(roll + wob[0], pitch + wob[1], yaw)
        hidden = any(a <= t < b for a, b in sp.hidden)
        return LeaderState(p, v, r, hidden)
