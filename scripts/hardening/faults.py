"""``scripts/faults``: fault injection against the real ``follower fly``, judged from the
autopilot's side.

The autopilot is the pymavlink PX4 stand-in of the peer tests (``tests/peer/peer.py``: HEARTBEAT
at 1 Hz, OFFBOARD only after more than 1 s of setpoint stream, every message it receives logged
with its arrival time), over UDP on loopback, with two additions from PX4's rules
(``scripts/followersim/autopilot.py``): in OFFBOARD, no setpoint for ``COM_OF_LOSS_T`` (1 s)
drops it to HOLD; and a reboot restarts its MAVLink sequence at 0 and comes back disarmed in
POSCTL. The binary reads Y4M frames at 20 fps from its stdin, of a leader 3 m ahead (so that
following means the saturated 0.2 m/s forward), through an identity network (heatmap =
luma / 255) that returns NaN everywhere whenever the top-left pixel of the frame is white: the
"model returning NaN", built here with ``onnx.helper``.

One flight takes the faults it can recover from, one after the other (each starts from steady
following and must end in it again): frame stall and resume, corrupt frames (noise, the Y4M
framing intact), the NaN model, random bytes on the link, the link dropping and returning, the
autopilot rebooting, and SIGTERM to end it. Three more runs take the faults that end a flight
or need their own disk: a truncated frame (the producer dies mid-frame), a corrupt frame header,
and the recorder's disk filling up (a 1 MiB tmpfs when ``mount`` works, else the recorder's
space cap).

For every fault, from the autopilot's side: zero velocity within 2 frame periods of the moment
the fault can be known (for the autopilot's own faults: its heartbeat timeout,
``failsafe.autopilot_timeout_s``, plus 2 periods), never a command above 0.2 m/s, recovery where
recovery is possible; and afterwards the flight recorder's files (telemetry.jsonl, events.jsonl,
frames.y4m, flight.json) must parse. A table prints fault, expected reaction, observed reaction
and time to react; the exit status is 1 if any check failed.

``--quick`` (the CI test, about 45 s): shorter phases and ``failsafe.autopilot_timeout_s = 1.5``.
The full run uses the shipped 5 s timeout and longer phases.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import common
from .common import REPO

sys.path.insert(0, str(REPO / "tests" / "peer"))
import peer as P  # noqa: E402  (tests/peer/peer.py: the pymavlink autopilot and the feeder)

PX4_HOLD = (4 << 16) | (3 << 24)
FPS = 20.0
PERIOD = 1.0 / FPS
MAX_SPEED = 0.2
SLACK_S = 0.03  # loopback, Python's reader thread and a loaded 2-core machine


# -- the NaN model ---------------------------------------------------------------------------

def nan_model(path: Path, w: int = 96, h: int = 72) -> Path:
    """heatmap = frame + 0 * sqrt(0.5 - frame[0, 0, 0, 0]): the identity while the top-left
    pixel is dark, NaN everywhere once it is white."""
    import onnx
    from onnx import TensorProto, helper

    g = helper.make_graph(
        [
            helper.make_node("Slice", ["frame", "starts", "ends"], ["corner"]),
            helper.make_node("Sub", ["half", "corner"], ["d"]),
            helper.make_node("Sqrt", ["d"], ["s"]),
            helper.make_node("Mul", ["s", "zero"], ["z"]),
            helper.make_node("Add", ["frame", "z"], ["heatmap"]),
        ],
        "nan_when_corner_white",
        [helper.make_tensor_value_info("frame", TensorProto.FLOAT, [1, 1, h, w])],
        [helper.make_tensor_value_info("heatmap", TensorProto.FLOAT, [1, 1, h, w])],
        [
            helper.make_tensor("starts", TensorProto.INT64, [4], [0, 0, 0, 0]),
            helper.make_tensor("ends", TensorProto.INT64, [4], [1, 1, 1, 1]),
            helper.make_tensor("half", TensorProto.FLOAT, [], [0.5]),
            helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]),
        ],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return path


# -- the autopilot's side ---------------------------------------------------------------------

class DropTransport(P.UdpTransport):
    """UDP on loopback that can drop everything, both ways (the radio link is gone)."""

    def __init__(self) -> None:
        super().__init__()
        self.down = False

    def write(self, b: bytes) -> None:
        if not self.down:
            super().write(b)

    def read(self) -> bytes:
        data = super().read()
        return b"" if self.down else data


class Px4(P.Autopilot):
    """The peer's PX4 with the offboard-loss failsafe and reboots."""

    def __init__(self, tr: DropTransport) -> None:
        super().__init__(tr, sysid=7, kind="px4", mode=P.PX4_OFFBOARD, armed=True)
        self.rebooting = False
        self.events: list[tuple[float, str]] = []
        self.first_seq_after_reboot: int | None = None
        threading.Thread(target=self._offboard_loss, daemon=True).start()

    def last_setpoint_t(self) -> float | None:
        for r in reversed(self.log):
            if r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                return r.t
        return None

    def _offboard_loss(self) -> None:
        while not self.stop:
            time.sleep(0.02)
            if self.mode != P.PX4_OFFBOARD or self.rebooting:
                continue
            last = self.last_setpoint_t()
            if last is not None and P.now() - last > 1.0:
                self.events.append((P.now(), "offboard loss: HOLD"))
                self.set_mode(PX4_HOLD, who="px4 failsafe")

    def reboot(self, gap_s: float) -> float:
        """Silent for ``gap_s`` (no HEARTBEAT), then back with a fresh MAVLink sequence,
        disarmed, in POSCTL. Returns the time of the last HEARTBEAT before the gap."""
        self.rebooting = True
        self.heartbeat_on = False
        time.sleep(0.03)
        last_hb = self.last_heartbeat_t or P.now()
        time.sleep(gap_s)
        with self.lock:
            self.tx = P.mav.MAVLink(self, srcSystem=self.sysid, srcComponent=1)  # sequence from 0
        self.first_seq_after_reboot = self.tx.seq
        self.armed = False
        self.mode = P.PX4_POSCTL
        self.rebooting = False
        self.heartbeat_on = True
        self.heartbeat()
        return last_hb


