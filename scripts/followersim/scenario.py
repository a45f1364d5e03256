"""Scenario files: a documented TOML format, parsed strictly into typed dataclasses.

Every key, its unit and its default are documented in ``scripts/scenarios/README.md``; the
dataclasses below are the single source of the defaults (the README is checked against them by
a test). Parsing is strict: an unknown key, a wrong type, a NaN or an out-of-range value is an
error that names the key (``leader.radius_m: must be > 0, got -1``), so a typo never silently
falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

Vec3 = tuple[float, float, float]


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class CameraSpec:
    """``[camera]``: what the follower's camera sees (must match the binary's model input)."""

    width: int = 96  # pixels
    height: int = 72  # pixels
    hfov_deg: float = 37.0
    vfov_deg: float = 28.0
    noise_sigma: float = 3.0  # sensor noise, gray levels (1 sigma, per pixel per frame)
    gain: float = 1.0  # global contrast about mid-gray
    offset: float = 0.0  # global brightness, in [0, 1] units
    mount_pitch_deg: float = 0.0  # camera tilt up, degrees (passed to the binary too)


@dataclass(frozen=True)
class LeaderSpec:
    """``[leader]``: the leader's airframe look and its scripted path."""

    airframe: str = "procedural"  # procedural | greenscreen | auto
    path: str = "hover"  # hover | circle | pyramid | waypoints | random
    origin_m: Vec3 = (2.0, 0.0, -1.5)  # world NED; path offsets are relative to it
    # circle
    radius_m: float = 0.5
    period_s: float = 40.0
    plane: str = "yz"  # yz: vertical, facing the follower; xz: vertical, along the view; xy
    phase_deg: float = 0.0
    ramp_s: float = 3.0  # speed ramps up from 0 over this time (circle, random)
    # waypoints / pyramid
    waypoints_m: tuple[Vec3, ...] = ()
    speed_mps: float = 0.1
    accel_mps2: float = 0.2
    dwell_s: float = 0.0
    loop: bool = True
    base_m: float = 1.0  # pyramid: side of the square base
    apex_m: float = 0.6  # pyramid: apex height above the base
    # random
    amplitude_m: Vec3 = (0.4, 0.6, 0.3)
    max_speed_mps: float = 0.1
    min_period_s: float = 8.0
    max_period_s: float = 40.0
    # attitude and visibility
    yaw_deg: float = 0.0  # heading relative to the world (0: seen from behind)
    yaw_wobble_deg: float = 5.0  # amplitude of a slow heading wobble
    wobble_deg: float = 1.0  # random roll/pitch wobble (1 sigma) on top of the tilt from accel
    hidden: tuple[tuple[float, float], ...] = ()  # [start_s, end_s] intervals: leader absent
    # procedural airframe appearance
    prop_opacity: float = 0.45
    body_gray: float = 0.18
    arm_gray: float = 0.75
    motor_gray: float = 0.10
    prop_gray: float = 0.08
    gear_gray: float = 0.35


@dataclass(frozen=True)
class FormationSpec:
    """``[formation]``: where the follower should be, relative to the leader."""

    offset_m: Vec3 = (-2.0, 0.0, 0.0)  # body FRD, metres (the binary's control.formation_offset_m)


@dataclass(frozen=True)
class FollowerSpec:
    """``[follower]``: the follower airframe's response to velocity commands."""

    initial_error_m: Vec3 = (0.0, 0.0, 0.0)  # start offset from the formation position, world
    yaw_deg: float = 0.0  # initial heading
    tau_s: float = 0.3  # first-order lag of velocity tracking
    max_accel_mps2: float = 1.0
    latency_s: float = 0.03  # from frame exposure to the autopilot acting on its setpoint
    wind_std_mps: float = 0.02  # gust velocity, 1 sigma (Ornstein-Uhlenbeck)
    wind_tau_s: float = 2.0  # gust correlation time
    pos_noise_m: float = 0.005  # position jitter, 1 sigma (Ornstein-Uhlenbeck, 0.5 s)


