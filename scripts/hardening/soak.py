"""``scripts/soak``: long flights through the real ``follower fly`` against a pymavlink
autopilot on loopback, in two modes. Both write their figures as JSON (below).

**Accelerated** (the default; issue 7): an hour of simulated flight, faster than real time.
The replay clip (tests/fixtures/replay_clip.y4m, 24 fps) is looped on the binary's stdin as
one Y4M stream, so its timestamps (frame index / frame rate) keep rising: ``--hours 1`` is
86 400 frames, one hour of frame time. A pymavlink autopilot on loopback (PX4, armed, OFFBOARD,
HEARTBEAT at 1 Hz) receives the setpoints; frames go out as fast as the binary takes them, but
never more than ``--window`` frames ahead of the newest setpoint received, so the loopback
socket never overflows and a missing setpoint can only mean a missing frame. The flight
recorder is on (into a temporary folder, deleted afterwards unless ``--keep``).

Printed: RSS of the process over simulated time (sampled every 2 s of wall time) and its drift
(last tenth against the first tenth after warm-up), frames fed against frames through the
core (the binary's summary) and against setpoints received, every frame's own setpoint (its
stamp is the frame's time), the longest gap between setpoint stamps in frame time (goal
<= 100 ms), the fastest command, the recorder's counters, and the speed against real time.
Frame time cannot show a stall (a frame that took a second still has its stamp 42 ms after
the last one): that is what the real-time mode is for.

**Real time** (``--realtime --minutes 10``; issue 15 item 4): the same clip, looped, written
on the binary's stdin at the clip's frame rate by the wall clock (frame k is due at
start + k / fps on ``time.monotonic``; a late frame goes out at once and the next one keeps
its own deadline, so there is no drift). The binary runs at the soak's own priority (no nice)
with ``--pace lockstep``: each frame is processed as soon as it is read, as a camera's frame
is when it arrives; the writer already sets the pace, and ``--pace realtime`` would hold an
early frame once more on the binary's clock (it is a choice, ``--pace``, for comparison).
Recorder on, as above. Measured at the autopilot stand-in on the wall clock
(``time.monotonic`` when each SET_POSITION_TARGET_LOCAL_NED is received; the kernel's receive
time, SO_TIMESTAMPNS, as a cross-check that a gap is the binary's and not the soak's):

- the setpoint stream (every setpoint, the link's keepalives included: what PX4 sees): the
  longest gap, p99, median, gaps over 100 ms and over 250 ms, the five longest with the
  time into the run they ended at;
- the frames' own setpoints (a setpoint whose stamp is a written frame's time, k * 1000 / fps
  ms rounded: the link stamps a frame's setpoint with its frame time, a keepalive with the
  newest frame's time plus the wall time since it): the same gap figures (the keepalive at
  20 Hz hides a stalled core from the stream's gaps, not from these), setpoints received
  against frames written, and the latency from the start of each frame's write to the
  receipt of its setpoint (the last receipt with that stamp: a keepalive whose stamp happens
  to equal a later frame's time can only come before that frame's own setpoint);
- RSS of ``follower`` every 2 s: start and end (mean of the first and last tenth after the
  first tenth of the frames, as in the accelerated mode), drift, peak; the process's CPU
  share; the fastest command; the binary's own summary; the writer's lateness.

It fails (exit 1, with every reason printed) when the longest gap of the stream or of the
frames' setpoints exceeds ``--max-gap-ms`` (default 250), when fewer than 99 % of the frames
written have their setpoint, when the RSS drift exceeds 4 MB (the accelerated mode's bound),
when any command exceeds 0.2 m/s, when the binary exits non-zero or the writer could not
write every frame. ``--inject-stall-ms N`` checks the soak itself: it stops the binary
(SIGSTOP) for N ms half-way through, and the soak must fail on the gap.

**JSON**: both modes write one by default, the real-time mode to
``benches/soak/soak_realtime.json``, the accelerated one to ``benches/soak/soak_accelerated.json``;
``--json PATH`` writes elsewhere, ``--no-json`` not at all. Both carry the same provenance:
mode, the command line, the git commit (``git rev-parse --short HEAD``, ``-dirty`` when
``git status --porcelain`` lists anything), CPU model, core count, load average at the start
and the end, the date (UTC), the binary's path, mtime and SHA-256, the model, and the
verdict with its reasons. benches/soak/README.md says what each figure means.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shlex
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from . import common  # noqa: E402
from .common import REPO  # noqa: E402

MAX_SPEED_MPS = 0.2  # the config's default limit: nothing above it may leave the binary
MAX_RSS_DRIFT_MB = 4.0  # last tenth against the first tenth after warm-up
MIN_SETPOINT_RATIO = 0.99  # real time: frames written that must have their own setpoint
DEFAULT_MAX_GAP_MS = 250.0
BENCH_DIR = REPO / "benches" / "soak"
DEFAULT_JSON = {"accelerated": BENCH_DIR / "soak_accelerated.json", "realtime": BENCH_DIR / "soak_realtime.json"}

_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; SCM_TIMESTAMPNS has the same value


class Autopilot:
    """PX4 stand-in on loopback: HEARTBEAT (armed, OFFBOARD) at 1 Hz, setpoints recorded compactly:
    stamp (``time_boot_ms``), ``time.monotonic`` at receipt and the kernel's receive time on the
    same clock (NaN where the kernel gave none)."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import common as mav

        self.mav = mav
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, 33, 8 << 20)  # SO_RCVBUFFORCE (root)
        except OSError:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError:
            pass
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.peer = None
        self.tx = mav.MAVLink(self, srcSystem=7, srcComponent=1)
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.stamps = array("I")
        self.t_rx = array("d")
        self.t_kernel = array("d")
        self.max_speed = 0.0
        self.nonzero = 0
        self.newest_stamp = -1
        self.bad = 0
        self.stop = False
        self.lock = threading.Lock()
        threading.Thread(target=self._reader, daemon=True).start()
        threading.Thread(target=self._heartbeats, daemon=True).start()

    def write(self, b: bytes) -> None:
        if self.peer is not None:
            try:
                self.sock.sendto(b, self.peer)
            except OSError:
                pass

    def _heartbeats(self) -> None:
        m = self.mav
        while not self.stop:
            with self.lock:
                self.tx.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4,
                                       m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED, 6 << 16,
                                       m.MAV_STATE_ACTIVE)
            time.sleep(1.0)

    def _reader(self) -> None:
        while not self.stop:
            try:
                data, anc, _flags, addr = self.sock.recvmsg(65536, 64)
            except (socket.timeout, BlockingIOError):
                continue
            except OSError:
                return
            now = time.monotonic()
            tk = math.nan
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                    sec, nsec = struct.unpack("qq", payload[:16])
                    # The kernel's CLOCK_REALTIME receive time, moved onto the monotonic clock by
                    # its age now (no dependence on NTP steps over the run).
                    tk = now - (time.time() - (sec + nsec * 1e-9))
            self.peer = addr
            for msg in self.rx.parse_buffer(data) or []:
                if msg.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
                    if msg.get_type() == "BAD_DATA":
                        self.bad += 1
                    continue
                s = msg.time_boot_ms
                self.stamps.append(s)
                self.t_rx.append(now)
                self.t_kernel.append(tk)
                if s > self.newest_stamp:
                    self.newest_stamp = s
                v = math.sqrt(msg.vx ** 2 + msg.vy ** 2 + msg.vz ** 2)
                self.max_speed = max(self.max_speed, v)
                self.nonzero += v > 0

    def close(self) -> None:
        self.stop = True
        time.sleep(0.1)
        self.sock.close()


