#!/usr/bin/env python3
"""A hostile link, over UDP (--transport udp) or a socat pty pair (--transport serial):

  1. following in OFFBOARD (the basics over this transport: heartbeat fields, frame 8, mask
     3527, non-zero and within 0.2 m/s);
  2. bursts of random bytes (MAVLink start bytes sprinkled in) and truncated messages for 3 s,
     between the autopilot's real messages, then its ordinary traffic (ATTITUDE): the binary
     keeps following, keeps its stream >= 10 Hz, never loses the autopilot;
  3. the autopilot's HEARTBEAT stops: after about 5 missed heartbeats (failsafe.autopilot_timeout_s
     = 5 s) the binary sends zero and says so; the stream goes on;
  4. it resumes: the binary finds the autopilot again and follows;
  5. end of input: exit 0.
"""

import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from peer import (PX4_OFFBOARD, Autopilot, Checks, Fly, SerialTransport, SocatPair, UdpTransport, common_args,  # noqa: E402
                  is_zero, now, random_bytes, speed)

p = common_args()
p.add_argument("--transport", choices=["udp", "serial"], required=True)
args = p.parse_args()
out = Path(args.out)
c = Checks(f"robustness-{args.transport}")
pair = None
if args.transport == "udp":
    tr = UdpTransport()
    link = f"udpout:127.0.0.1:{tr.port}"
else:
    pair = SocatPair(out)
    tr = SerialTransport(pair.b, 115200)
    link = f"serial:{pair.a}:115200"
ap = Autopilot(tr, sysid=7, kind="px4", mode=PX4_OFFBOARD, armed=True)
fly = Fly(args.bin, args.config, link, out, fps=20)
rng = random.Random(4)


def following(sps, frac=0.8):
    return bool(sps) and sum(not is_zero(r.msg) for r in sps) >= frac * len(sps)


try:
    ok = ap.wait_for(lambda: len(ap.setpoints()) > 20 and following(ap.setpoints(now() - 0.5, now())), 30)
    c.check(f"following over {args.transport}", ok, f"{len(ap.setpoints())} setpoints")
    hb = [r.msg for r in ap.msgs("HEARTBEAT")]
    c.check("HEARTBEAT fields", hb and all((m.type, m.autopilot, m.get_srcComponent()) == (18, 8, 191) for m in hb))
    sps = ap.setpoints()
    c.check("frame 8, mask 3527, |v| <= 0.2", all(r.msg.coordinate_frame == 8 and r.msg.type_mask == 3527 and speed(r.msg) <= 0.2 + 1e-6 for r in sps))

    # 2: random bytes.
    t0 = now()
    sent = 0
    valid = ap.tx.heartbeat_encode(2, 12, 129, PX4_OFFBOARD, 4).pack(ap.tx)
    while now() - t0 < 3.0:
        if rng.random() < 0.25:
            ap.raw(valid[: rng.randrange(1, len(valid))])  # a truncated message
        else:
            b = random_bytes(rng.randrange(1, 300), rng)
            ap.raw(b)
            sent += len(b)
        time.sleep(0.02)
    t1 = now()
    # Then the autopilot's ordinary traffic (ATTITUDE at 50 Hz): on a byte stream it also
    # completes any frame candidate the garbage left open.
    for k in range(25):
        ap.send(ap.tx.attitude_encode(k * 20, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        time.sleep(0.02)
    during = ap.setpoints(t0, t1)
    c.check("alive after the bursts", fly.proc.poll() is None)
    c.check("keeps following through the bursts", following(during), f"{sum(not is_zero(r.msg) for r in during)}/{len(during)}, {sent} random bytes")
    c.check("stream >= 10 Hz through the bursts", len(during) / (t1 - t0) >= 10, f"{len(during) / (t1 - t0):.1f} Hz")
    c.check("never lost the autopilot", not any("autopilot heartbeat lost" in t for t in ap.texts()))
    c.check("every setpoint within the limit", all(speed(r.msg) <= 0.2 + 1e-6 for r in ap.setpoints()))

    # 3: heartbeats stop.
    ap.heartbeat_on = False
    time.sleep(0.05)
    last_hb = ap.last_heartbeat_t
    time.sleep(7.0)
    after = [r for r in ap.setpoints(last_hb, now())]
    # The start of the zero stream that lasts to the end of the window: on a loaded machine
    # the frame feeder can stall for a moment (the binary rightly commands zero, then follows
    # again), and that earlier, brief zero is not the heartbeat timeout being measured.
    first_zero = None
    for r in after:
        if not is_zero(r.msg):
            first_zero = None
        elif first_zero is None:
            first_zero = r.t
    lost_at = None if first_zero is None else first_zero - last_hb
    c.check("zero after about 5 missed heartbeats", lost_at is not None and 4.5 <= lost_at <= 5.8, f"{lost_at if lost_at is None else round(lost_at, 2)} s after the last heartbeat")
    tail = ap.setpoints(last_hb + 6.2, now())
    c.check("stays zero while the autopilot is silent, stream goes on", len(tail) >= 8 and all(is_zero(r.msg) for r in tail), f"{len(tail)}")
    c.check("STATUSTEXT 'autopilot heartbeat lost'", any("autopilot heartbeat lost" in t for t in ap.texts()), f"{ap.texts()}")

    # 4: they resume.
    ap.heartbeat_on = True
    ap.heartbeat()
    tr0 = now()
    back = ap.wait_for(lambda: following(ap.setpoints(now() - 0.4, now())), 5)
    c.check("finds the autopilot again and follows", back, f"{now() - tr0:.2f} s")
    c.check("STATUSTEXT 'autopilot found' again", sum(t.startswith("autopilot found") for t in ap.texts()) >= 2, f"{ap.texts()}")

    fly.close_input()
    c.check("exit 0", fly.wait(5.0) == 0)
finally:
    fly.kill()
    ap.close()
    if pair is not None:
        pair.close()
c.finish(fly)