# -- the binary's side ----------------------------------------------------------------------

class FaultFly(P.Fly):
    """The peer's ``Fly`` with hooks: noise frames, the NaN pixel, raw bytes on stdin."""

    def __init__(self, *a, **kw) -> None:
        self.noise = False
        self.nan_pixel = False
        self.raw: list[bytes] = []
        self.close_after_raw = False
        self.written: list[tuple[float, int, str]] = []  # (time, frame index, kind)
        self.rng = random.Random(7)
        super().__init__(*a, **kw)

    def _feed(self) -> None:
        next_t = P.now()
        while not self.closed:
            if P.now() < next_t:
                time.sleep(max(0.0, min(0.005, next_t - P.now())))
                continue
            next_t += 1.0 / self.fps
            if self.stalled:
                continue
            try:
                if self.raw:
                    b = self.raw.pop(0)
                    t = P.now()
                    self.proc.stdin.write(b)
                    self.proc.stdin.flush()
                    self.written.append((t, self.frames_written, "raw"))
                    if not self.raw and self.close_after_raw:
                        self.proc.stdin.close()
                        self.written.append((P.now(), self.frames_written, "closed"))
                        self.closed = True
                    continue
                k = self.frames_written
                leader = self.scene(P.now() - self.t0)
                key = (leader, k % 4)
                frame = self.cache.get(key)
                if frame is None:
                    frame = P.render(leader, k % 4)
                    self.cache[key] = frame
                kind = "frame"
                if self.noise:
                    # Dark top-left pixel: the NaN model's trigger is a fault of its own.
                    frame = b"\x00" + bytes(self.rng.getrandbits(8) for _ in range(P.W * P.H - 1))
                    kind = "noise"
                if self.nan_pixel:
                    frame = b"\xff" + frame[1:]
                    kind = "nan"
                t = P.now()
                self.proc.stdin.write(b"FRAME\n" + frame)
                self.proc.stdin.flush()
            except (BrokenPipeError, OSError, ValueError):
                return
            self.frame_times.append(t)
            self.written.append((t, k, kind))
            self.frames_written += 1


def stamp(k: int) -> int:
    return round(k * 1000 / FPS)


# -- results ---------------------------------------------------------------------------------

