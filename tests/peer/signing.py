#!/usr/bin/env python3
"""MAVLink 2 signing, over UDP. The binary's config names the key file (--key here).

--peer-key right: the autopilot signs with the same key. Its signed HEARTBEATs are accepted
    (the binary adopts its system id and follows once the pilot is in OFFBOARD), and every
    message from the binary is signed with a signature that verifies with the key.
--peer-key wrong: the autopilot signs with another key. The binary refuses its messages (it
    never finds the autopilot, keeps its own system id, never follows although the autopilot
    reports OFFBOARD and armed), and the autopilot, checking with its key, finds the binary's
    signatures invalid.
--peer-key none: the autopilot does not sign: refused like a wrong key.
"""

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from peer import PX4_OFFBOARD, Autopilot, Checks, Fly, UdpTransport, common_args, is_zero, now  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

p = common_args()
p.add_argument("--peer-key", choices=["right", "wrong", "none"], required=True)
args = p.parse_args()
out = Path(args.out)
key = Path(args.key).read_bytes()
assert len(key) == 32
peer_key = {"right": key, "wrong": bytes(b ^ 0x5A for b in key), "none": None}[args.peer_key]
c = Checks(f"signing-{args.peer_key}")
# The pilot is already in OFFBOARD and armed: only the signature decides.
ap = Autopilot(UdpTransport(), sysid=7, kind="px4", key=peer_key, verify_key=peer_key or key, mode=PX4_OFFBOARD, armed=True)
fly = Fly(args.bin, args.config, f"udpout:127.0.0.1:{ap.tr.port}", out, fps=20)

try:
    c.check("the binary streams", ap.wait_for(lambda: len(ap.setpoints()) > 20, 30))
    time.sleep(3.0)
    msgs = list(ap.log)
    signed = [r for r in msgs if r.msg._header.incompat_flags & mav.MAVLINK_IFLAG_SIGNED]
    c.check("every message from the binary is signed", msgs and len(signed) == len(msgs), f"{len(signed)}/{len(msgs)}")
    hb_ids = {r.msg.get_srcSystem() for r in ap.msgs("HEARTBEAT", now() - 1.5, now())}
    sps = ap.setpoints(now() - 1.5, now())
    good, bad = ap.verify.signing.goodsig_count, ap.verify.signing.badsig_count
    if args.peer_key == "right":
        c.check("the binary's signatures verify with the key", good > 0 and bad == 0, f"good {good}, bad {bad}")
        c.check("signed autopilot HEARTBEATs accepted: the binary adopts system id 7", hb_ids == {7}, f"{hb_ids}")
        c.check("and follows in OFFBOARD", sps and sum(not is_zero(r.msg) for r in sps) >= 0.8 * len(sps), f"{len(sps)}")
        c.check("STATUSTEXT 'autopilot found'", any(t.startswith("autopilot found") for t in ap.texts()))
    else:
        if args.peer_key == "wrong":
            c.check("the binary's signatures do not verify with the wrong key", bad > 0 and good == 0, f"good {good}, bad {bad}")
        c.check("autopilot refused: the binary keeps its own system id (1)", hb_ids == {1}, f"{hb_ids}")
        c.check("refused: never follows (all zero)", all(is_zero(r.msg) for r in ap.setpoints()))
        c.check("refused: no 'autopilot found'", not any(t.startswith("autopilot found") for t in ap.texts()), f"{ap.texts()}")
        c.check("refused: setpoints addressed to the default system", all(r.msg.target_system == 1 for r in sps))
    fly.close_input()
    c.check("exit 0", fly.wait(5.0) == 0)
finally:
    fly.kill()
    ap.close()
c.finish(fly)
