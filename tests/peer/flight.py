#!/usr/bin/env python3
"""One flight over UDP against an emulated PX4, checked from the autopilot's side.

Phases (the leader 3 m straight ahead, frames at 20 fps on the binary's stdin):
  A  pilot in POSCTL, armed:        heartbeat fields and 1 Hz rate; setpoints in frame 8 with
                                    mask 3527, addressed to the autopilot, all zero
  B  pilot switches to OFFBOARD:    non-zero setpoints, |v| <= 0.2 m/s, forward; each frame's
                                    setpoint stamped with the frame time
  C  the leader leaves the view:    zero once the track is lost; STATUSTEXT "leader lost"
  D  the leader comes back:         following again; STATUSTEXT "leader acquired"
  E  the pilot leaves OFFBOARD:     zero at once, and no mode request (no control taken back)
  F  the pilot switches back:       following again
  G  frames stop (stdin stays open): zero within 2 frame periods, and the >= 10 Hz keepalive
  H  SIGINT while stalled:          exit 0 promptly, last setpoint zero
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from peer import (PX4_OFFBOARD, PX4_POSCTL, Autopilot, Checks, Fly, UdpTransport, common_args,  # noqa: E402
                  is_zero, now, speed)

args = common_args().parse_args()
out = Path(args.out)
c = Checks("flight")
ap = Autopilot(UdpTransport(), sysid=7, kind="px4", mode=PX4_POSCTL, armed=True)
fly = Fly(args.bin, args.config, f"udpout:127.0.0.1:{ap.tr.port}", out, fps=20)
visible = [True]
fly.scene = lambda t: (0.0, 0.0, 3.0) if visible[0] else None
FRAME_S = 1.0 / fly.fps


def window(t0, t1):
    return ap.setpoints(t0, t1)


try:
    started = ap.wait_for(lambda: len(ap.setpoints()) > 10 and any(r.msg.get_srcSystem() == 7 for r in ap.msgs("HEARTBEAT")), 30)
    if not c.check("the binary streams setpoints and adopts the autopilot's system id", started):
        c.finish(fly)
    time.sleep(0.5)

    # A: before engagement.
    tA = now()
    time.sleep(3.2)
    sps = window(tA, now())
    hbs = [r for r in ap.msgs("HEARTBEAT", tA, now())]
    c.check("setpoints before engagement", len(sps) > 30, f"{len(sps)}")
    c.check("all zero before engagement", all(is_zero(r.msg) for r in sps))
    c.check("frame MAV_FRAME_BODY_NED (8)", all(r.msg.coordinate_frame == 8 for r in sps))
    c.check("type_mask 3527 (velocity only)", all(r.msg.type_mask == 3527 for r in sps))
    c.check("addressed to the autopilot (7, 1)", all((r.msg.target_system, r.msg.target_component) == (7, 1) for r in sps))
    c.check("sent as the autopilot's system id, component 191",
            all((r.msg.get_srcSystem(), r.msg.get_srcComponent()) == (7, 191) for r in sps))
    h = [r.msg for r in hbs]
    c.check("HEARTBEAT type ONBOARD_CONTROLLER (18), autopilot INVALID (8), comp 191",
            bool(h) and all((m.type, m.autopilot, m.get_srcComponent(), m.get_srcSystem()) == (18, 8, 191, 7) for m in h),
            f"{[(m.type, m.autopilot, m.get_srcComponent(), m.get_srcSystem()) for m in h]}")
    gaps = [b.t - a.t for a, b in zip(hbs, hbs[1:])]
    c.check("HEARTBEAT at 1 Hz", 2 <= len(hbs) <= 5 and all(0.8 <= g <= 1.2 for g in gaps), f"{len(hbs)} in 3.2 s, gaps {[round(g, 3) for g in gaps]}")
    rate = len(sps) / 3.2
    c.check("setpoint stream >= 10 Hz", rate >= 10, f"{rate:.1f} Hz")

    # B: the pilot engages.
    ap.set_mode(PX4_OFFBOARD)
    tB = now()
    time.sleep(2.5)
    sps = window(tB + 0.3, now())
    nz = [r for r in sps if not is_zero(r.msg)]
    first_nz = next((r.t for r in window(tB, now()) if not is_zero(r.msg)), None)
    c.check("non-zero setpoints once in OFFBOARD", len(nz) >= 0.9 * len(sps) and len(sps) > 20, f"{len(nz)}/{len(sps)}")
    c.check("follows within 0.3 s of the switch", first_nz is not None and first_nz - tB < 0.3,
            f"{None if first_nz is None else round(first_nz - tB, 3)} s")
    c.check("|v| <= 0.2 m/s, finite", all(speed(r.msg) <= 0.2 + 1e-6 for r in window(tA, now())),
            f"max {max(speed(r.msg) for r in window(tA, now())):.4f}")
    if nz:
        vx = sum(r.msg.vx for r in nz) / len(nz)
        side = max(max(abs(r.msg.vy), abs(r.msg.vz)) for r in nz)
        c.check("forward toward the leader 3 m ahead (formation 2 m behind)", vx > 0.15 and side < 0.05, f"mean vx {vx:.3f}, max |vy|,|vz| {side:.3f}")
    stamps = [r.msg.time_boot_ms for r in sps]
    on_grid = sum(1 for s in stamps if s % 50 == 0)
    c.check("setpoints stamped with the frame time (time_boot_ms = k * 50 ms)", on_grid >= 0.8 * len(stamps), f"{on_grid}/{len(stamps)}")

    # C: the leader leaves.
    visible[0] = False
    tC = now()
    time.sleep(3.0)
    late = window(tC + 1.6, now())
    c.check("zero once the leader is gone (track lost)", len(late) > 10 and all(is_zero(r.msg) for r in late),
            f"{sum(not is_zero(r.msg) for r in late)} non-zero of {len(late)}")
    c.check("STATUSTEXT 'leader lost'", "leader lost" in ap.texts(), f"{ap.texts()}")

    # D: it comes back.
    visible[0] = True
    tD = now()
    time.sleep(2.0)
    back = window(tD + 1.0, now())
    c.check("following again when it is back", sum(not is_zero(r.msg) for r in back) >= 0.8 * len(back) and back, f"{len(back)}")
    c.check("STATUSTEXT 'leader acquired' (twice)", ap.texts().count("leader acquired") >= 2, f"{ap.texts()}")

    # E: the pilot leaves OFFBOARD.
    ap.set_mode(PX4_POSCTL)
    tE = now()
    time.sleep(2.0)
    after = window(tE + 0.15, now())
    c.check("zero at once after the pilot leaves OFFBOARD", len(after) > 15 and all(is_zero(r.msg) for r in after),
            f"{sum(not is_zero(r.msg) for r in after)} non-zero of {len(after)}")
    c.check("no mode request without --engage (control never taken back)", not ap.msgs("COMMAND_LONG"),
            f"{[r.msg.command for r in ap.msgs('COMMAND_LONG')]}")
    c.check("STATUSTEXT on the mode change", any("OFFBOARD" in t for t in ap.texts()), f"{ap.texts()}")

    # F: the pilot switches back: the binary follows again (the pilot's choice).
    ap.set_mode(PX4_OFFBOARD)
    tF = now()
    time.sleep(1.5)
    again = window(tF + 0.3, now())
    c.check("follows again after the pilot re-engages", again and sum(not is_zero(r.msg) for r in again) >= 0.8 * len(again))

    # G: frames stop, stdin stays open.
    fly.stalled = True
    time.sleep(0.2)
    tG = fly.frame_times[-1]
    time.sleep(2.0)
    stall = window(tG, now())
    first_zero = next((r.t for r in stall if is_zero(r.msg)), None)
    c.check("zero within 2 frame periods of the stall", first_zero is not None and first_zero - tG <= 2 * FRAME_S + 0.1,
            f"{None if first_zero is None else round(first_zero - tG, 3)} s after the last frame (2 periods = {2 * FRAME_S:.3f} s)")
    steady = window(tG + 0.3, now())
    span = now() - (tG + 0.3)
    gaps = [b.t - a.t for a, b in zip(steady, steady[1:])]
    c.check("keepalive >= 10 Hz while frames are stalled", len(steady) / span >= 10 and max(gaps) < 0.15,
            f"{len(steady) / span:.1f} Hz, longest gap {max(gaps) * 1000:.0f} ms")
    c.check("keepalive is zero", all(is_zero(r.msg) for r in steady))
    c.check("STATUSTEXT 'camera frames stalled'", any("stalled" in t for t in ap.texts()), f"{ap.texts()}")

    # H: SIGINT while the binary waits for a frame.
    tH = now()
    fly.sigint()
    rc = fly.wait(5.0)
    c.check("SIGINT: exit code 0", rc == 0, f"{rc}")
    c.check("SIGINT: exits within 2 s", now() - tH < 2.0, f"{now() - tH:.2f} s")
    time.sleep(0.2)
    last = ap.setpoints()[-1].msg
    c.check("last setpoint is zero", is_zero(last))
    c.check("STATUSTEXT on stopping", any("stopping" in t for t in ap.texts()), f"{ap.texts()[-3:]}")
    (out / "frames_written").write_text(str(fly.frames_written))
finally:
    fly.kill()
    ap.close()
c.finish(fly)
