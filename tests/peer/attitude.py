#!/usr/bin/env python3
"""Attitude de-rotation (`link.attitude_derotation = true`), over UDP against an emulated PX4.

The leader hovers level, 3 m straight ahead. The follower is pitched nose-up by 0.15 rad, so
its camera sees the leader below the image centre (the frames are drawn that way here).

  1. the binary requests ATTITUDE (MAV_CMD_SET_MESSAGE_INTERVAL, message 30); the autopilot
     streams it at 50 Hz (roll 0, pitch 0.15). In OFFBOARD the binary follows, and de-rotated
     the leader is level: the setpoints climb or sink by nothing (|vz| small), forward;
  2. ATTITUDE stops: once it is older than `link.attitude_max_age_s` the binary no longer
     de-rotates (a stale attitude is not used), so the leader looks lower: the setpoints go
     down (vz > 0, FRD);
  3. end of input: exit 0.
"""

import math
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from peer import PX4_OFFBOARD, Autopilot, Checks, Fly, UdpTransport, common_args, is_zero, now  # noqa: E402

PITCH = 0.15

args = common_args().parse_args()
out = Path(args.out)
c = Checks("attitude")
ap = Autopilot(UdpTransport(), sysid=7, kind="px4", mode=PX4_OFFBOARD, armed=True)
fly = Fly(args.bin, args.config, f"udpout:127.0.0.1:{ap.tr.port}", out, fps=20)
# Level leader at (3, 0, 0) in the level frame; in the pitched body frame it is at
# (3 cos p, 0, 3 sin p), i.e. camera (x right, y down, z forward) = (0, 3 sin p, 3 cos p).
fly.scene = lambda t: (0.0, 3.0 * math.sin(PITCH), 3.0 * math.cos(PITCH))
streaming = [False]  # until the binary asks for it


def attitude_stream() -> None:
    k = 0
    while not ap.stop:
        if streaming[0] and ap.tr.ready():
            ap.send(ap.tx.attitude_encode(k * 20, 0.0, PITCH, 0.0, 0.0, 0.0, 0.0))
            k += 1
        time.sleep(0.02)


threading.Thread(target=attitude_stream, daemon=True).start()


def requested_attitude() -> bool:
    return any(r.msg.command == 511 and int(r.msg.param1) == 30 for r in ap.msgs("COMMAND_LONG"))


def vz(sps):
    return [r.msg.vz for r in sps if not is_zero(r.msg)]


try:
    c.check("the binary requests ATTITUDE", ap.wait_for(requested_attitude, 30))
    streaming[0] = True
    ok = ap.wait_for(lambda: len(vz(ap.setpoints(now() - 0.5, now()))) >= 8, 30)
    c.check("following with de-rotation on", ok)
    time.sleep(1.0)
    sps = ap.setpoints(now() - 1.0, now())
    z = vz(sps)
    # Most, not all: on a loaded machine this script's own 50 Hz ATTITUDE thread can stall past
    # link.attitude_max_age_s, and then the binary rightly stops de-rotating for a frame or two
    # (seen once under a load of 6: 0.060 on a few of 24). Without de-rotation every frame
    # reads about 0.06.
    level = [v for v in z if abs(v) < 0.02]
    c.check("de-rotated: the level leader asks for no climb or descent",
            len(z) >= 10 and len(level) >= 0.8 * len(z),
            f"vz {min(z, default=0):.3f}..{max(z, default=0):.3f}, {len(level)} of {len(z)} level")
    c.check("and forward", all(r.msg.vx > 0.15 for r in sps if not is_zero(r.msg)))

    streaming[0] = False
    t_stop = now()
    time.sleep(1.5)
    z = vz(ap.setpoints(t_stop + 0.6, now()))
    c.check("ATTITUDE stale: not de-rotated, the leader looks lower (vz > 0)",
            len(z) >= 10 and min(z) > 0.05, f"vz {min(z, default=0):.3f}..{max(z, default=0):.3f} over {len(z)}")
    log = fly.log()
    c.check("the log says so", "no fresh ATTITUDE" in log and "ATTITUDE fresh" in log)

    fly.close_input()
    c.check("exit 0", fly.wait(5.0) == 0)
finally:
    fly.kill()
    ap.close()
c.finish(fly)