@dataclass(frozen=True)
class AutopilotSpec:
    """``[autopilot]``: the emulated PX4 and the pilot's scripted mode switches."""

    system_id: int = 1
    offboard_at_s: float = 2.0  # the pilot flips to OFFBOARD here (negative: never)
    # further pilot switches: [[t_s, "mode"], ...], mode in offboard | position | hold | land
    mode_switches: tuple[tuple[float, str], ...] = ()
    offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    loss_action: str = "hold"  # COM_OBL_RC_ACT equivalent: hold | land | position
    stream_min_s: float = 1.0  # setpoint stream needed before OFFBOARD is accepted
    armed: bool = True


@dataclass(frozen=True)
class BackgroundSpec:
    """``[background]``: what is behind the leader."""

    kind: str = "auto"  # auto (lab video if present, else photo) | lab_video | photo | indoor | flat
    photo: str = "auto"  # a name in followerml.backgrounds.PHOTO_NAMES, or auto (seeded pick)
    distance_m: float = 8.0  # photo: distance of the wall the photograph hangs on
    width_m: float = 10.0  # photo: width the photograph spans on the wall
    gray: float = 0.5  # flat: gray level in [0, 1]


@dataclass(frozen=True)
class ClutterSpec:
    """``[clutter]``: moving distractors, the kinds seen in training and kinds never seen."""

    robots: int = 0  # ground robots crossing the view (training kind), at any time
    hands: float = 0.0  # passing hands per minute (training kind)
    blobs_per_s: float = 0.0  # one-frame bright/dark blobs (training kind)
    birds: int = 0  # flapping dark chevrons (never seen in training)
    balls: int = 0  # bouncing shaded balls (never seen)
    cables: int = 0  # swaying thin cables (never seen)
    flicker: float = 0.0  # lighting flicker amplitude, fraction of brightness (never seen)
    start_s: float = 0.0  # clutter appears from this time


@dataclass(frozen=True)
class MetricsSpec:
    """``[metrics]``: how the figures are computed."""

    start_s: float = -1.0  # metrics from this time; negative: offboard_at_s + settle_s
    settle_s: float = 5.0
    false_lock_m: float = 0.5  # an estimate farther than this from the truth is a false lock
    reacquire_error_m: float = 0.5  # reacquired = tracking with an estimate this close


@dataclass(frozen=True)
class Scenario:
    name: str = "unnamed"
    description: str = ""
    duration_s: float = 30.0
    fps: float = 30.0
    seed: int = 0
    camera: CameraSpec = field(default_factory=CameraSpec)
    leader: LeaderSpec = field(default_factory=LeaderSpec)
    formation: FormationSpec = field(default_factory=FormationSpec)
    follower: FollowerSpec = field(default_factory=FollowerSpec)
    autopilot: AutopilotSpec = field(default_factory=AutopilotSpec)
    background: BackgroundSpec = field(default_factory=BackgroundSpec)
    clutter: ClutterSpec = field(default_factory=ClutterSpec)
    metrics: MetricsSpec = field(default_factory=MetricsSpec)
    source: str = ""  # the file it was read from

    @property
    def n_frames(self) -> int:
        return int(round(self.duration_s * self.fps))

    def metrics_start_s(self) -> float:
        if self.metrics.start_s >= 0:
            return self.metrics.start_s
        return max(0.0, self.autopilot.offboard_at_s) + self.metrics.settle_s

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# Allowed string values (checked at load time).
CHOICES: dict[str, tuple[str, ...]] = {
    "leader.airframe": ("procedural", "greenscreen", "auto"),
    "leader.path": ("hover", "circle", "pyramid", "waypoints", "random"),
    "leader.plane": ("yz", "xz", "xy"),
    "autopilot.loss_action": ("hold", "land", "position"),
    "background.kind": ("auto", "lab_video", "photo", "indoor", "flat"),
}
MODES = ("offboard", "position", "hold", "land")


