"""The lockstep loop: leader, camera, binary, autopilot and airframe, one frame at a time.

For frame k at sim time t_k = k / fps:

1. the pilot's scripted mode switches due by t_k are applied (OFFBOARD is refused without
   more than 1 s of setpoint stream), then the autopilot's timeouts (the COM_OF_LOSS_T
   failsafe); any mode change goes out at once as a HEARTBEAT, with a short pause
   (``MODE_CHANGE_PAUSE_S``) so the binary's reader has seen it before the frame;
2. HEARTBEAT at 1 Hz of sim time (and at least every 0.5 s of wall time), ATTITUDE when the
   binary asked for it;
3. the camera renders frame k from the true poses, and it goes to the binary's stdin;
4. the loop waits for the setpoint whose ``time_boot_ms`` is t_k in milliseconds (the frame
   clock), received after the frame was written. That one is the frame's command. Any other
   setpoint (the binary's keepalives when it thinks frames stalled, which only happens when this
   host is slow) is checked and counted, keeps the stream alive, but does not move the airframe:
   its timing depends on the host, and lockstep must not;
5. the airframe is integrated from t_k to t_k+1, acting on the command ``latency_s`` after the
   frame.

So a run is repeatable (same scenario, model and binary: same numbers) and runs as fast as the
binary and the renderer allow; ``--speed X`` paces it at X times real time instead.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import binary as binmod
from .autopilot import Event, MavlinkAutopilot, Px4Offboard, Setpoint, free_udp_port
from .dynamics import Follower
from .geometry import rot_z
from .leader import Leader
from .oracle import Oracle
from .scenario import Scenario
from .scene import CameraSim, GreenscreenLeader
from followerml.y4m import Y4mWriter


# After a mode change the HEARTBEAT goes out at once and the loop pauses this long (wall time)
# before the next frame, so the binary's reader thread has seen the new mode when that frame's
# command is decided: without it, whether the first OFFBOARD frame gets a command would depend
# on thread scheduling, and runs would not repeat.
MODE_CHANGE_PAUSE_S = 0.1


class SimError(RuntimeError):
    """The run could not go on (binary missing or dead, no MAVLink from it, ...)."""


@dataclass
class FrameRecord:
    k: int
    t: float
    mode: str
    visible: bool
    hidden: bool
    leader_world: list[float]
    follower_world: list[float]
    desired_world: list[float]  # leader + formation offset (rotated by the follower's yaw)
    leader_cam_true: list[float]
    leader_body_true: list[float]  # body FRD with the follower's full attitude
    leader_level_true: list[float]  # yaw-only frame (what a de-rotating binary estimates)
    follower_yaw: float
    mask_px: float
    cmd_body: list[float] | None  # the frame's setpoint velocity, FRD m/s (None: none came)
    cmd_accepted: bool
    wall_ms: float  # wall time this frame took (render + binary round trip)


@dataclass
class RunResult:
    scenario: Scenario
    records: list[FrameRecord]
    setpoints: list[Setpoint]
    keepalives: int
    missed_frames: int
    events: list[Event]
    statustext: list[Event]
    telemetry: list[dict[str, Any]]
    info: dict[str, Any] = field(default_factory=dict)


def _pilot_script(sc: Scenario) -> list[tuple[float, str]]:
    script = []
    if sc.autopilot.offboard_at_s >= 0:
        script.append((sc.autopilot.offboard_at_s, "offboard"))
    script += list(sc.autopilot.mode_switches)
    return sorted(script, key=lambda x: x[0])


def _stamp_ms(k: int, fps: float) -> float:
    return k * 1000.0 / fps


class _BinaryDriver:
    """The real binary on the other end of a pipe and a UDP socket."""

    def __init__(self, sc: Scenario, out_dir: Path, core: Px4Offboard, model: Path,
                 config_extra: dict[str, Any] | None, fly_args: list[str] | None) -> None:
        exe = binmod.find_binary()
        if exe is None:
            raise SimError("no follower binary: run scripts/setup.sh (or cargo build --release) first; "
                           "looked for $FOLLOWER_BIN, target/release/follower, target/debug/follower")
        if not model.is_file():
            raise SimError(f"model {model} not found (train/export it, or pass --model)")
        self.exe = exe
        port = free_udp_port()
        self.link = MavlinkAutopilot(core, port, listen=True)
        address = f"udpout:127.0.0.1:{port}"
        cfg = binmod.write_config(sc, out_dir, model, address, extra=config_extra)
        self.proc = binmod.FlyProcess(exe, cfg, address, out_dir, fly_args)
        self.out_dir = out_dir
        self.core = core
        self.seen = 0  # setpoints already looked at

    def handshake(self, timeout: float = 30.0) -> None:
        """Wait for the binary's first HEARTBEAT (so we know its address), then answer."""
        t0 = time.monotonic()
        while self.link.companion_heartbeats == 0:
            if not self.proc.alive():
                raise SimError(f"follower fly exited (code {self.proc.proc.returncode}) before talking:\n"
                               f"{self.proc.log_tail()}")
            if time.monotonic() - t0 > timeout:
                raise SimError(f"no HEARTBEAT from follower fly in {timeout:.0f} s:\n{self.proc.log_tail()}")
            self.link.poll(0.0, timeout=0.1)
        self.link.send_heartbeat(0.0)
        self.link.drain(0.0, 0.3)

    def frame(self, k: int, t: float, img: np.ndarray, writer: Y4mWriter, timeout: float) -> tuple[Setpoint | None, list[Setpoint]]:
        n0 = len(self.link.setpoints)
        try:
            writer.write(img)
        except (BrokenPipeError, OSError):
            raise SimError(f"follower fly closed its input at frame {k}:\n{self.proc.log_tail()}") from None
        want = _stamp_ms(k, writer.fps)
        deadline = time.monotonic() + timeout
        match: Setpoint | None = None
        while match is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            self.link.poll(t, timeout=min(remaining, 0.05))
            for sp in self.link.setpoints[n0:]:
                if abs(sp.time_boot_ms - want) < 1.0:
                    match = sp
                    break
            if match is None and not self.proc.alive():
                raise SimError(f"follower fly exited (code {self.proc.proc.returncode}) at frame {k}:\n"
                               f"{self.proc.log_tail()}")
        # Whatever else came in this frame: keepalives.
        self.link.poll(t, timeout=0.0)
        others = [sp for sp in self.link.setpoints[self.seen:] if sp is not match]
        self.seen = len(self.link.setpoints)
        return match, others

    def finish(self) -> tuple[int, list[dict[str, Any]]]:
        self.proc.close_input()
        t0 = time.monotonic()
        while self.proc.alive() and time.monotonic() - t0 < 10.0:
            self.link.poll(math.inf, timeout=0.05)
        rc = self.proc.stop()
        self.link.poll(math.inf, timeout=0.1)
        self.link.close()
        tel_path = binmod.find_telemetry(self.out_dir)
        telemetry = binmod.read_jsonl(tel_path) if tel_path else []
        return rc, telemetry


