#!/usr/bin/env python3
"""The end of a flight, from the autopilot's side (issue 14.8.2), over UDP or TCP
(--transport): an emulated PX4 in OFFBOARD and armed, frames at 20 fps with the leader 3 m
ahead, so the binary follows (non-zero setpoints); then the input ends (--end eof) or SIGTERM
arrives (--end sigterm).

Checks: exit 0, promptly; after the end, zero-velocity setpoints that span at least 250 ms
(the binary's link.SHUTDOWN_ZERO_S is 300 ms) before the link closes, and no non-zero setpoint
after the first of them; over TCP the binary's end of the stream closes only after the last
of them, and its summary counts no receive errors (the autopilot sends only a HEARTBEAT a
second, so the binary's 100 ms TCP reads time out many times, which is not an error).
"""

import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from peer import (PX4_OFFBOARD, Autopilot, Checks, Fly, TcpTransport, UdpTransport, common_args,  # noqa: E402
                  is_zero, now)

p = common_args()
p.add_argument("--transport", choices=["udp", "tcp"], default="udp")
p.add_argument("--end", choices=["eof", "sigterm"], default="eof")
args = p.parse_args()
out = Path(args.out)
c = Checks(f"shutdown-{args.transport}-{args.end}")
tr = UdpTransport() if args.transport == "udp" else TcpTransport()
ap = Autopilot(tr, sysid=7, kind="px4", mode=PX4_OFFBOARD, armed=True)
link = f"{'udpout' if args.transport == 'udp' else 'tcpout'}:127.0.0.1:{tr.port}"
fly = Fly(args.bin, args.config, link, out, fps=20)
fly.scene = lambda t: (0.0, 0.0, 3.0)
TAIL_MIN_S = 0.25

try:
    following = ap.wait_for(lambda: sum(not is_zero(r.msg) for r in ap.setpoints(now() - 0.5)) >= 5, 30)
    if not c.check("the binary follows (non-zero setpoints)", following, f"{len(ap.setpoints())} setpoints"):
        c.finish(fly)
    time.sleep(1.0)

    t_end = now()
    if args.end == "eof":
        fly.close_input()
    else:
        fly.proc.send_signal(signal.SIGTERM)
    rc = fly.wait(5.0)
    t_exit = now()
    c.check("exit code 0", rc == 0, f"{rc}")
    c.check("exits within 2 s", t_exit - t_end < 2.0, f"{t_exit - t_end:.2f} s")
    time.sleep(0.3)

    sps = ap.setpoints(t_end)
    z = next((i for i, r in enumerate(sps) if is_zero(r.msg)), None)
    c.check("zero after the end", z is not None, f"{len(sps)} setpoints after it")
    if z is not None:
        tail = sps[z:]
        span = tail[-1].t - tail[0].t
        late = [r for r in tail if not is_zero(r.msg)]
        c.check("no non-zero setpoint after the first zero", not late,
                f"{len(late)} of {len(tail)}: {[(round(r.t - tail[0].t, 3), r.msg.vx) for r in late[:5]]}")
        gaps = [b.t - a.t for a, b in zip(tail, tail[1:])]
        c.check(f"zero for at least {TAIL_MIN_S * 1000:.0f} ms before the link closes", span >= TAIL_MIN_S,
                f"{len(tail)} zeros over {span * 1000:.0f} ms, longest gap {max(gaps, default=0) * 1000:.0f} ms")
        c.check("the tail's first zero within 2 frame periods of the end (plus one frame read)",
                tail[0].t - t_end <= 3 * 0.05 + 0.1, f"{(tail[0].t - t_end) * 1000:.0f} ms")
        if args.transport == "tcp":
            closed = tr.closed_t
            c.check("the stream closes after the last zero", closed is not None and closed >= tail[-1].t,
                    "not closed" if closed is None else f"{(closed - tail[-1].t) * 1000:.1f} ms after it")
        else:
            c.check("the last zero arrived before the process ended", tail[-1].t <= t_exit + 0.05)
    if args.transport == "tcp":
        summary = (out / "fly.stdout").read_text(errors="replace")
        line = next((ln for ln in summary.splitlines() if ln.startswith("messages in:")), "")
        c.check("no receive errors counted over TCP (read timeouts are not errors)", "(0 receive errors" in line, line)
        log = fly.log()
        c.check("no receive error logged", "MAVLink receive error" not in log,
                next((ln for ln in log.splitlines() if "receive error" in ln), ""))
    c.check("the binary read the autopilot (its HEARTBEATs carry the autopilot's system id)",
            any(r.msg.get_srcSystem() == 7 for r in ap.msgs("HEARTBEAT")))
finally:
    fly.kill()
    ap.close()
c.finish(fly)