def _convert(value: Any, tp: Any, key: str) -> Any:
    """Convert a TOML value to the dataclass field type ``tp``, or raise naming ``key``."""
    origin = typing.get_origin(tp)
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{key}: expected a number, got {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise ScenarioError(f"{key}: must be finite, got {value!r}")
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{key}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise ScenarioError(f"{key}: expected an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ScenarioError(f"{key}: expected an array of {len(args)} values, got {value!r}")
        return tuple(_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    raise TypeError(f"unsupported field type {tp} for {key}")


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if k not in names or k == "source":
            raise ScenarioError(f"{key}: unknown key (see scripts/scenarios/README.md)")
        tp = hints[k]
        if dataclasses.is_dataclass(tp):
            if not isinstance(v, dict):
                raise ScenarioError(f"{key}: expected a [{key}] table")
            kwargs[k] = _build(tp, v, f"{key}.")
        else:
            kwargs[k] = _convert(v, tp, key)
    return cls(**kwargs)


def _check(s: Scenario) -> None:
    def need(cond: bool, key: str, msg: str, value: Any) -> None:
        if not cond:
            raise ScenarioError(f"{key}: {msg}, got {value!r}")

    need(s.duration_s > 0, "duration_s", "must be > 0", s.duration_s)
    need(1 <= s.fps <= 240, "fps", "must be in [1, 240]", s.fps)
    need(abs(s.fps - round(s.fps)) < 1e-9, "fps", "must be a whole number", s.fps)
    c = s.camera
    need(c.width >= 8 and c.width % 8 == 0, "camera.width", "must be a multiple of 8", c.width)
    need(c.height >= 8 and c.height % 8 == 0, "camera.height", "must be a multiple of 8", c.height)
    need(0 < c.hfov_deg < 170, "camera.hfov_deg", "must be in (0, 170)", c.hfov_deg)
    need(0 < c.vfov_deg < 170, "camera.vfov_deg", "must be in (0, 170)", c.vfov_deg)
    need(c.noise_sigma >= 0, "camera.noise_sigma", "must be >= 0", c.noise_sigma)
    need(c.gain > 0, "camera.gain", "must be > 0", c.gain)
    for key, value in (("leader.airframe", s.leader.airframe), ("leader.path", s.leader.path),
                       ("leader.plane", s.leader.plane),
                       ("autopilot.loss_action", s.autopilot.loss_action),
                       ("background.kind", s.background.kind)):
        need(value in CHOICES[key], key, f"must be one of {', '.join(CHOICES[key])}", value)
    ld = s.leader
    need(ld.radius_m > 0, "leader.radius_m", "must be > 0", ld.radius_m)
    need(ld.period_s > 0, "leader.period_s", "must be > 0", ld.period_s)
    need(ld.ramp_s >= 0, "leader.ramp_s", "must be >= 0", ld.ramp_s)
    need(ld.speed_mps > 0, "leader.speed_mps", "must be > 0", ld.speed_mps)
    need(ld.accel_mps2 > 0, "leader.accel_mps2", "must be > 0", ld.accel_mps2)
    need(ld.dwell_s >= 0, "leader.dwell_s", "must be >= 0", ld.dwell_s)
    need(ld.base_m > 0, "leader.base_m", "must be > 0", ld.base_m)
    need(ld.max_speed_mps > 0, "leader.max_speed_mps", "must be > 0", ld.max_speed_mps)
    need(0 < ld.min_period_s <= ld.max_period_s, "leader.min_period_s",
         "must be > 0 and <= leader.max_period_s", ld.min_period_s)
    need(all(a >= 0 for a in ld.amplitude_m), "leader.amplitude_m", "must be >= 0", ld.amplitude_m)
    if ld.path == "waypoints":
        need(len(ld.waypoints_m) >= 1, "leader.waypoints_m", "needs at least one waypoint",
             ld.waypoints_m)
    for i, (a, b) in enumerate(ld.hidden):
        need(0 <= a < b, f"leader.hidden[{i}]", "must be [start_s, end_s] with 0 <= start < end",
             [a, b])
    for key in ("prop_opacity", "body_gray", "arm_gray", "motor_gray", "prop_gray", "gear_gray"):
        need(0 <= getattr(ld, key) <= 1, f"leader.{key}", "must be in [0, 1]", getattr(ld, key))
    f = s.follower
    need(f.tau_s > 0, "follower.tau_s", "must be > 0", f.tau_s)
    need(f.max_accel_mps2 > 0, "follower.max_accel_mps2", "must be > 0", f.max_accel_mps2)
    need(f.latency_s >= 0, "follower.latency_s", "must be >= 0", f.latency_s)
    need(f.wind_std_mps >= 0, "follower.wind_std_mps", "must be >= 0", f.wind_std_mps)
    need(f.wind_tau_s > 0, "follower.wind_tau_s", "must be > 0", f.wind_tau_s)
    need(f.pos_noise_m >= 0, "follower.pos_noise_m", "must be >= 0", f.pos_noise_m)
    a = s.autopilot
    need(1 <= a.system_id <= 255, "autopilot.system_id", "must be in [1, 255]", a.system_id)
    need(a.offboard_loss_s > 0, "autopilot.offboard_loss_s", "must be > 0", a.offboard_loss_s)
    need(a.stream_min_s >= 0, "autopilot.stream_min_s", "must be >= 0", a.stream_min_s)
    for i, (t, mode) in enumerate(a.mode_switches):
        need(t >= 0, f"autopilot.mode_switches[{i}]", "time must be >= 0", t)
        need(mode in MODES, f"autopilot.mode_switches[{i}]", f"mode must be one of {', '.join(MODES)}",
             mode)
    b = s.background
    need(b.distance_m > 0, "background.distance_m", "must be > 0", b.distance_m)
    need(b.width_m > 0, "background.width_m", "must be > 0", b.width_m)
    need(0 <= b.gray <= 1, "background.gray", "must be in [0, 1]", b.gray)
    if b.photo != "auto":
        from followerml.backgrounds import PHOTO_NAMES

        need(b.photo in PHOTO_NAMES, "background.photo", f"must be auto or one of {', '.join(PHOTO_NAMES)}",
             b.photo)
    cl = s.clutter
    for key in ("robots", "birds", "balls", "cables"):
        need(getattr(cl, key) >= 0, f"clutter.{key}", "must be >= 0", getattr(cl, key))
    need(cl.hands >= 0, "clutter.hands", "must be >= 0", cl.hands)
    need(cl.blobs_per_s >= 0, "clutter.blobs_per_s", "must be >= 0", cl.blobs_per_s)
    need(0 <= cl.flicker < 1, "clutter.flicker", "must be in [0, 1)", cl.flicker)
    m = s.metrics
    need(m.settle_s >= 0, "metrics.settle_s", "must be >= 0", m.settle_s)
    need(m.false_lock_m > 0, "metrics.false_lock_m", "must be > 0", m.false_lock_m)
    need(m.reacquire_error_m > 0, "metrics.reacquire_error_m", "must be > 0", m.reacquire_error_m)


def _mode_switches(raw: Any, key: str) -> Any:
    # TOML arrays may not mix types in some writers' eyes; accept [[t, "mode"], ...] explicitly.
    if not isinstance(raw, list):
        raise ScenarioError(f"{key}: expected an array of [t_s, \"mode\"] pairs, got {raw!r}")
    out = []
    for i, item in enumerate(raw):
        if not (isinstance(item, list) and len(item) == 2):
            raise ScenarioError(f"{key}[{i}]: expected [t_s, \"mode\"], got {item!r}")
        out.append((_convert(item[0], float, f"{key}[{i}][0]"), _convert(item[1], str, f"{key}[{i}][1]")))
    return tuple(out)


def from_dict(data: dict[str, Any], source: str = "") -> Scenario:
    """A validated scenario from a parsed TOML table."""
    data = dict(data)
    ap = data.get("autopilot")
    switches = None
    if isinstance(ap, dict) and "mode_switches" in ap:
        ap = dict(ap)
        switches = _mode_switches(ap.pop("mode_switches"), "autopilot.mode_switches")
        data["autopilot"] = ap
    s = _build(Scenario, data, "")
    if switches is not None:
        s = dataclasses.replace(s, autopilot=dataclasses.replace(s.autopilot, mode_switches=switches))
    s = dataclasses.replace(s, source=source)
    _check(s)
    return s


def load(path: Path | str) -> Scenario:
    """Read and validate a scenario file; errors name the file and the key."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such scenario file") from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML: {e}") from None
    try:
        s = from_dict(data, source=str(p))
    except ScenarioError as e:
        raise ScenarioError(f"{p}: {e}") from None
    if "name" not in data:
        s = dataclasses.replace(s, name=p.stem)
    return s


def replace(s: Scenario, **changes: Any) -> Scenario:
    """A copy with top-level fields or ``section__key`` fields changed (for tests and tools)."""
    top = {k: v for k, v in changes.items() if "__" not in k}
    out = dataclasses.replace(s, **top)
    for k, v in changes.items():
        if "__" in k:
            sec, key = k.split("__", 1)
            out = dataclasses.replace(out, **{sec: dataclasses.replace(getattr(out, sec), **{key: v})})
    _check(out)
    return out
