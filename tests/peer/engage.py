#!/usr/bin/env python3
"""`--engage` against an emulated PX4 or ArduPilot Copter, over UDP.

  1. armed, in POSCTL (PX4) / LOITER (ArduPilot): the binary streams zero, then requests the
     control mode with MAV_CMD_DO_SET_MODE only after more than 1 s of stream: PX4 param1 = 1,
     param2 = 6 (OFFBOARD), param3 = 0; ArduPilot param1 = 1, param2 = 4 (GUIDED);
  2. the autopilot accepts: the binary follows (non-zero), STATUSTEXT "engaged";
  3. the pilot switches away: zero, and no further mode request (the mode is never requested
     again);
  4. the pilot selects the control mode again: the binary follows again (the pilot's choice),
     still without a request;
  5. end of input: exit 0, last setpoint zero. Never an arming command.

With --refuse the autopilot denies every request: the binary retries at
link.engage_retry_s up to link.engage_max_attempts, then gives up (and stays at zero).
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from peer import (AP_GUIDED, AP_LOITER, PX4_OFFBOARD, PX4_POSCTL, Autopilot, Checks, Fly, UdpTransport,  # noqa: E402
                  common_args, is_zero, now)
from pymavlink.dialects.v20 import common as mav  # noqa: E402

ap_args = common_args()
ap_args.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
ap_args.add_argument("--refuse", action="store_true")
ap_args.add_argument("--attempts", type=int, default=5)
ap_args.add_argument("--retry", type=float, default=1.0)
args = ap_args.parse_args()
out = Path(args.out)
px4 = args.autopilot == "px4"
c = Checks(f"engage-{args.autopilot}{'-refused' if args.refuse else ''}")
pilot_mode = PX4_POSCTL if px4 else AP_LOITER
control_mode = PX4_OFFBOARD if px4 else AP_GUIDED
ap = Autopilot(UdpTransport(), sysid=7, kind=args.autopilot, mode=pilot_mode, armed=True)
ap.accept_set_mode = not args.refuse
fly = Fly(args.bin, args.config, f"udpout:127.0.0.1:{ap.tr.port}", out, fps=20, extra=["--engage"])


def set_mode_requests():
    return [r for r in ap.msgs("COMMAND_LONG") if r.msg.command == mav.MAV_CMD_DO_SET_MODE]


try:
    if args.refuse:
        want = args.attempts
        done = ap.wait_for(lambda: any("engage failed" in t for t in ap.texts()), 10 + want * args.retry)
        reqs = set_mode_requests()
        c.check("gives up with STATUSTEXT 'engage failed'", done, f"{ap.texts()}")
        c.check(f"exactly {want} requests", len(reqs) == want, f"{len(reqs)}")
        gaps = [b.t - a.t for a, b in zip(reqs, reqs[1:])]
        c.check("retries at link.engage_retry_s", all(args.retry * 0.8 <= g <= args.retry * 1.5 for g in gaps), f"{[round(g, 2) for g in gaps]}")
        time.sleep(1.5)
        c.check("no more requests after giving up", len(set_mode_requests()) == want)
        c.check("all zero (never in control)", all(is_zero(r.msg) for r in ap.setpoints()))
    else:
        got = ap.wait_for(lambda: bool(set_mode_requests()), 15)
        c.check("requests the control mode", got)
        first_sp = ap.first_setpoint_t
        req = set_mode_requests()[0]
        m = req.msg
        c.check("only after more than 1 s of setpoint stream", first_sp is not None and req.t - first_sp > 1.0,
                f"{req.t - first_sp:.2f} s after the first setpoint")
        want = (1.0, 6.0, 0.0) if px4 else (1.0, 4.0, 0.0)
        c.check(f"DO_SET_MODE parameters {want}", (m.param1, m.param2, m.param3) == want, f"{(m.param1, m.param2, m.param3)}")
        c.check("addressed to the autopilot (7, 1)", (m.target_system, m.target_component) == (7, 1))
        c.check("zero before the mode is confirmed", all(is_zero(r.msg) for r in ap.setpoints(0, req.t)))
        engaged = ap.wait_for(lambda: any(t.startswith("engaged") for t in ap.texts()), 3)
        c.check("STATUSTEXT 'engaged'", engaged, f"{ap.texts()}")
        time.sleep(1.5)
        t_eng = ap.mode_changes[-1][0]
        follow = ap.setpoints(t_eng + 0.3, now())
        c.check("follows once engaged", follow and sum(not is_zero(r.msg) for r in follow) >= 0.8 * len(follow), f"{len(follow)}")
        c.check("one request was enough", len(set_mode_requests()) == 1, f"{len(set_mode_requests())}")

        ap.set_mode(pilot_mode)
        t_left = now()
        time.sleep(3.0)
        after = ap.setpoints(t_left + 0.15, now())
        c.check("zero after the pilot leaves the mode", after and all(is_zero(r.msg) for r in after))
        c.check("no mode request after the pilot left (control never taken back)", len(set_mode_requests()) == 1,
                f"{len(set_mode_requests())} requests")
        c.check("the pilot's mode stands", ap.mode == pilot_mode)

        ap.set_mode(control_mode)
        t_back = now()
        time.sleep(1.5)
        again = ap.setpoints(t_back + 0.3, now())
        c.check("follows again when the pilot selects the mode again", again and sum(not is_zero(r.msg) for r in again) >= 0.8 * len(again),
                f"{sum(not is_zero(r.msg) for r in again)} non-zero of {len(again)}")
        c.check("still no further mode request", len(set_mode_requests()) == 1, f"{len(set_mode_requests())} requests")

    c.check("never an arming command", not [r for r in ap.msgs("COMMAND_LONG") if r.msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM])
    fly.close_input()
    t_eof = now()
    rc = fly.wait(5.0)
    c.check("end of input: exit code 0", rc == 0, f"{rc}")
    c.check("end of input: exits within 2 s", now() - t_eof < 2.0, f"{now() - t_eof:.2f} s")
    time.sleep(0.2)
    c.check("last setpoint is zero", is_zero(ap.setpoints()[-1].msg))
finally:
    fly.kill()
    ap.close()
c.finish(fly)
