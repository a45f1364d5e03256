#!/usr/bin/env python3
"""Compares two `follower replay --telemetry` files of the same clip and model run on two
machines (here: natively on x86_64 with the PyPI ONNX Runtime, and under qemu-arm with Debian's
armhf ONNX Runtime 1.21). Different builds of ONNX Runtime differ in the last bits of a float,
so a pixel right at the threshold may flip; the flight core must agree everywhere else.

  compare_telemetry.py REFERENCE.jsonl OTHER.jsonl [--min-agree 0.95] [--max-centroid-px 0.5]
                       [--max-cmd-mps 0.02]

Exit 1 (with the numbers) when the frame count differs, when fewer than --min-agree of the
frames agree on `detected` and `track`, or when the median centroid difference (frames both
detect) or the median command difference exceeds its bound. Standard library only.
"""
import argparse
import json
import math
import statistics
import sys


def load(path):
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def dist(a, b):
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("reference")
    ap.add_argument("other")
    ap.add_argument("--min-agree", type=float, default=0.95)
    ap.add_argument("--max-centroid-px", type=float, default=0.5)
    ap.add_argument("--max-cmd-mps", type=float, default=0.02)
    a = ap.parse_args()
    ref, oth = load(a.reference), load(a.other)
    problems = []
    if len(ref) != len(oth) or not ref:
        print(f"compare: {len(ref)} frames vs {len(oth)}")
        return 1
    det = sum(r["detected"] == o["detected"] for r, o in zip(ref, oth)) / len(ref)
    trk = sum(r["track"] == o["track"] for r, o in zip(ref, oth)) / len(ref)
    cen = [dist(r["centroid_px"], o["centroid_px"]) for r, o in zip(ref, oth)
           if r["detected"] and o["detected"] and r.get("centroid_px") and o.get("centroid_px")]
    cmd = [dist(r["cmd_body_mps"], o["cmd_body_mps"]) for r, o in zip(ref, oth)]
    nonfinite = [o["frame"] for o in oth if not all(math.isfinite(v) for v in o["cmd_body_mps"])]
    cen_med = statistics.median(cen) if cen else 0.0
    cmd_med = statistics.median(cmd)
    print(f"compare: {len(ref)} frames; detected agrees on {det:.1%}, track state on {trk:.1%}; "
          f"centroid diff median {cen_med:.3g} px (max {max(cen, default=0):.3g}, {len(cen)} frames), "
          f"command diff median {cmd_med:.3g} m/s (max {max(cmd):.3g})")
    if det < a.min_agree:
        problems.append(f"detected agrees on only {det:.1%} < {a.min_agree:.0%}")
    if trk < a.min_agree:
        problems.append(f"track state agrees on only {trk:.1%} < {a.min_agree:.0%}")
    if cen_med > a.max_centroid_px:
        problems.append(f"centroid median diff {cen_med:.3g} px > {a.max_centroid_px}")
    if cmd_med > a.max_cmd_mps:
        problems.append(f"command median diff {cmd_med:.3g} m/s > {a.max_cmd_mps}")
    if nonfinite:
        problems.append(f"non-finite commands at frames {nonfinite[:5]}")
    for p in problems:
        print(f"compare: FAIL: {p}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