@dataclass
class Row:
    fault: str
    expected: str
    observed: str = ""
    react_s: float | None = None
    ok: bool = True
    notes: list[str] = field(default_factory=list)
    frames: tuple[int, int] | None = None  # frames the fault touched, for the telemetry summary


class Report:
    def __init__(self) -> None:
        self.rows: list[Row] = []
        self.failures: list[str] = []

    def row(self, fault: str, expected: str) -> Row:
        r = Row(fault, expected)
        self.rows.append(r)
        return r

    def check(self, row: Row, what: str, ok: bool, detail: str = "") -> bool:
        line = f"{'PASS' if ok else 'FAIL'} {row.fault}: {what}" + (f" ({detail})" if detail else "")
        print(line, flush=True)
        if not ok:
            row.ok = False
            self.failures.append(line)
        return ok

    def table(self) -> str:
        heads = ("fault", "expected", "observed", "react", "")
        rows = [(r.fault, r.expected, r.observed, "-" if r.react_s is None else f"{r.react_s * 1000:.0f} ms",
                 "ok" if r.ok else "FAIL") for r in self.rows]
        widths = [min(60, max(len(h), *(len(x[i]) for x in rows))) for i, h in enumerate(heads)]

        def wrap(s: str, w: int) -> list[str]:
            out, line = [], ""
            for word in s.split(" "):
                if len(line) + len(word) + 1 > w and line:
                    out.append(line)
                    line = word
                else:
                    line = f"{line} {word}".strip()
            out.append(line)
            return out

        lines = ["  ".join(h.ljust(w) for h, w in zip(heads, widths)), "  ".join("-" * w for w in widths)]
        for x in rows:
            cells = [wrap(c, w) for c, w in zip(x, widths)]
            for j in range(max(len(c) for c in cells)):
                lines.append("  ".join((c[j] if j < len(c) else "").ljust(w) for c, w in zip(cells, widths)).rstrip())
        return "\n".join(lines)


# -- helpers ----------------------------------------------------------------------------------

def following(sps, frac: float = 0.8) -> bool:
    return bool(sps) and sum(not P.is_zero(r.msg) for r in sps) >= frac * len(sps)


def first(sps, pred, t0: float):
    return next((r for r in sps if r.t >= t0 and pred(r)), None)


def check_zero_for_good(rep: Report, row: Row, sps: list, t_fault: float) -> float | None:
    """The two checks of a fault that ends the flight: the first zero setpoint comes within
    2 frame periods of ``t_fault``, and nothing non-zero follows it. Returns the reaction
    time (s), None without a zero."""
    z = first(sps, lambda r: P.is_zero(r.msg), t_fault)
    react = None if z is None else z.t - t_fault
    rep.check(row, "zero within 2 frame periods", react is not None and react <= 2 * PERIOD + SLACK_S,
              f"{'none' if react is None else f'{react * 1000:.0f} ms'}")
    rep.check(row, "nothing non-zero after it", z is not None and all(P.is_zero(r.msg) for r in sps if r.t >= z.t))
    return react


def wait_following(ap: P.Autopilot, timeout: float) -> float | None:
    t0 = P.now()
    ok = ap.wait_for(lambda: following(ap.setpoints(P.now() - 0.4, P.now()), 0.9), timeout)
    return P.now() - t0 if ok else None


def check_recorder(rep: Report, row: Row, rec_dir: Path, expect_aligned: bool = True) -> dict:
    """The flight folder's files parse; returns counts."""
    folders = sorted(p for p in rec_dir.iterdir() if p.is_dir()) if rec_dir.is_dir() else []
    if not rep.check(row, "a flight folder was written", len(folders) == 1, f"{[f.name for f in folders]}"):
        return {}
    f = folders[0]
    info: dict = {"folder": str(f)}
    try:
        tel = [json.loads(x) for x in (f / "telemetry.jsonl").read_text().splitlines() if x.strip()]
        ev = [json.loads(x) for x in (f / "events.jsonl").read_text().splitlines() if x.strip()]
        meta = json.loads((f / "flight.json").read_text())
        b = (f / "frames.y4m").read_bytes()
        nl = b.index(b"\n")
        toks = b[:nl].decode().split(" ")
        w = int(next(t[1:] for t in toks if t.startswith("W")))
        h = int(next(t[1:] for t in toks if t.startswith("H")))
        i, nframes = nl + 1, 0
        while i < len(b):
            e = b.index(b"\n", i)
            if not b[i:e].startswith(b"FRAME"):
                raise ValueError(f"bad frame header at byte {i}")
            i = e + 1 + w * h
            if i > len(b):
                raise ValueError("a partial frame at the end")
            nframes += 1
        info.update(telemetry=len(tel), events=len(ev), frames=nframes, meta=meta)
        ok = True
        detail = f"{len(tel)} telemetry lines, {nframes} frames, {len(ev)} events"
        if expect_aligned and nframes != len(tel):
            ok = False
            detail += " (frames and telemetry differ)"
        rep.check(row, "recorder files readable", ok, detail)
    except (OSError, ValueError, json.JSONDecodeError, StopIteration) as e:
        rep.check(row, "recorder files readable", False, f"{type(e).__name__}: {e}")
    return info