# ---------------------------------------------------------------------------------------------
# Shared by both modes: provenance, the binary's summary, RSS drift, the verdict, JSON.


git_commit = common.git_commit
cpu_model = common.cpu_model
_utc = common.utc_iso
_sha256 = common.sha256_file


def provenance(mode: str, argv: list[str], exe: Path, model: Path, model_name: str) -> dict:
    """What the figures were measured with. Taken before the binary starts (its mtime and hash
    are the file that ran, even if it is rebuilt meanwhile)."""
    st = exe.stat()
    return {
        "mode": mode,
        "command": "scripts/soak" + ("" if not argv else " " + shlex.join(argv)),
        "commit": git_commit(),
        "date_utc": _utc(time.time()),
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "cores_allowed": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "loadavg_start": list(os.getloadavg()),
        "soak_nice": os.nice(0),
        "binary": str(exe),
        "follower_bin_env": os.environ.get("FOLLOWER_BIN"),
        "binary_mtime_utc": _utc(st.st_mtime),
        "binary_sha256": _sha256(exe),
        "model": str(model),
        "model_name": model_name,
        "model_mtime_utc": _utc(model.stat().st_mtime) if model.is_file() else None,
        "model_sha256": _sha256(model) if model.is_file() else None,
    }


def parse_summary(out: str) -> dict:
    """The counters of ``follower fly``'s summary (stdout); -1 where a line is missing."""
    def num(pat: str, group: int = 1) -> int:
        m = re.search(pat, out)
        return int(m.group(group)) if m else -1

    d = {
        "frames": num(r"frames:\s+(\d+) \((\d+) dropped"),
        "frames_dropped_by_source": num(r"frames:\s+(\d+) \((\d+) dropped", 2),
        "setpoints_sent": num(r"setpoints sent:\s+(\d+)"),
        "setpoints_nonzero": num(r"setpoints sent:\s+\d+ \((\d+) non-zero"),
        "keepalives": num(r"setpoints sent:\s+\d+ \(\d+ non-zero, (\d+) keepalives"),
        "send_errors": num(r"messages in:\s+\d+ \(\d+ receive errors, (\d+) send errors"),
        "recorder_steps": num(r"recorder:\s+\S+ \((\d+) steps"),
        "recorder_dropped": num(r"recorder:\s+\S+ \(\d+ steps, (\d+) dropped"),
    }
    m = re.search(r"ended by:\s+(.*)", out)
    d["ended_by"] = m.group(1).strip() if m else ""
    m = re.search(r"; stopped: (.*)\)\s*$", out, re.M)
    d["recorder_stopped"] = m.group(1) if m else None
    return d


