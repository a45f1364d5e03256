"""An independent peer for the `follower fly` tests: pymavlink plays the autopilot, and this
module also runs the binary and feeds it Y4M frames on stdin.

Nothing here comes from the Rust side: the messages are packed and parsed by pymavlink, the
frames are drawn here from the contract's camera geometry, so the tests check the binary from
the outside, as an autopilot and a camera would see it.

- `UdpTransport` / `TcpTransport` / `SerialTransport`: bytes to and from the binary (UDP or
  TCP on loopback; a serial port, the far end of a `socat` pseudo-terminal pair).
- `Autopilot`: a PX4 or ArduPilot Copter stand-in. It sends HEARTBEAT at 1 Hz (armed flag,
  mode), obeys `MAV_CMD_DO_SET_MODE` like PX4 (OFFBOARD only after more than 1 s of setpoint
  stream) when allowed, answers COMMAND_LONG with COMMAND_ACK, signs with a key if given, and
  logs every message it receives (parsed without signature checks, so even a message signed
  with another key can be inspected; a second parser with the peer's key counts good and bad
  signatures).
- `Fly`: the binary, `follower fly --source y4m:- ...`, with a feeder thread that writes frames
  at a fixed rate from a scene (leader position in the camera frame, or None), and can stall.
- `Checks`: named assertions; the script exits non-zero if any fails.
"""

from __future__ import annotations

import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from pymavlink.dialects.v20 import common as mav

PX4_POSCTL = 3 << 16
PX4_OFFBOARD = 6 << 16
AP_LOITER = 5
AP_GUIDED = 4
CUSTOM = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED

# Camera geometry and leader size: the config defaults (contract.md).
W, H = 96, 72
FX = (W / 2) / math.tan(math.radians(37.0) / 2)
FY = (H / 2) / math.tan(math.radians(28.0) / 2)
LEADER_AREA_M2 = 0.50 * 0.15 * 0.344


def now() -> float:
    return time.monotonic()


# -- transports ------------------------------------------------------------------------------

class UdpTransport:
    """Listens on 127.0.0.1:port; replies to whoever sent last (the binary's `udpout`)."""

    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.peer: Optional[tuple] = None

    def write(self, b: bytes) -> None:
        if self.peer is not None:
            try:
                self.sock.sendto(b, self.peer)
            except OSError:
                pass

    def read(self) -> bytes:
        try:
            data, addr = self.sock.recvfrom(65536)
        except (socket.timeout, BlockingIOError):
            return b""
        self.peer = addr
        return data

    def ready(self) -> bool:
        return self.peer is not None

    def close(self) -> None:
        self.sock.close()


class TcpTransport:
    """Listens on 127.0.0.1:port and takes one connection (the binary's `tcpout`); records when
    the binary's end of the stream closed (`closed_t`: EOF or reset)."""

    def __init__(self, port: int = 0) -> None:
        self.srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", port))
        self.srv.listen(1)
        self.srv.settimeout(0.05)
        self.port = self.srv.getsockname()[1]
        self.conn: Optional[socket.socket] = None
        self.closed_t: Optional[float] = None
        self.lock = threading.Lock()

    def write(self, b: bytes) -> None:
        if self.conn is not None and self.closed_t is None:
            try:
                with self.lock:
                    self.conn.sendall(b)
            except OSError:
                pass

    def read(self) -> bytes:
        if self.conn is None:
            try:
                conn, _ = self.srv.accept()
            except (socket.timeout, BlockingIOError):
                return b""
            conn.settimeout(0.05)
            self.conn = conn
            return b""
        if self.closed_t is not None:
            time.sleep(0.05)
            return b""
        try:
            data = self.conn.recv(65536)
        except socket.timeout:
            return b""
        except OSError:
            data = b""
        if not data:
            self.closed_t = now()
        return data

    def ready(self) -> bool:
        return self.conn is not None and self.closed_t is None

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self.srv.close()


class SerialTransport:
    """A serial port (here the autopilot's end of a socat pty pair)."""

    def __init__(self, path: str, baud: int = 115200) -> None:
        import serial  # pyserial

        self.ser = serial.Serial(path, baud, timeout=0.05)
        self.lock = threading.Lock()

    def write(self, b: bytes) -> None:
        with self.lock:
            self.ser.write(b)

    def read(self) -> bytes:
        return self.ser.read(4096)

    def ready(self) -> bool:
        return True

    def close(self) -> None:
        self.ser.close()