class Run:
    """One ``follower fly`` against the PX4 stand-in, in its own folder."""

    def __init__(self, out: Path, name: str, model: Path, ap_timeout_s: float, recorder_extra: str = "",
                 rec_dir: Path | None = None) -> None:
        self.dir = out / name
        if self.dir.exists():
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True)
        self.rec = rec_dir or (self.dir / "flights")
        cfg = common.write_config(self.dir / "follower.toml", model, self.rec,
                                  f"[failsafe]\nautopilot_timeout_s = {ap_timeout_s}\n", recorder_extra)
        self.tr = DropTransport()
        self.ap = Px4(self.tr)
        self.fly = FaultFly(str(common.find_binary()), str(cfg), f"udpout:127.0.0.1:{self.tr.port}", self.dir, fps=FPS)
        self.fly.scene = lambda t: (0.0, 0.0, 3.0)

    def close(self) -> None:
        self.fly.kill()
        self.ap.close()

    def all_speeds_ok(self) -> tuple[bool, float]:
        sps = self.ap.setpoints()
        m = max((P.speed(r.msg) for r in sps), default=0.0)
        return m <= MAX_SPEED + 1e-6, m


# -- the faults ------------------------------------------------------------------------------

def main_flight(rep: Report, out: Path, model: Path, quick: bool, ap_timeout: float) -> None:
    run = Run(out, "main", model, ap_timeout)
    ap, fly = run.ap, run.fly
    base = rep.row("(start)", "follows a leader 3 m ahead at 0.2 m/s once the autopilot is found")
    try:
        t = wait_following(ap, 40)
        if not rep.check(base, "following", t is not None, f"{len(ap.setpoints())} setpoints"):
            base.observed = "never followed"
            return
        base.observed = f"following after {P.now() - fly.t0:.1f} s"
        hold = 1.0 if quick else 3.0

        # 1. Frame stall and resume.
        row = rep.row("frame stall, resume", "zero within 2 frame periods of the first missing frame; keepalive "
                      ">= 10 Hz while stalled; follows again on resume")
        stall_s = 1.0 if quick else 3.0
        fly.stalled = True
        time.sleep(0.01)
        t_last = fly.frame_times[-1]
        due = t_last + PERIOD
        time.sleep(stall_s)
        t_resume = P.now()
        fly.stalled = False
        sps = ap.setpoints(t_last, t_resume)
        z = first(sps, lambda r: P.is_zero(r.msg), due - PERIOD)
        react = None if z is None else z.t - due
        rep.check(row, "zero within 2 frame periods", react is not None and react <= 2 * PERIOD + SLACK_S,
                  f"{'none' if react is None else f'{react * 1000:.0f} ms after the frame was due'}")
        later = [r for r in sps if z is not None and r.t > z.t]
        rep.check(row, "zero and >= 10 Hz while stalled", bool(later) and all(P.is_zero(r.msg) for r in later)
                  and len(later) / max(1e-3, t_resume - z.t) >= 10 * 0.9, f"{len(later)} setpoints")
        rec_t = wait_following(ap, 6)
        rep.check(row, "follows again after the stall", rec_t is not None)
        row.react_s = react
        row.observed = (f"zero {'-' if react is None else f'{react * 1000:.0f} ms'} after the first missing frame, "
                        f"{len(later) / max(1e-3, t_resume - (z.t if z else t_resume)):.0f} Hz keepalive; "
                        f"following {'-' if rec_t is None else f'{rec_t:.2f} s'} after resume")
        time.sleep(hold)

        # 2. Corrupt frames (noise; the Y4M framing intact).
        row = rep.row("corrupt frames (noise)", "no command above 0.2 m/s; the filter gates or the core rejects "
                      "the noise; follows again after")
        t0 = P.now()
        k0 = fly.frames_written
        fly.noise = True
        time.sleep(1.0)
        fly.noise = False
        k1 = fly.frames_written
        t1 = P.now()
        ok_speed, vmax = run.all_speeds_ok()
        rep.check(row, "never above 0.2 m/s", ok_speed, f"max {vmax:.3f}")
        rec_t = wait_following(ap, 6)
        rep.check(row, "follows again after the noise", rec_t is not None)
        row.notes.append(f"noise frames {k0}..{k1 - 1}")
        nz = sum(not P.is_zero(r.msg) for r in ap.setpoints(t0, t1))
        row.observed = (f"{k1 - k0} noise frames, {nz} non-zero setpoints during them (all <= 0.2); following "
                        f"{'-' if rec_t is None else f'{rec_t:.2f} s'} after")
        row.frames = (k0, k1)
        time.sleep(hold)

        # 3. The model returns NaN.
        row = rep.row("model returns NaN", "frame refused (non-finite heatmap): zero for that very frame; "
                      "follows again when the model is sane")
        n_before = len(fly.written)
        fly.nan_pixel = True
        while not any(kind == "nan" for (_, _, kind) in fly.written[n_before:]):
            time.sleep(0.005)
        k_nan = min(k for (_, k, kind) in fly.written[n_before:] if kind == "nan")
        t_nan = next(tw for (tw, k, kind) in fly.written if k == k_nan)
        time.sleep(0.5)
        fly.nan_pixel = False
        k_end = fly.frames_written
        time.sleep(0.1)
        sps = ap.setpoints(t_nan, P.now())
        # A frame's own setpoint: the last one with its stamp (a keepalive of the frame before
        # may carry the same stamp, and arrives first).
        def own_of(k: int):
            return next((r for r in reversed(sps) if r.msg.time_boot_ms == stamp(k)), None)

        own = own_of(k_nan)
        rep.check(row, "the NaN frame's own setpoint is zero", own is not None and P.is_zero(own.msg),
                  "missing" if own is None else f"v = ({own.msg.vx:.3f}, {own.msg.vy:.3f}, {own.msg.vz:.3f})")
        # From the first NaN frame's own setpoint on (a keepalive just before it, stamped with the
        # previous frame's time plus the wait, still carries the previous frame's command).
        nan_sps = [r for r in sps if own is not None and r.t >= own.t and r.msg.time_boot_ms < stamp(k_end)]
        own_each = [own_of(k) for k in range(k_nan, k_end)]
        rep.check(row, "zero for every NaN frame", bool(nan_sps) and all(P.is_zero(r.msg) for r in nan_sps)
                  and all(r is not None and P.is_zero(r.msg) for r in own_each),
                  f"{len(nan_sps)} setpoints, {sum(r is not None for r in own_each)}/{k_end - k_nan} frames' own")
        rec_t = wait_following(ap, 6)
        rep.check(row, "follows again", rec_t is not None)
        row.react_s = None if own is None else own.t - t_nan
        row.observed = (f"{k_end - k_nan} NaN frames, all zero, the first one's own setpoint "
                        f"{'-' if own is None else f'{(own.t - t_nan) * 1000:.0f} ms'} after it was written; following "
                        f"{'-' if rec_t is None else f'{rec_t:.2f} s'} after")
        row.frames = (k_nan, k_end)
        time.sleep(hold)

        # 4. Random bytes on the link.
        row = rep.row("random bytes on the link", "keeps following: stream >= 10 Hz, autopilot never lost, "
                      "<= 0.2 m/s")
        rng = random.Random(11)
        valid = ap.tx.heartbeat_encode(2, 12, 129, P.PX4_OFFBOARD, 4).pack(ap.tx)
        t0 = P.now()
        sent = 0
        while P.now() - t0 < (2.0 if quick else 5.0):
            if rng.random() < 0.25:
                ap.raw(valid[:rng.randrange(1, len(valid))])
            else:
                b = P.random_bytes(rng.randrange(1, 300), rng)
                ap.raw(b)
                sent += len(b)
            time.sleep(0.01)
        t1 = P.now()
        during = ap.setpoints(t0, t1)
        rate = len(during) / (t1 - t0)
        rep.check(row, "keeps following", following(during, 0.9), f"{sum(not P.is_zero(r.msg) for r in during)}/{len(during)}")
        rep.check(row, "stream >= 10 Hz", rate >= 10, f"{rate:.1f} Hz")
        rep.check(row, "autopilot never lost", not any("autopilot lost" in x for x in ap.texts()))
        row.observed = f"{sent} random bytes in {t1 - t0:.1f} s: followed throughout, {rate:.0f} Hz stream"
        time.sleep(hold)

        # 5. The link drops and returns.
        row = rep.row("link drop, return", f"binary: autopilot lost after {ap_timeout:g} s, zero; PX4: HOLD after "
                      "1 s without setpoints; on return zero (HOLD) until the pilot re-engages, then follows")
        drop_s = ap_timeout + (0.6 if quick else 2.0)
        t_drop = P.now()
        run.tr.down = True
        time.sleep(drop_s)
        run.tr.down = False
        t_back = P.now()
        ap.heartbeat()  # PX4 in HOLD says so at once
        time.sleep(1.3)
        back = ap.setpoints(t_back, P.now())
        z = first(back, lambda r: True, t_back)
        rep.check(row, "PX4 fell back to HOLD during the drop", any("HOLD" in e for _, e in ap.events))
        rep.check(row, "first setpoint after the return is zero", z is not None and P.is_zero(z.msg),
                  "none" if z is None else f"{(z.t - t_back) * 1000:.0f} ms after the return")
        rep.check(row, "zero while HOLD", bool(back) and all(P.is_zero(r.msg) for r in back), f"{len(back)} setpoints")
        ap.set_mode(P.PX4_OFFBOARD, who="pilot")
        t_eng = P.now()
        rec_t = wait_following(ap, 6)
        rep.check(row, "follows again once the pilot re-engages", rec_t is not None)
        row.react_s = None if z is None else z.t - t_back
        row.observed = (f"dropped {drop_s:.1f} s; PX4 HOLD; after the return zero "
                        f"({'-' if z is None else f'first setpoint {(z.t - t_back) * 1000:.0f} ms'} after it); "
                        f"following {'-' if rec_t is None else f'{rec_t:.2f} s'} after the pilot's switch")
        del t_drop, t_eng
        time.sleep(hold)

        # 6. The autopilot reboots.
        row = rep.row("autopilot reboot", f"zero within {ap_timeout:g} s (heartbeat timeout) + 2 frame periods of the "
                      "last HEARTBEAT; zero while disarmed / POSCTL after it; follows once re-armed and in OFFBOARD")
        gap = ap_timeout + (0.8 if quick else 3.0)
        t_gap = P.now()
        last_hb = ap.reboot(gap)
        t_up = P.now()
        sps = ap.setpoints(last_hb, t_up)
        z = first(sps, lambda r: P.is_zero(r.msg), last_hb)
        react = None if z is None else z.t - last_hb
        rep.check(row, "zero after the heartbeat timeout", react is not None and react <= ap_timeout + 2 * PERIOD + 0.25,
                  f"{'none' if react is None else f'{react:.2f} s after the last HEARTBEAT'}")
        after_zero = [r for r in sps if z is not None and r.t >= z.t]
        rep.check(row, "zero until the autopilot is back", all(P.is_zero(r.msg) for r in after_zero), f"{len(after_zero)}")
        time.sleep(1.0)
        rep.check(row, "zero while disarmed in POSCTL", all(P.is_zero(r.msg) for r in ap.setpoints(t_up, P.now())))
        rep.check(row, "the autopilot's sequence restarted", ap.first_seq_after_reboot == 0, f"{ap.first_seq_after_reboot}")
        ap.armed = True
        ap.heartbeat()
        time.sleep(1.2)
        ap.set_mode(P.PX4_OFFBOARD, who="pilot")
        rec_t = wait_following(ap, 6)
        rep.check(row, "follows again after re-arm and OFFBOARD", rec_t is not None)
        found = sum(x.startswith("autopilot found") for x in ap.texts())
        rep.check(row, "STATUSTEXT 'autopilot found' again", found >= 2, f"{found}")
        row.react_s = None if react is None else react - ap_timeout
        row.observed = (f"silent {gap:.1f} s: zero {'-' if react is None else f'{react:.2f} s'} after the last HEARTBEAT "
                        f"(react column: after the {ap_timeout:g} s timeout); zero while disarmed; following "
                        f"{'-' if rec_t is None else f'{rec_t:.2f} s'} after OFFBOARD")
        del t_gap
        time.sleep(hold)

        # 7. SIGTERM mid-flight.
        row = rep.row("SIGTERM mid-flight", "zero within 2 frame periods, nothing non-zero after it, exit 0, "
                      "recorder flushed and readable")
        rep.check(row, "following before the signal", following(ap.setpoints(P.now() - 0.5, P.now()), 0.9))
        t_sig = P.now()
        fly.proc.send_signal(signal.SIGTERM)
        rc = fly.wait(10)
        time.sleep(0.2)
        sps = ap.setpoints(t_sig, P.now())
        react = check_zero_for_good(rep, row, sps, t_sig)
        rep.check(row, "exit 0", rc == 0, f"{rc}")
        row.react_s = react
        row.observed = f"zero {'-' if react is None else f'{react * 1000:.0f} ms'} after the signal, exit {rc}"

        ok, vmax = run.all_speeds_ok()
        rep.check(base, "never above 0.2 m/s in the whole flight", ok, f"max {vmax:.4f} m/s over {len(ap.setpoints())}")
        info = check_recorder(rep, row, run.rec)
        if info:
            # What the core said about the noise and NaN frames (the flight recorder's telemetry).
            tel = [json.loads(x) for x in (Path(info["folder"]) / "telemetry.jsonl").read_text().splitlines() if x.strip()]
            by_frame = {t["frame"]: t for t in tel}
            for r in rep.rows:
                fr = r.frames
                if not fr:
                    continue
                lines = [by_frame[k] for k in range(*fr) if k in by_frame]
                refusals = sorted({str(t.get("refused")) for t in lines if t.get("refused")})
                rejections = sorted({str(t.get("rejected")) for t in lines if t.get("rejected")})
                states = sorted({t.get("track") for t in lines})
                det = sum(bool(t.get("detected")) for t in lines)
                r.observed += (f"; core: {len(lines)} frames, {det} detections, refusals {refusals or '-'}, "
                               f"rejections {rejections or '-'}, track {states}")
                if r.fault == "model returns NaN":
                    rep.check(r, "every NaN frame refused as non-finite",
                              bool(lines) and all(t.get("refused") == "non_finite_heatmap" for t in lines),
                              f"{refusals}")
    finally:
        run.close()


