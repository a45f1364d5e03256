#!/usr/bin/env python3
"""A recorded clip (--clip, e.g. tests/fixtures/replay_clip.y4m) through `follower fly`, with the
autopilot in OFFBOARD and armed from the start, over UDP. The frames go out at the clip's rate
once the binary has found the autopilot; at the end the input closes.

Writes every setpoint received to OUT/setpoints.jsonl ({"t", "time_boot_ms", "vx", "vy", "vz",
"frame", "mask"}); the Rust test compares them with the core's commands. Checks here: exit 0 at
the end of input, |v| <= 0.2 m/s, frame 8, mask 3527.
"""

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from peer import PX4_OFFBOARD, Autopilot, Checks, Fly, UdpTransport, common_args, is_zero, now, read_y4m_mono, speed  # noqa: E402

p = common_args()
p.add_argument("--clip", required=True)
args = p.parse_args()
out = Path(args.out)
fps, frames = read_y4m_mono(Path(args.clip))
c = Checks("clip")
ap = Autopilot(UdpTransport(), sysid=7, kind="px4", mode=PX4_OFFBOARD, armed=True)
fly = Fly(args.bin, args.config, f"udpout:127.0.0.1:{ap.tr.port}", out, fps=fps, frames=frames, stalled=True)
try:
    found = ap.wait_for(lambda: any(r.msg.get_srcSystem() == 7 for r in ap.msgs("HEARTBEAT")), 30)
    c.check("the binary found the autopilot", found)
    time.sleep(0.2)
    fly.stalled = False
    rc = fly.wait(len(frames) / fps + 15)
    c.check("exit 0 at the end of the clip", rc == 0, f"{rc}")
    time.sleep(0.2)
    c.check("all frames written", fly.frames_written == len(frames), f"{fly.frames_written}/{len(frames)}")
    sps = ap.setpoints()
    c.check("frame 8, mask 3527, |v| <= 0.2 m/s",
            all(r.msg.coordinate_frame == 8 and r.msg.type_mask == 3527 and speed(r.msg) <= 0.2 + 1e-6 for r in sps))
    c.check("some non-zero commands", any(not is_zero(r.msg) for r in sps))
    # Latency, frame written to its setpoint received (the frame clock stamp says which).
    lat = []
    for k, t in enumerate(fly.frame_times):
        stamp = round(k * 1000 / fps)
        got = next((r.t for r in sps if r.t >= t and r.msg.time_boot_ms == stamp), None)
        if got is not None:
            lat.append(got - t)
    lat.sort()
    if lat:
        print(f"frame-to-setpoint latency over {len(lat)} frames: median {lat[len(lat) // 2] * 1000:.1f} ms, "
              f"p99 {lat[min(len(lat) - 1, int(len(lat) * 0.99))] * 1000:.1f} ms, max {lat[-1] * 1000:.1f} ms")
    c.check("every frame's setpoint arrived", len(lat) == len(frames), f"{len(lat)}/{len(frames)}")
    with open(out / "setpoints.jsonl", "w") as fh:
        for r in sps:
            m = r.msg
            fh.write(json.dumps({"t": r.t, "time_boot_ms": m.time_boot_ms, "vx": m.vx, "vy": m.vy, "vz": m.vz,
                                 "frame": m.coordinate_frame, "mask": m.type_mask}) + "\n")
finally:
    fly.kill()
    ap.close()
c.finish(fly)
