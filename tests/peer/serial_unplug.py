#!/usr/bin/env python3
"""The serial port vanishes and comes back on the same path (a USB cable pulled and plugged
again): a socat pty pair is terminated and restarted with the same `link=` names.

  1. following in OFFBOARD over the serial link;
  2. unplug: socat terminated (its links removed) for 2 s; the binary stays up;
  3. replug: a new socat pair on the same paths, the autopilot's HEARTBEAT withheld: the
     binary reopens its port within its back-off and at once resumes its HEARTBEAT and the
     >= 10 Hz setpoint stream, all zero (a HEARTBEAT from before the loss does not count), and
     tells the ground station (STATUSTEXT "MAVLink port lost" and "MAVLink port back");
  4. the autopilot's HEARTBEAT resumes: following again;
  5. end of input: exit 0.
"""

import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from peer import PX4_OFFBOARD, Autopilot, Checks, Fly, SocatPair, common_args, is_zero, now  # noqa: E402


class ReopenableSerial:
    """The autopilot's end of the pty pair, which can be closed and reopened (the peer's own
    port goes away with socat too)."""

    def __init__(self, path: str, baud: int = 115200) -> None:
        self.baud = baud
        self.lock = threading.Lock()
        self.ser = None
        self.reopen(path)

    def reopen(self, path: str) -> None:
        import serial  # pyserial

        with self.lock:
            self.ser = serial.Serial(path, self.baud, timeout=0.05)

    def close_port(self) -> None:
        with self.lock:
            if self.ser is not None:
                self.ser.close()
            self.ser = None

    def write(self, b: bytes) -> None:
        with self.lock:
            if self.ser is None:
                return
            try:
                self.ser.write(b)
            except Exception:
                pass

    def read(self) -> bytes:
        ser = self.ser
        if ser is None:
            time.sleep(0.05)
            return b""
        try:
            return ser.read(4096)
        except Exception:
            time.sleep(0.05)
            return b""

    def ready(self) -> bool:
        return self.ser is not None

    def close(self) -> None:
        self.close_port()


args = common_args().parse_args()
out = Path(args.out)
c = Checks("serial-unplug")
pair = SocatPair(out)
tr = ReopenableSerial(pair.b)
ap = Autopilot(tr, sysid=7, kind="px4", mode=PX4_OFFBOARD, armed=True)
fly = Fly(args.bin, args.config, f"serial:{pair.a}:115200", out, fps=20)


def following(sps, frac=0.8):
    return bool(sps) and sum(not is_zero(r.msg) for r in sps) >= frac * len(sps)


try:
    ok = ap.wait_for(lambda: len(ap.setpoints()) > 20 and following(ap.setpoints(now() - 0.5, now())), 30)
    if not c.check("following over the serial link", ok, f"{len(ap.setpoints())} setpoints"):
        c.finish(fly)

    # 2: unplug.
    tr.close_port()
    pair.close()
    time.sleep(2.0)
    c.check("the binary survives the port vanishing", fly.proc.poll() is None)

    # 3: replug, the autopilot silent for now.
    ap.heartbeat_on = False
    pair = SocatPair(out)
    tr.reopen(pair.b)
    t_replug = now()
    got_hb = ap.wait_for(lambda: bool(ap.msgs("HEARTBEAT", t_replug)), 3.0)
    first_hb = ap.msgs("HEARTBEAT", t_replug)[0].t if got_hb else None
    c.check("HEARTBEAT resumes soon after the port is back", got_hb and first_hb - t_replug <= 2.0,
            f"{None if first_hb is None else round(first_hb - t_replug, 2)} s")
    time.sleep(1.5)
    t_end = now()
    after = ap.setpoints(t_replug, t_end)
    c.check("setpoints resume", len(after) > 0, f"{len(after)}")
    if after:
        first_sp = after[0].t
        span = ap.setpoints(first_sp, t_end)
        rate = len(span) / max(t_end - first_sp, 1e-6)
        c.check("at once with the HEARTBEAT", first_hb is not None and abs(first_sp - first_hb) <= 0.3,
                f"first setpoint {first_sp - t_replug:.2f} s, first HEARTBEAT {None if first_hb is None else round(first_hb - t_replug, 2)} s after the replug")
        c.check("the stream is >= 10 Hz again", rate >= 10.0, f"{rate:.1f} Hz")
        c.check("zero until the autopilot's HEARTBEAT is heard again", all(is_zero(r.msg) for r in after),
                f"{sum(not is_zero(r.msg) for r in after)} non-zero of {len(after)}")
    texts = ap.texts()
    c.check("STATUSTEXT 'MAVLink port lost'", any("MAVLink port lost" in t for t in texts), f"{texts}")
    c.check("STATUSTEXT 'MAVLink port back'", any("MAVLink port back" in t for t in texts), f"{texts}")
    hbs = [r.msg for r in ap.msgs("HEARTBEAT", t_replug)]
    c.check("HEARTBEAT fields after the reopen", bool(hbs) and all((m.type, m.autopilot, m.get_srcComponent()) == (18, 8, 191) for m in hbs))

    # 4: the autopilot speaks again.
    ap.heartbeat_on = True
    ap.heartbeat()
    t4 = now()
    back = ap.wait_for(lambda: following(ap.setpoints(now() - 0.4, now())), 5)
    c.check("follows again once the autopilot's HEARTBEAT is back", back, f"{now() - t4:.2f} s")
    log = fly.log()
    c.check("the log says the port was lost and came back", "MAVLink port lost" in log and "MAVLink port back" in log)

    fly.close_input()
    c.check("exit 0", fly.wait(5.0) == 0)
    summary = (out / "fly.stdout").read_text(errors="replace")
    c.check("the summary counts the loss", "serial port lost 1 times" in summary, summary.strip().splitlines()[-3:])
finally:
    fly.kill()
    ap.close()
    pair.close()
c.finish(fly)