def truncated_run(rep: Report, out: Path, model: Path, ap_timeout: float, header: bool) -> None:
    name = "corrupt frame header" if header else "truncated frame"
    run = Run(out, "header" if header else "truncated", model, ap_timeout)
    ap, fly = run.ap, run.fly
    row = rep.row(name, "the stream cannot be resynchronised: zero within 2 frame periods, exit 1 (source error), "
                  "recorder readable" if not header else
                  "a corrupt Y4M file: zero within 2 frame periods, exit 1 (source error), recorder readable")
    try:
        t = wait_following(ap, 40)
        if not rep.check(row, "following first", t is not None):
            return
        frame = P.render((0.0, 0.0, 3.0), 0)
        if header:
            fly.raw = [b"FRAME Xt=nan\n" + frame]
            fly.close_after_raw = False
        else:
            fly.raw = [b"FRAME\n" + frame[: len(frame) // 2]]
            fly.close_after_raw = True
        while fly.raw:
            time.sleep(0.005)
        t_fault = next(tw for (tw, k, kind) in reversed(fly.written) if kind in ("closed", "raw"))
        rc = fly.wait(10)
        time.sleep(0.2)
        sps = ap.setpoints(t_fault, P.now())
        react = check_zero_for_good(rep, row, sps, t_fault)
        rep.check(row, "exit 1", rc == 1, f"{rc}")
        log = fly.log()
        why = next((ln for ln in log.splitlines() if "frame source failed" in ln), "")
        rep.check(row, "the log names the fault", ("truncated" in why) if not header else ("Xt" in why or "corrupt" in why),
                  why[-120:])
        ok, vmax = run.all_speeds_ok()
        rep.check(row, "never above 0.2 m/s", ok, f"max {vmax:.3f}")
        row.react_s = react
        row.observed = f"zero {'-' if react is None else f'{react * 1000:.0f} ms'} after the bad bytes, exit {rc}"
        check_recorder(rep, row, run.rec)
    finally:
        run.close()


def disk_full_run(rep: Report, out: Path, model: Path, ap_timeout: float, quick: bool) -> None:
    mnt = out / "tmpfs"
    mnt.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                             capture_output=True).returncode == 0
    how = "a 1 MiB tmpfs" if mounted else "recorder.max_total_mb = 1 (mount failed)"
    row = rep.row("recorder disk full", f"({how}) recording stops cleanly, the flight goes on (following, stream "
                  ">= 10 Hz), every recorder file readable")
    run = Run(out, "diskfull", model, ap_timeout, recorder_extra="" if mounted else "max_total_mb = 1.0\n",
              rec_dir=(mnt / "flights") if mounted else None)
    ap, fly = run.ap, run.fly
    try:
        t = wait_following(ap, 40)
        if not rep.check(row, "following first", t is not None):
            return
        t0 = P.now()
        time.sleep(9.0 if quick else 20.0)
        t1 = P.now()
        sps = ap.setpoints(t0, t1)
        rate = len(sps) / (t1 - t0)
        rep.check(row, "follows throughout", following(sps, 0.95), f"{sum(not P.is_zero(r.msg) for r in sps)}/{len(sps)}")
        rep.check(row, "stream >= 10 Hz", rate >= 10, f"{rate:.1f} Hz")
        fly.close_input()
        rc = fly.wait(10)
        rep.check(row, "exit 0", rc == 0, f"{rc}")
        log = fly.log()
        stopped = next((ln for ln in log.splitlines() if "flight recorder stopped" in ln), "")
        rep.check(row, "the recorder said it stopped", bool(stopped), stopped[-140:])
        info = check_recorder(rep, row, run.rec, expect_aligned=False)
        if info:
            rep.check(row, "frames and telemetry aligned within one step",
                      abs(info["frames"] - info["telemetry"]) <= 1, f"{info['frames']} vs {info['telemetry']}")
        row.observed = (f"{stopped.split('flight recorder stopped:')[-1].strip()[:70] if stopped else 'recorder did not stop'}; "
                        f"followed at {rate:.0f} Hz throughout; "
                        f"{info.get('telemetry', '?')} steps recorded")
    finally:
        run.close()
        if mounted:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/faults", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the short CI version (about 45 s)")
    ap.add_argument("--out", type=Path, help="keep the runs' folders here (default: a temporary folder)")
    ap.add_argument("--only", choices=["main", "truncated", "header", "diskfull"], action="append")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="follower-faults-"))
    out.mkdir(parents=True, exist_ok=True)
    model = nan_model(out / "nan_when_corner_white.onnx")
    ap_timeout = 1.5 if args.quick else 5.0
    print(f"follower fly: {common.find_binary()}; runs in {out}; autopilot timeout {ap_timeout} s; {FPS:g} fps")
    rep = Report()
    t0 = time.monotonic()
    only = set(args.only or ["main", "truncated", "header", "diskfull"])
    if "main" in only:
        main_flight(rep, out, model, args.quick, ap_timeout)
    if "truncated" in only:
        truncated_run(rep, out, model, ap_timeout, header=False)
    if "header" in only:
        truncated_run(rep, out, model, ap_timeout, header=True)
    if "diskfull" in only:
        disk_full_run(rep, out, model, ap_timeout, args.quick)
    print()
    print(rep.table())
    print()
    n = len(rep.rows)
    bad = sum(not r.ok for r in rep.rows)
    print(f"faults: {n - bad} passed, {bad} failed ({time.monotonic() - t0:.0f} s; folders in {out})")
    for f in rep.failures:
        print(f"  {f}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