class SocatPair:
    """`socat` pseudo-terminal pair: `a` for the binary, `b` for the peer."""

    def __init__(self, folder: Path) -> None:
        self.a = str(folder / "companion.pty")
        self.b = str(folder / "autopilot.pty")
        self.proc = subprocess.Popen(
            ["socat", f"pty,raw,echo=0,link={self.a}", f"pty,raw,echo=0,link={self.b}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t0 = now()
        while not (os.path.exists(self.a) and os.path.exists(self.b)):
            if now() - t0 > 5 or self.proc.poll() is not None:
                raise RuntimeError("socat did not create the pty pair")
            time.sleep(0.02)

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(2)
        except subprocess.TimeoutExpired:
            self.proc.kill()


# -- the autopilot ----------------------------------------------------------------------------

@dataclass
class Rx:
    t: float
    msg: object


class Autopilot:
    def __init__(self, transport, sysid: int = 7, kind: str = "px4", key: Optional[bytes] = None,
                 verify_key: Optional[bytes] = None, mode: Optional[int] = None, armed: bool = True) -> None:
        self.tr = transport
        self.sysid = sysid
        self.kind = kind
        self.tx = mav.MAVLink(self, srcSystem=sysid, srcComponent=1)
        if key is not None:
            self.tx.signing.secret_key = key
            self.tx.signing.sign_outgoing = True
            self.tx.signing.link_id = 0
            # Signing time: 10 us units since 2015-01-01, as the MAVLink spec says.
            self.tx.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        self.plain = mav.MAVLink(None)
        self.plain.robust_parsing = True
        self.verify = None
        if verify_key is not None:
            self.verify = mav.MAVLink(None)
            self.verify.signing.secret_key = verify_key
            self.verify.robust_parsing = True
        self.mode = mode if mode is not None else (PX4_POSCTL if kind == "px4" else AP_LOITER)
        self.armed = armed
        self.heartbeat_on = True
        self.accept_set_mode = True
        self.log: list[Rx] = []
        self.bad: list[Rx] = []
        self.lock = threading.Lock()
        self.stop = False
        self.first_setpoint_t: Optional[float] = None
        self.mode_changes: list[tuple[float, int, str]] = []
        self.last_heartbeat_t: Optional[float] = None
        self.threads = [threading.Thread(target=self._reader, daemon=True),
                        threading.Thread(target=self._heartbeats, daemon=True)]
        for t in self.threads:
            t.start()

    # file-like for pymavlink's MAVLink.send
    def write(self, b: bytes) -> None:
        self.tr.write(b)

    def send(self, msg) -> None:
        with self.lock:
            self.tx.send(msg)

    def raw(self, b: bytes) -> None:
        self.tr.write(b)

    def heartbeat(self) -> None:
        base = CUSTOM | (ARMED if self.armed else 0)
        if self.kind == "px4":
            ap = mav.MAV_AUTOPILOT_PX4
        else:
            ap = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        self.send(self.tx.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, ap, base, self.mode, mav.MAV_STATE_ACTIVE))
        self.last_heartbeat_t = now()

    def set_mode(self, mode: int, who: str = "pilot") -> None:
        self.mode = mode
        self.mode_changes.append((now(), mode, who))
        self.heartbeat()  # a mode change shows at once

    def _heartbeats(self) -> None:
        next_t = now()
        while not self.stop:
            if now() >= next_t:
                if self.heartbeat_on and self.tr.ready():
                    self.heartbeat()
                next_t += 1.0
            time.sleep(0.01)

    def _reader(self) -> None:
        while not self.stop:
            try:
                data = self.tr.read()
            except Exception:
                if self.stop:
                    return
                raise
            if not data:
                continue
            t = now()
            if self.verify is not None:
                try:
                    for m in self.verify.parse_buffer(data) or []:
                        if m.get_type() == "BAD_DATA":
                            self.bad.append(Rx(t, m))
                except Exception:
                    pass
            for m in self.plain.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                self.log.append(Rx(t, m))
                self._react(t, m)

    def _react(self, t: float, m) -> None:
        ty = m.get_type()
        if ty == "SET_POSITION_TARGET_LOCAL_NED" and self.first_setpoint_t is None:
            self.first_setpoint_t = t
        if ty == "COMMAND_LONG":
            result = mav.MAV_RESULT_DENIED
            if m.command == mav.MAV_CMD_DO_SET_MODE and self.accept_set_mode:
                # PX4: OFFBOARD only after more than 1 s of setpoint stream.
                streamed = self.first_setpoint_t is not None and t - self.first_setpoint_t > 1.0
                if self.kind == "px4":
                    want = (int(m.param2) << 16) | (int(m.param3) << 24)
                else:
                    want = int(m.param2)
                if streamed:
                    self.set_mode(want, who="companion")
                    result = mav.MAV_RESULT_ACCEPTED
                else:
                    result = mav.MAV_RESULT_TEMPORARILY_REJECTED
            elif m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                result = mav.MAV_RESULT_ACCEPTED
            self.send(self.tx.command_ack_encode(m.command, result))

    def close(self) -> None:
        self.stop = True
        for t in self.threads:
            t.join(1.0)
        self.tr.close()

    # -- queries --
    def msgs(self, ty: str, t0: float = -math.inf, t1: float = math.inf) -> list[Rx]:
        return [r for r in list(self.log) if r.msg.get_type() == ty and t0 <= r.t <= t1]

    def setpoints(self, t0: float = -math.inf, t1: float = math.inf) -> list[Rx]:
        return self.msgs("SET_POSITION_TARGET_LOCAL_NED", t0, t1)

    def texts(self) -> list[str]:
        return [r.msg.text for r in self.msgs("STATUSTEXT")]

    def wait_for(self, pred: Callable[[], bool], timeout: float) -> bool:
        t0 = now()
        while now() - t0 < timeout:
            if pred():
                return True
            time.sleep(0.02)
        return pred()


def speed(sp) -> float:
    return math.sqrt(sp.vx ** 2 + sp.vy ** 2 + sp.vz ** 2)


def is_zero(sp) -> bool:
    return sp.vx == 0.0 and sp.vy == 0.0 and sp.vz == 0.0


# -- frames and the binary ------------------------------------------------------------------

def render(leader: Optional[tuple[float, float, float]], k: int) -> bytes:
    """A 96x72 luma frame: dark texture, and the leader as a bright disc of its apparent area."""
    img = bytearray(W * H)
    for j in range(H):
        for i in range(W):
            img[j * W + i] = int(70 + 30 * math.sin(i * 0.3 + k * 0.05) * math.cos(j * 0.2))
    if leader is not None:
        x, y, z = leader
        u, v = W / 2 + FX * x / z, H / 2 + FY * y / z
        r2 = FX * FY * LEADER_AREA_M2 / (z * z) / math.pi
        r = math.sqrt(r2) + 1
        for j in range(max(0, int(v - r)), min(H, int(v + r) + 1)):
            for i in range(max(0, int(u - r)), min(W, int(u + r) + 1)):
                if (i + 0.5 - u) ** 2 + (j + 0.5 - v) ** 2 <= r2:
                    img[j * W + i] = 240
    return bytes(img)


class Fly:
    """`follower fly` on Y4M stdin, with a feeder thread."""

    def __init__(self, binary: str, config: str, link: str, out: Path, fps: float = 20,
                 extra: Optional[list[str]] = None, frames: Optional[list[bytes]] = None,
                 stalled: bool = False) -> None:
        """`frames`: feed these (luma planes) once, in order, then close the input; otherwise
        render `scene` for ever. `stalled`: start with the feeder paused."""
        self.fps = fps
        self.recorded = frames
        self.out = out
        self.stderr = open(out / "fly.stderr", "wb")
        self.stdout = open(out / "fly.stdout", "wb")
        env = dict(os.environ, RUST_LOG="info", NO_COLOR="1")
        self.proc = subprocess.Popen([binary, "fly", "--config", config, "--source", "y4m:-", "--link", link] + (extra or []),
                                     stdin=subprocess.PIPE, stdout=self.stdout, stderr=self.stderr, env=env)
        num, den = (int(round(fps * 1000)), 1000) if fps != int(fps) else (int(fps), 1)
        self.proc.stdin.write(f"YUV4MPEG2 W{W} H{H} F{num}:{den} Ip A1:1 Cmono\n".encode())
        self.proc.stdin.flush()
        self.scene: Callable[[float], Optional[tuple]] = lambda t: (0.0, 0.0, 3.0)
        self.stalled = stalled
        self.frames_written = 0
        self.frame_times: list[float] = []  # monotonic time each frame was written
        self.closed = False
        self.t0 = now()
        self.cache: dict = {}
        self.thread = threading.Thread(target=self._feed, daemon=True)
        self.thread.start()

    def _feed(self) -> None:
        next_t = now()
        while not self.closed:
            if now() < next_t:
                time.sleep(max(0.0, min(0.005, next_t - now())))
                continue
            next_t += 1.0 / self.fps
            if self.stalled:
                continue
            if self.recorded is not None:
                if self.frames_written >= len(self.recorded):
                    try:
                        self.proc.stdin.close()
                    except OSError:
                        pass
                    return
                frame = self.recorded[self.frames_written]
            else:
                leader = self.scene(now() - self.t0)
                key = (leader, self.frames_written % 4)
                frame = self.cache.get(key)
                if frame is None:
                    frame = render(leader, self.frames_written % 4)
                    if len(self.cache) < 64:
                        self.cache[key] = frame
            t_write = now()
            try:
                self.proc.stdin.write(b"FRAME\n" + frame)
                self.proc.stdin.flush()
            except (BrokenPipeError, OSError, ValueError):
                return
            self.frame_times.append(t_write)  # when the write began
            self.frames_written += 1

    def close_input(self) -> None:
        self.closed = True
        self.thread.join(2)
        try:
            self.proc.stdin.close()
        except OSError:
            pass

    def sigint(self) -> None:
        self.proc.send_signal(signal.SIGINT)

    def wait(self, timeout: float) -> Optional[int]:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.closed = True

    def log(self) -> str:
        self.stderr.flush()
        return (self.out / "fly.stderr").read_text(errors="replace")


class Checks:
    def __init__(self, name: str) -> None:
        self.name = name
        self.failed: list[str] = []
        self.passed = 0

    def check(self, what: str, ok: bool, detail: str = "") -> bool:
        line = f"{'PASS' if ok else 'FAIL'} {self.name}: {what}" + (f" ({detail})" if detail else "")
        print(line, flush=True)
        if ok:
            self.passed += 1
        else:
            self.failed.append(line)
        return ok

    def finish(self, fly: Optional[Fly] = None) -> None:
        if self.failed and fly is not None:
            print("---- follower fly stderr (tail) ----")
            print("\n".join(fly.log().splitlines()[-60:]))
        print(f"{self.name}: {self.passed} passed, {len(self.failed)} failed", flush=True)
        sys.exit(1 if self.failed else 0)


def random_bytes(n: int, rng: random.Random) -> bytes:
    """Random bytes, with MAVLink start bytes sprinkled in to tempt the parser."""
    b = bytearray(rng.getrandbits(8) for _ in range(n))
    for _ in range(n // 16):
        b[rng.randrange(n)] = rng.choice([0xFD, 0xFE])
    return bytes(b)


def common_args():
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--config", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--key", help="signing key file (32 raw bytes)")
    return ap


def read_y4m_mono(path: Path) -> tuple[float, list[bytes]]:
    """The frame rate and luma planes of a 96x72 Y4M file (mono or 4:2:0: the luma is taken)."""
    b = path.read_bytes()
    nl = b.index(b"\n")
    header = b[:nl].decode().split(" ")
    w = int(next(t[1:] for t in header if t.startswith("W")))
    h = int(next(t[1:] for t in header if t.startswith("H")))
    num, den = next(t[1:] for t in header if t.startswith("F")).split(":")
    mono = any(t.startswith("Cmono") for t in header)
    assert (w, h) == (W, H), (w, h)
    plane = w * h
    size = plane if mono else plane + 2 * ((w + 1) // 2) * ((h + 1) // 2)
    frames, i = [], nl + 1
    while i < len(b):
        e = b.index(b"\n", i)
        frames.append(b[e + 1 : e + 1 + plane])
        i = e + 1 + size
    return int(num) / int(den), frames