def run(sc: Scenario, out_dir: Path, model: Path | str | None = None, controller: str = "binary",
        speed: float = 0.0, record_frames: bool = False, progress: bool = True,
        config_extra: dict[str, Any] | None = None, fly_args: list[str] | None = None) -> RunResult:
    """Run one scenario; writes ``truth.jsonl`` (and ``frames.y4m`` if asked) into ``out_dir``.

    ``model`` is a path or ``"siamese"`` / ``"baseline"`` (default siamese); ``controller`` is
    ``"binary"`` (the real ``follower fly``) or ``"oracle"`` (ground truth, tests only).
    """
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([sc.seed, 1])
    leader = Leader(sc.leader, np.random.default_rng([sc.seed, 2]))
    camera = CameraSim(sc, np.random.default_rng([sc.seed, 3]))
    offset = np.asarray(sc.formation.offset_m, float)
    l0 = leader.state(0.0)
    yaw0 = math.radians(sc.follower.yaw_deg)
    follower = Follower.at(sc.follower, rng, l0.position + rot_z(yaw0) @ offset + np.asarray(sc.follower.initial_error_m))
    core = Px4Offboard(sc.autopilot)
    script = _pilot_script(sc)
    dt = 1.0 / sc.fps

    driver: _BinaryDriver | None = None
    oracle: Oracle | None = None
    if controller == "binary":
        model_path = binmod.resolve_model(str(model) if model else None)
        if isinstance(camera.leader, GreenscreenLeader):
            # The real quadcopter, not the procedural airframe the project config describes:
            # configure the binary for it, as its pilot would (the caller's extra still wins,
            # except that asking for the model's fitted range model means its fit on this
            # airframe when the file has one).
            own = camera.leader.leader_config(model_path)
            asked = (config_extra or {}).get("inference", {}).get("range_model")
            config_extra = binmod.merge_config(own, config_extra or {})
            if asked == "model" and own.get("inference", {}).get("range_model") == "model_greenscreen":
                config_extra["inference"]["range_model"] = "model_greenscreen"
        driver = _BinaryDriver(sc, out_dir, core, model_path, config_extra, fly_args)
    elif controller == "oracle":
        oracle = Oracle.from_config(offset)
    else:
        raise ValueError(f"unknown controller {controller!r}")

    frames_file = open(out_dir / "frames.y4m", "wb") if record_frames else None
    primary: Any = driver.proc.stdin if driver is not None else (frames_file or _Null())
    # The binary opens its source (and reads the Y4M header, for the frame rate) before its
    # link: the header goes first, then the MAVLink handshake.
    try:
        writer = Y4mWriter(_Tee(primary, frames_file if driver is not None else None),  # type: ignore[arg-type]
                           sc.camera.width, sc.camera.height, sc.fps)
        primary.flush()
        if driver is not None:
            driver.handshake()
    except BaseException:
        if driver is not None:
            driver.proc.stop()
            driver.link.close()
        raise
    truth_fh = open(out_dir / "truth.jsonl", "w")

    records: list[FrameRecord] = []
    setpoints: list[Setpoint] = []
    keepalives = 0
    missed = 0
    pending: list[tuple[float, np.ndarray, float]] = []  # (t_apply, v_world, yaw_rate)
    wall0 = time.monotonic()
    last_progress = wall0
    n = sc.n_frames
    try:
        for k in range(n):
            t = k * dt
            fw0 = time.monotonic()
            mode_before = core.mode
            while script and script[0][0] <= t + 1e-9:
                _, mode = script.pop(0)
                core.request_mode(t, mode, "pilot")
            core.update(t)
            if driver is not None:
                if core.mode != mode_before:
                    driver.link.send_heartbeat(t)
                    driver.link.drain(t, MODE_CHANGE_PAUSE_S)
                driver.link.maybe_heartbeat(t)
            fs = follower.state()
            r_wb = fs.rotation
            if driver is not None and driver.link.attitude_requested:
                driver.link.send_attitude(t, fs.euler)
            ls = leader.state(t)
            view = camera.view(fs.position, r_wb)
            img, truth = camera.frame(k, t, view, ls.position, ls.rotation, ls.hidden)
            rel = ls.position - fs.position
            body_true = r_wb.T @ rel
            level_true = rot_z(fs.yaw).T @ rel
            truth_fh.write(json.dumps({"frame": k, "t": round(t, 6), "visible": truth.visible,
                                       "leader_cam_m": [round(float(x), 5) for x in truth.leader_cam_m]
                                       if truth.visible else None}) + "\n")
            if speed > 0:
                lag = wall0 + t / speed - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
            # The command for this frame.
            sp: Setpoint | None
            if driver is not None:
                timeout = 30.0 if k == 0 else (2.0 if missed == 0 or records[-1].cmd_body is not None else 0.3)
                sp, others = driver.frame(k, t, img, writer, timeout)
                for o in others:
                    core.on_setpoint(t, o, apply=False)
                keepalives += len(others)
                setpoints.extend(others)
            else:
                writer.write(img)
                assert oracle is not None
                v = oracle.command(body_true if truth.visible else None, core.mode == "offboard")
                sp = oracle.setpoint(t, int(round(_stamp_ms(k, sc.fps))), v)
            if sp is None:
                missed += 1
            else:
                core.on_setpoint(t, sp)
                setpoints.append(sp)
            v_world, yaw_rate = core.velocity_target(fs.yaw)
            pending.append((t + sc.follower.latency_s, v_world, yaw_rate))
            # Airframe from t to t + dt.
            tt = t
            while tt < t + dt - 1e-12:
                active = [p for p in pending if p[0] <= tt + 1e-12]
                cur = active[-1] if active else (0.0, np.zeros(3), 0.0)
                nxt = [p[0] for p in pending if p[0] > tt + 1e-12]
                t_end = min([t + dt] + nxt)
                follower.step(t_end - tt, cur[1], cur[2])
                tt = t_end
            # Drop pending entries superseded by a later active one.
            while len(pending) > 1 and pending[1][0] <= t + dt + 1e-12:
                pending.pop(0)
            desired = ls.position + rot_z(fs.yaw) @ offset
            records.append(FrameRecord(
                k, t, core.mode, truth.visible, ls.hidden, _l(ls.position), _l(fs.position), _l(desired),
                _l(truth.leader_cam_m), _l(body_true), _l(level_true), fs.yaw, truth.mask_px,
                None if sp is None else _l(sp.v_body), bool(sp is not None and sp.accepted),
                (time.monotonic() - fw0) * 1000.0))
            if progress and (time.monotonic() - last_progress > 2.0 or k == n - 1):
                last_progress = time.monotonic()
                el = last_progress - wall0
                print(f"\r  {sc.name}: frame {k + 1}/{n}  sim {t + dt:6.1f} s  "
                      f"{(k + 1) / max(el, 1e-9):5.0f} fps  x{(t + dt) / max(el, 1e-9):4.1f} real time",
                      end="", file=sys.stderr, flush=True)
        if progress:
            print(file=sys.stderr)
    except BaseException:
        if driver is not None:
            try:
                driver.proc.stop()
            except Exception:
                pass
            driver.link.close()
        raise
    finally:
        truth_fh.close()
        if frames_file is not None:
            frames_file.close()

    telemetry: list[dict[str, Any]] = []
    info: dict[str, Any] = {
        "controller": controller,
        "airframe": camera.airframe,
        "background": camera.background_kind,
        "photo": getattr(camera, "photo_name", None),
        "wall_s": round(time.monotonic() - wall0, 3),
        "frames": n,
        "fps": sc.fps,
    }
    statustext: list[Event] = []
    if driver is not None:
        rc, telemetry = driver.finish()
        # Setpoints that came after the last frame (the binary's goodbye zeros).
        tail = driver.link.setpoints[driver.seen:]
        setpoints.extend(tail)
        keepalives += len(tail)
        info.update({
            "binary": str(driver.exe),
            "model": str(binmod.resolve_model(str(model) if model else None)),
            "exit_code": rc,
            "companion_heartbeats": driver.link.companion_heartbeats,
            "companion_bad_heartbeat": driver.link.companion_bad_heartbeat,
            "attitude_requested": driver.link.attitude_requested,
            "unknown_commands": driver.link.unknown_commands,
            "rx_errors": driver.link.rx_errors,
            "telemetry_frames": len(telemetry),
        })
        statustext = driver.link.statustext
    else:
        info["model"] = None
    info["refused_setpoints"] = dict(core.refused)
    return RunResult(sc, records, setpoints, keepalives, missed, list(core.events), statustext, telemetry, info)


def _l(v: Any) -> list[float]:
    return [round(float(x), 6) for x in v]


class _Null:
    def write(self, data: bytes) -> None:
        pass

    def flush(self) -> None:
        pass


class _Tee:
    """Writes to the binary's stdin and, optionally, a recording file."""

    def __init__(self, a: Any, b: Any) -> None:
        self.a, self.b = a, b

    def write(self, data: bytes) -> None:
        self.a.write(data)
        if self.b is not None:
            self.b.write(data)

    def flush(self) -> None:
        self.a.flush()
        if self.b is not None:
            self.b.flush()