def rss_drift(samples: list[tuple[float, int, int]], fed: int) -> tuple[float, float, float]:
    """(start, end, peak) MB: start and end are the means of the first and last tenth of the
    samples taken after the first tenth of the frames (warm-up)."""
    warm = [s for s in samples if s[1] >= max(1, fed // 10)] or samples
    if not warm:
        return math.nan, math.nan, math.nan
    n10 = max(1, len(warm) // 10)
    first = sum(s[2] for s in warm[:n10]) / n10 / 1024
    last = sum(s[2] for s in warm[-n10:]) / n10 / 1024
    peak = max((s[2] for s in samples), default=0) / 1024
    return first, last, peak


def gap_stats(times: list[float], t0: float, tags: list[dict] | None = None) -> dict:
    """Gaps (ms) between consecutive receipt times (s): count, max, p99, median, mean, over 100
    and 250 ms, and the five longest with the time into the run (s from t0) each one ended (and
    the ``tags`` of the receipt that ended it, when given: one dict per time)."""
    pairs = sorted((t, i) for i, t in enumerate(times) if math.isfinite(t))
    ts = [t for t, _ in pairs]
    gaps = [(b - a) * 1000 for a, b in zip(ts, ts[1:])]
    if not gaps:
        return {"n": 0, "max": None, "p99": None, "median": None, "mean": None, "over_100": 0, "over_250": 0,
                "worst": []}
    order = sorted(range(len(gaps)), key=gaps.__getitem__, reverse=True)[:5]
    return {
        "n": len(gaps),
        "max": round(max(gaps), 3),
        "p99": round(common.pct(gaps, 0.99), 3),
        "median": round(common.pct(gaps, 0.5), 3),
        "mean": round(sum(gaps) / len(gaps), 3),
        "over_100": sum(g > 100 for g in gaps),
        "over_250": sum(g > 250 for g in gaps),
        "worst": [{"gap_ms": round(gaps[i], 3), "at_s": round(ts[i + 1] - t0, 3),
                   **(tags[pairs[i + 1][1]] if tags else {})} for i in order],
    }


def realtime_failures(r: dict, max_gap_ms: float) -> list[str]:
    """Why a real-time soak result fails (empty: it passes). ``r`` is the JSON's figures."""
    why: list[str] = []
    if r["exit_code"] != 0:
        why.append(f"follower exited with {r['exit_code']}")
    ended = r.get("binary_summary", {}).get("ended_by", "end of input")
    if ended != "end of input":
        why.append(f"follower ended by {ended or 'an unknown cause (no summary)'}, not by the end of the input"
                   + (" (something outside the soak signalled it)" if ended == "signal" else ""))
    if r["frames_written"] < r["frames_planned"]:
        why.append(f"only {r['frames_written']} of {r['frames_planned']} frames could be written")
    for key, what in (("gap_ms", "setpoint stream"), ("frame_gap_ms", "frames' own setpoints")):
        g = r[key]["max"]
        if g is None:
            why.append(f"no gaps measured in the {what} (fewer than two setpoints)")
        elif g > max_gap_ms:
            w = r[key]["worst"][0]
            by = (f"; the writer was {w['writer_late_ms']:.0f} ms late with that frame, the binary took "
                  f"{w['latency_ms']:.0f} ms" if "writer_late_ms" in w else "")
            why.append(f"longest gap of the {what} {g:.1f} ms > {max_gap_ms:g} ms "
                       f"(ended {w['at_s']:.1f} s into the run{by})")
    need = MIN_SETPOINT_RATIO * r["frames_written"]
    if r["frame_setpoints_received"] < need:
        why.append(f"{r['frame_setpoints_received']} frames' setpoints received for {r['frames_written']} frames "
                   f"written ({r['setpoint_ratio']:.4f} < {MIN_SETPOINT_RATIO})")
    d = r["rss_mb"]["drift"]
    if not (isinstance(d, (int, float)) and math.isfinite(d)):
        why.append("no RSS measured")
    elif abs(d) > MAX_RSS_DRIFT_MB:
        why.append(f"RSS drift {d:+.2f} MB beyond +-{MAX_RSS_DRIFT_MB:g} MB")
    if r["max_command_mps"] > MAX_SPEED_MPS + 1e-6:
        why.append(f"a command of {r['max_command_mps']:.4f} m/s > {MAX_SPEED_MPS} m/s")
    return why


def write_json(path: Path | None, doc: dict) -> None:
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}")


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of a live process (s), NaN when gone."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def _proc_nice(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])
    except (OSError, IndexError, ValueError):
        return None


def _start(exe: Path, cfg: Path, port: int, work: Path, extra: list[str]) -> tuple[subprocess.Popen, object]:
    env = dict(os.environ, RUST_LOG="warn", NO_COLOR="1")
    err = open(work / "fly.stderr", "wb")
    proc = subprocess.Popen([str(exe), "fly", "--config", str(cfg), "--source", "y4m:-", *extra, "--link",
                             f"udpout:127.0.0.1:{port}"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=err, env=env)
    return proc, err


def _wait_for_link(autopilot: Autopilot) -> None:
    """Until the binary has found the autopilot (its first message), then half a second more."""
    t_wait = time.monotonic()
    while autopilot.peer is None and time.monotonic() - t_wait < 30:
        time.sleep(0.05)
    time.sleep(0.5)


def _stderr_tail(work: Path, n: int = 12) -> tuple[int, list[str]]:
    try:
        lines = (work / "fly.stderr").read_text(errors="replace").splitlines()
    except OSError:
        return 0, []
    return len(lines), lines[-n:]


# ---------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="scripts/soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--realtime", action="store_true",
                    help="real-time mode: frames paced by the wall clock, gaps measured on the wall clock")
    ap.add_argument("--hours", type=float, default=1.0, help="accelerated: simulated hours (default 1)")
    ap.add_argument("--window", type=int, default=8, help="accelerated: frames in flight at most (default 8)")
    ap.add_argument("--minutes", type=float, default=10.0, help="real time: minutes of flight (default 10)")
    ap.add_argument("--seconds", type=float, help="real time: seconds of flight (instead of --minutes)")
    ap.add_argument("--max-gap-ms", type=float, default=DEFAULT_MAX_GAP_MS,
                    help=f"real time: the longest wall-clock gap allowed, of the setpoint stream and of the frames' "
                         f"own setpoints (default {DEFAULT_MAX_GAP_MS:g})")
    ap.add_argument("--pace", choices=("lockstep", "realtime"), default="lockstep",
                    help="real time: the binary's --pace (default lockstep: each frame as it arrives)")
    ap.add_argument("--inject-stall-ms", type=float, default=0.0,
                    help="real time, a self-check: SIGSTOP the binary for this long half-way through (the soak must "
                         "then fail on the gap)")
    ap.add_argument("--model", type=Path, help="ONNX model (default: the shipped one, else the Table I stand-in)")
    ap.add_argument("--clip", type=Path, default=common.CLIP)
    ap.add_argument("--json", type=Path, help="where the JSON goes (default benches/soak/soak_<mode>.json)")
    ap.add_argument("--no-json", action="store_true", help="write no JSON")
    ap.add_argument("--keep", action="store_true", help="keep the flight folder")
    args = ap.parse_args(argv)
    mode = "realtime" if args.realtime else "accelerated"
    json_path = None if args.no_json else (args.json or DEFAULT_JSON[mode])
    if json_path is not None and not json_path.is_absolute():
        json_path = Path.cwd() / json_path
    return (run_realtime if args.realtime else run_accelerated)(args, argv, json_path)


def run_accelerated(args: argparse.Namespace, argv: list[str], json_path: Path | None) -> int:
    exe = common.find_binary()
    model, model_name = (args.model.resolve(), str(args.model)) if args.model else common.default_model(REPO / "target" / "bench")
    prov = provenance("accelerated", argv, exe, model, model_name)
    header, fps, w, h, frames = common.read_y4m(args.clip)
    total = int(round(args.hours * 3600 * fps))
    work = Path(tempfile.mkdtemp(prefix="follower-soak-"))
    cfg = common.write_config(work / "follower.toml", model, work / "flights")
    autopilot = Autopilot()
    proc, err = _start(exe, cfg, autopilot.port, work, [])
    assert proc.stdin is not None
    print(f"soak: {exe} with {model_name}; {total} frames ({total / fps / 3600:.2f} h of frame time at {fps:g} fps) "
          f"from {args.clip.name} looped; window {args.window} frames; work folder {work}", flush=True)

    samples: list[tuple[float, int, int]] = []  # (wall s, frames fed, RSS KiB)
    fed = [0]
    done = threading.Event()
    t0 = time.monotonic()

    def sampler() -> None:
        while not done.is_set():
            rss, _ = common.rss_kib(proc.pid)
            if rss:
                samples.append((time.monotonic() - t0, fed[0], rss))
            done.wait(2.0)

    threading.Thread(target=sampler, daemon=True).start()
    period_ms = 1000 / fps
    proc.stdin.write(common.mono_header(w, h, fps))
    proc.stdin.flush()
    # Wait for the binary to find the autopilot before the first frame.
    _wait_for_link(autopilot)
    last_print = time.monotonic()
    try:
        for k in range(total):
            # Flow control: at most `window` frames ahead of the newest setpoint's stamp.
            limit = (k - args.window) * period_ms
            while autopilot.newest_stamp < limit - 1 and proc.poll() is None:
                time.sleep(0.0005)
            if proc.poll() is not None:
                break
            proc.stdin.write(b"FRAME\n" + frames[k % len(frames)])
            fed[0] = k + 1
            if k % 64 == 63:
                proc.stdin.flush()
            if time.monotonic() - last_print > 30:
                last_print = time.monotonic()
                rss = samples[-1][2] / 1024 if samples else float("nan")
                print(f"  {k + 1}/{total} frames ({(k + 1) / fps / 60:.1f} min of frame time) in "
                      f"{last_print - t0:.0f} s, RSS {rss:.1f} MB", flush=True)
        proc.stdin.close()
    except BrokenPipeError:
        pass
    out = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
    rc = proc.wait(60)
    wall = time.monotonic() - t0
    done.set()
    time.sleep(0.3)
    autopilot.close()
    err.close()

    summary = parse_summary(out)
    core_frames = summary["frames"]
    rec = re.search(r"recorder:\s+(\S+) \((\d+) steps, (\d+) dropped", out)
    stamps = sorted(set(autopilot.stamps))
    want = {round(k * 1000 / fps) for k in range(fed[0])}
    missing = len(want - set(stamps))
    in_range = [s for s in stamps if s <= (fed[0] - 1) * period_ms + 1]
    gaps = [b - a for a, b in zip(in_range, in_range[1:])]
    max_gap = max(gaps) if gaps else float("nan")
    first, last, peak = rss_drift(samples, fed[0])

    print()
    print("RSS over frame time:")
    step = max(1, len(samples) // 12)
    for s in samples[::step] + samples[-1:]:
        print(f"  {s[1] / fps / 60:6.1f} min  {s[2] / 1024:7.1f} MB")
    print(f"RSS: {first:.1f} MB after warm-up, {last:.1f} MB at the end ({last - first:+.2f} MB), peak {peak:.1f} MB")
    print(f"frames: {fed[0]} fed, {core_frames} through the core ({fed[0] - core_frames} lost), "
          f"{missing} without their own setpoint")
    print(f"setpoint stream: {len(autopilot.stamps)} received ({autopilot.nonzero} non-zero), longest gap "
          f"{max_gap:.1f} ms of frame time (goal <= 100 ms); fastest command {autopilot.max_speed:.4f} m/s")
    if rec:
        stopped = re.search(r"; stopped: (.*)\)\s*$", out, re.M)
        print(f"recorder: {rec.group(2)} steps written, {rec.group(3)} dropped (queue full: recording only, never "
              f"the flight){'; stopped: ' + stopped.group(1) if stopped else ''}")
    print(f"speed: {fed[0] / fps:.0f} s of frame time in {wall:.0f} s ({fed[0] / fps / wall:.1f}x real time); exit {rc}")
    why = []
    if rc != 0:
        why.append(f"follower exited with {rc}")
    if not core_frames == fed[0] == total:
        why.append(f"{total} frames planned, {fed[0]} fed, {core_frames} through the core")
    if missing:
        why.append(f"{missing} frames without their own setpoint")
    if not max_gap <= 100:
        why.append(f"longest gap {max_gap:.1f} ms of frame time > 100 ms")
    if autopilot.max_speed > MAX_SPEED_MPS + 1e-6:
        why.append(f"a command of {autopilot.max_speed:.4f} m/s > {MAX_SPEED_MPS} m/s")
    if not abs(last - first) < MAX_RSS_DRIFT_MB:
        why.append(f"RSS drift {last - first:+.2f} MB beyond +-{MAX_RSS_DRIFT_MB:g} MB")
    ok = not why
    print(f"soak: {'PASS' if ok else 'FAIL'}")
    for w_ in why:
        print(f"  fail: {w_}")

    def r3(x: float) -> float | None:
        return round(x, 3) if math.isfinite(x) else None

    step = max(1, len(samples) // 24)
    doc = {
        **prov,
        "loadavg_end": list(os.getloadavg()),
        "hours": args.hours,
        "fps": fps,
        "window": args.window,
        "clip": str(args.clip),
        "frames_planned": total,
        "frames_fed": fed[0],
        "frames_through_core": core_frames,
        "frames_without_setpoint": missing,
        "setpoints_received": len(autopilot.stamps),
        "setpoints_nonzero": autopilot.nonzero,
        "max_gap_frame_time_ms": r3(max_gap),
        "max_command_mps": round(autopilot.max_speed, 6),
        "rss_mb": {"start": r3(first), "end": r3(last), "drift": r3(last - first), "peak": r3(peak),
                   "series": [[round(s[1] / fps, 1), round(s[2] / 1024, 2)] for s in samples[::step]]},
        "rss_series_note": "[frame time s, RSS MB] every 2 s of wall time, thinned",
        "wall_s": round(wall, 2),
        "speed_x_realtime": round(fed[0] / fps / wall, 2) if wall > 0 else None,
        "exit_code": rc,
        "binary_summary": summary,
        "bounds": {"max_gap_frame_time_ms": 100, "max_command_mps": MAX_SPEED_MPS,
                   "max_rss_drift_mb": MAX_RSS_DRIFT_MB},
        "passed": ok,
        "failures": why,
    }
    write_json(json_path, doc)
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"kept {work}")
    return 0 if ok else 1


def run_realtime(args: argparse.Namespace, argv: list[str], json_path: Path | None) -> int:
    exe = common.find_binary()
    model, model_name = (args.model.resolve(), str(args.model)) if args.model else common.default_model(REPO / "target" / "bench")
    prov = provenance("realtime", argv, exe, model, model_name)
    header, fps, w, h, frames = common.read_y4m(args.clip)
    seconds = args.seconds if args.seconds is not None else args.minutes * 60
    total = max(2, int(round(seconds * fps)))
    work = Path(tempfile.mkdtemp(prefix="follower-soak-rt-"))
    cfg = common.write_config(work / "follower.toml", model, work / "flights")
    autopilot = Autopilot()
    proc, err = _start(exe, cfg, autopilot.port, work, ["--pace", args.pace])
    assert proc.stdin is not None
    print(f"soak (real time): {exe} with {model_name}; {total} frames ({total / fps / 60:.2f} min at {fps:g} fps, "
          f"paced by the wall clock) from {args.clip.name} looped; --pace {args.pace}; max gap {args.max_gap_ms:g} ms; "
          f"work folder {work}", flush=True)
    follower_nice = _proc_nice(proc.pid)
    if follower_nice:
        print(f"note: follower runs at nice {follower_nice}, not 0: the soak is meant at normal priority",
              file=sys.stderr)

    samples: list[tuple[float, int, int]] = []  # (wall s, frames written, RSS KiB)
    loads: list[float] = []
    fed = [0]
    done = threading.Event()

    def sampler() -> None:
        while not done.is_set():
            rss, _ = common.rss_kib(proc.pid)
            if rss:
                samples.append((time.monotonic(), fed[0], rss))
                loads.append(os.getloadavg()[0])
            done.wait(2.0)

    threading.Thread(target=sampler, daemon=True).start()
    proc.stdin.write(common.mono_header(w, h, fps))
    proc.stdin.flush()
    _wait_for_link(autopilot)

    t_write = array("d", bytes(8 * total))  # start of each frame's write (monotonic s)
    late = array("d", bytes(8 * total))  # write start - deadline (s)
    stamp_of = [round(k * 1000 / fps) for k in range(total)]
    cpu0 = _proc_cpu_s(proc.pid)
    t0 = time.monotonic() + 0.05
    last_print = t0
    stall_at = total // 2 if args.inject_stall_ms > 0 else -1
    stall_timer: threading.Timer | None = None
    try:
        for k in range(total):
            if k == stall_at:
                os.kill(proc.pid, signal.SIGSTOP)
                stall_timer = threading.Timer(args.inject_stall_ms / 1000, os.kill, (proc.pid, signal.SIGCONT))
                stall_timer.start()
                print(f"  stall injected: follower stopped for {args.inject_stall_ms:g} ms at frame {k}", flush=True)
            deadline = t0 + k / fps
            while True:
                d = deadline - time.monotonic()
                if d <= 0:
                    break
                time.sleep(d)
            if proc.poll() is not None:
                print(f"  follower ended at frame {k} ({time.monotonic() - t0:.1f} s), exit {proc.returncode}",
                      flush=True)
                break
            t = time.monotonic()
            proc.stdin.write(b"FRAME\n" + frames[k % len(frames)])
            proc.stdin.flush()
            t_write[k] = t
            late[k] = t - deadline
            fed[0] = k + 1
            if t - last_print > 30:
                last_print = t
                n = len(autopilot.t_rx)
                rss = samples[-1][2] / 1024 if samples else float("nan")
                print(f"  {k + 1}/{total} frames in {t - t0:.0f} s; {n} setpoints received; RSS {rss:.1f} MB; "
                      f"load {os.getloadavg()[0]:.2f}", flush=True)
        # The last frame's setpoint, then the end of the input.
        t_wait = time.monotonic()
        while fed[0] and autopilot.newest_stamp < stamp_of[fed[0] - 1] and time.monotonic() - t_wait < 2 \
                and proc.poll() is None:
            time.sleep(0.005)
        t_end = time.monotonic()
        cpu1 = _proc_cpu_s(proc.pid)
        proc.stdin.close()
    except BrokenPipeError:
        t_end = time.monotonic()
        cpu1 = math.nan
    finally:
        if stall_timer is not None:
            stall_timer.join()
    out = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
    rc = proc.wait(60)
    done.set()
    time.sleep(0.3)
    autopilot.close()
    err.close()
    load_end = list(os.getloadavg())
    written = fed[0]

    # Setpoints in the flight: from the first frame's write to the end of the input (the
    # shutdown zeros after it follow their own timetable).
    n_sp = len(autopilot.t_rx)
    t_first = t_write[0] if written else t0
    idx = [i for i in range(n_sp) if t_first <= autopilot.t_rx[i] <= t_end]
    stream_rx = [autopilot.t_rx[i] for i in idx]
    stream_kernel = [autopilot.t_kernel[i] for i in idx]
    # A frame's own setpoint: the last receipt with its stamp after its write started.
    k_of = {s: k for k, s in enumerate(stamp_of[:written])}
    frame_rx: dict[int, float] = {}
    stamp_hits = 0
    for i in range(n_sp):
        k = k_of.get(autopilot.stamps[i])
        if k is not None and autopilot.t_rx[i] >= t_write[k]:
            stamp_hits += 1
            frame_rx[k] = autopilot.t_rx[i]
    frame_ks = sorted(frame_rx)
    lat = [(frame_rx[k] - t_write[k]) * 1000 for k in frame_ks]
    # What ended each frame gap: the frame, how late the writer wrote it, how long the binary took.
    frame_tags = [{"frame": k, "writer_late_ms": round(late[k] * 1000, 3), "latency_ms": round(x, 3)}
                  for k, x in zip(frame_ks, lat)]
    lateness = [x * 1000 for x in late[:written]]
    first, last, peak = rss_drift([(s[0] - t0, s[1], s[2]) for s in samples], written)
    duration = t_end - t_first
    cpu_share = (cpu1 - cpu0) / duration if duration > 0 and math.isfinite(cpu1 - cpu0) else math.nan
    summary = parse_summary(out)
    n_err, err_tail = _stderr_tail(work)

    def r3(x: float) -> float | None:
        return round(x, 3) if isinstance(x, (int, float)) and math.isfinite(x) else None

    def dist(v: list[float]) -> dict:
        if not v:
            return {"n": 0, "median": None, "p99": None, "max": None, "over_50": 0, "over_100": 0}
        return {"n": len(v), "median": r3(common.pct(v, 0.5)), "p99": r3(common.pct(v, 0.99)), "max": r3(max(v)),
                "over_50": sum(x > 50 for x in v), "over_100": sum(x > 100 for x in v)}

    step = max(1, len(samples) // 30)
    doc = {
        **prov,
        "loadavg_end": load_end,
        "loadavg_1min_during": {"min": r3(min(loads)) if loads else None, "max": r3(max(loads)) if loads else None,
                                "mean": r3(sum(loads) / len(loads)) if loads else None},
        "minutes": round(seconds / 60, 4),
        "fps": fps,
        "pace": args.pace,
        "clip": str(args.clip),
        "follower_nice": follower_nice,
        "injected_stall_ms": args.inject_stall_ms,
        "frames_planned": total,
        "frames_written": written,
        "duration_s": r3(duration),
        "setpoints_received": len(stream_rx),
        "setpoints_received_total": n_sp,
        "frame_setpoints_received": len(frame_rx),
        "setpoint_ratio": r3(len(frame_rx) / written) if written else 0.0,
        "frame_stamp_receipts": stamp_hits,
        "gap_ms": gap_stats(stream_rx, t0),
        "gap_kernel_ms": gap_stats(stream_kernel, t0),
        "frame_gap_ms": gap_stats([frame_rx[k] for k in frame_ks], t0, frame_tags),
        "latency_ms": dist(lat),
        "writer_late_ms": dist(lateness),
        "rss_mb": {"start": r3(first), "end": r3(last), "drift": r3(last - first), "peak": r3(peak),
                   "series": [[round(s[0] - t0, 1), round(s[2] / 1024, 2)] for s in samples[::step]]},
        "rss_series_note": "[s into the run, RSS MB] sampled every 2 s, thinned",
        "load_series": [[round(s[0] - t0, 1), round(x, 2)] for s, x in list(zip(samples, loads))[::step]],
        "load_series_note": "[s into the run, 1-minute load average], with the RSS samples",
        "follower_cpu_share": r3(cpu_share),
        "max_command_mps": round(autopilot.max_speed, 6),
        "setpoints_nonzero": autopilot.nonzero,
        "exit_code": rc,
        "binary_summary": summary,
        "stderr_lines": n_err,
        "bounds": {"max_gap_ms": args.max_gap_ms, "min_setpoint_ratio": MIN_SETPOINT_RATIO,
                   "max_rss_drift_mb": MAX_RSS_DRIFT_MB, "max_command_mps": MAX_SPEED_MPS},
    }
    why = realtime_failures(doc, args.max_gap_ms)
    doc["passed"] = not why
    doc["failures"] = why

    g, fg, gk, la = doc["gap_ms"], doc["frame_gap_ms"], doc["gap_kernel_ms"], doc["latency_ms"]

    def f(x: float | None, fmt: str = "{:.1f}") -> str:
        return "-" if x is None else fmt.format(x)

    print()
    print(f"frames: {written} written of {total} in {duration:.1f} s, {len(frame_rx)} with their own setpoint "
          f"({100 * doc['setpoint_ratio']:.2f} %), {summary['frames']} through the core")
    print(f"setpoint stream (wall clock, keepalives included): {len(stream_rx)} received; gap longest "
          f"{f(g['max'])} ms, p99 {f(g['p99'])}, median {f(g['median'])}; {g['over_100']} over 100 ms, "
          f"{g['over_250']} over 250 ms (kernel receive times: longest {f(gk['max'])} ms)")
    print(f"frames' own setpoints: gap longest {f(fg['max'])} ms, p99 {f(fg['p99'])}, median {f(fg['median'])}; "
          f"{fg['over_100']} over 100 ms, {fg['over_250']} over 250 ms")
    if g["worst"]:
        print("  longest stream gaps: " + ", ".join(f"{x['gap_ms']:.0f} ms at {x['at_s']:.0f} s" for x in g["worst"]))
    if fg["worst"]:
        print("  longest frame gaps:  " + ", ".join(
            f"{x['gap_ms']:.0f} ms at {x['at_s']:.0f} s (writer {x['writer_late_ms']:.0f} ms late, binary "
            f"{x['latency_ms']:.0f} ms)" for x in fg["worst"]))
    print(f"latency (frame write -> its setpoint): median {f(la['median'])} ms, p99 {f(la['p99'])}, "
          f"max {f(la['max'])}; "
          f"writer late: p99 {f(doc['writer_late_ms']['p99'])} ms, max {f(doc['writer_late_ms']['max'])}")
    print(f"RSS: {first:.1f} MB after warm-up, {last:.1f} MB at the end ({last - first:+.2f} MB), peak {peak:.1f} MB; "
          f"follower CPU {f(None if cpu_share != cpu_share else 100 * cpu_share)} % of a core at nice {follower_nice}")
    print(f"fastest command {autopilot.max_speed:.4f} m/s ({autopilot.nonzero} non-zero setpoints); binary: "
          f"{summary['setpoints_sent']} setpoints sent, {summary['keepalives']} keepalives; recorder "
          f"{summary['recorder_steps']} steps, {summary['recorder_dropped']} dropped; exit {rc}")
    print(f"load average: {prov['loadavg_start'][0]:.2f} at the start, {load_end[0]:.2f} at the end "
          f"({prov['cores']} cores)")
    if n_err and why:
        print(f"follower stderr ({n_err} lines), last ones:")
        for line in err_tail:
            print(f"  {line}")
    print(f"soak: {'PASS' if not why else 'FAIL'}")
    for w_ in why:
        print(f"  fail: {w_}")
    write_json(json_path, doc)
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"kept {work}")
    return 0 if not why else 1


if __name__ == "__main__":
    sys.exit(main())
