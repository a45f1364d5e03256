"""``scripts/soak``: an hour of simulated flight through the real ``follower fly``, faster than
real time.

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
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import socket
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


class Autopilot:
    """PX4 stand-in on loopback: HEARTBEAT (armed, OFFBOARD) at 1 Hz, setpoints recorded compactly."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import common as mav

        self.mav = mav
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, 33, 8 << 20)  # SO_RCVBUFFORCE (root)
        except OSError:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.peer = None
        self.tx = mav.MAVLink(self, srcSystem=7, srcComponent=1)
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.stamps = array("I")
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
                data, addr = self.sock.recvfrom(65536)
            except (socket.timeout, BlockingIOError):
                continue
            except OSError:
                return
            self.peer = addr
            for msg in self.rx.parse_buffer(data) or []:
                if msg.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
                    if msg.get_type() == "BAD_DATA":
                        self.bad += 1
                    continue
                s = msg.time_boot_ms
                self.stamps.append(s)
                if s > self.newest_stamp:
                    self.newest_stamp = s
                v = math.sqrt(msg.vx ** 2 + msg.vy ** 2 + msg.vz ** 2)
                self.max_speed = max(self.max_speed, v)
                self.nonzero += v > 0

    def close(self) -> None:
        self.stop = True
        time.sleep(0.1)
        self.sock.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=1.0, help="simulated hours (default 1)")
    ap.add_argument("--model", type=Path, help="ONNX model (default: the shipped one, else the Table I stand-in)")
    ap.add_argument("--clip", type=Path, default=common.CLIP)
    ap.add_argument("--window", type=int, default=8, help="frames in flight at most (default 8)")
    ap.add_argument("--keep", action="store_true", help="keep the flight folder")
    args = ap.parse_args(argv)

    exe = common.find_binary()
    model, model_name = (args.model.resolve(), str(args.model)) if args.model else common.default_model(REPO / "target" / "bench")
    header, fps, w, h, frames = common.read_y4m(args.clip)
    total = int(round(args.hours * 3600 * fps))
    work = Path(tempfile.mkdtemp(prefix="follower-soak-"))
    cfg = common.write_config(work / "follower.toml", model, work / "flights")
    autopilot = Autopilot()
    env = dict(os.environ, RUST_LOG="warn", NO_COLOR="1")
    err = open(work / "fly.stderr", "wb")
    proc = subprocess.Popen([str(exe), "fly", "--config", str(cfg), "--source", "y4m:-", "--link",
                             f"udpout:127.0.0.1:{autopilot.port}"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=err, env=env)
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
    stamp = [round(k * 1000 / fps) for k in range(len(frames))]
    period_ms = 1000 / fps
    proc.stdin.write(common.mono_header(w, h, fps))
    proc.stdin.flush()
    # Wait for the binary to find the autopilot before the first frame.
    t_wait = time.monotonic()
    while autopilot.peer is None and time.monotonic() - t_wait < 30:
        time.sleep(0.05)
    time.sleep(0.5)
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

    m = re.search(r"frames:\s+(\d+) \((\d+) dropped", out)
    core_frames = int(m.group(1)) if m else -1
    rec = re.search(r"recorder:\s+(\S+) \((\d+) steps, (\d+) dropped", out)
    stamps = sorted(set(autopilot.stamps))
    want = {round(k * 1000 / fps) for k in range(fed[0])}
    missing = len(want - set(stamps))
    in_range = [s for s in stamps if s <= (fed[0] - 1) * period_ms + 1]
    gaps = [b - a for a, b in zip(in_range, in_range[1:])]
    max_gap = max(gaps) if gaps else float("nan")
    warm = [s for s in samples if s[1] >= max(1, fed[0] // 10)] or samples
    n10 = max(1, len(warm) // 10)
    first = sum(s[2] for s in warm[:n10]) / n10 / 1024
    last = sum(s[2] for s in warm[-n10:]) / n10 / 1024
    peak = max((s[2] for s in samples), default=0) / 1024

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
    ok = (rc == 0 and core_frames == fed[0] == total and missing == 0 and max_gap <= 100
          and autopilot.max_speed <= 0.2 + 1e-6 and abs(last - first) < 4.0)
    print(f"soak: {'PASS' if ok else 'FAIL'}")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"kept {work}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
