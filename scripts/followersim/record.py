"""Records the bundled sample flight: ``tests/fixtures/sample_flight.y4m`` + ``_truth.jsonl``.

    PYTHONPATH=scripts .venv/bin/python -m followersim.record [--controller binary|oracle]
                                                               [--model M] [--out-dir DIR]

One simulated flight, 8 s at 30 fps (240 frames of 96 x 72 mono, about 1.7 MB): the procedural
quadcopter only (never the authors' footage: the background is a scikit-image photograph, not
the laboratory video), flying a slice of the vertical circle 2 m ahead, with a robot and a few
one-frame blobs, and a 1 s occlusion near the end so that a replay shows the leader lost and
found again. The frames are what the follower's camera saw in closed loop, with the real binary
and the shipped Siamese model when both exist (``--controller binary``, the default), else with
the ground-truth stand-in. The truth file is the contract's format: one
``{"frame", "t", "visible", "leader_cam_m"}`` object per frame.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from . import binary as binmod
from . import scenario as scmod
from .runner import SimError, run

SAMPLE = {
    "name": "sample_flight",
    "description": "the bundled sample: 8 s of the vertical circle, procedural leader, photo wall",
    "duration_s": 8.0,
    "fps": 30.0,
    "seed": 21,
    "leader": {"airframe": "procedural", "path": "circle", "plane": "yz", "radius_m": 0.5,
               "period_s": 24.0, "ramp_s": 1.0, "hidden": [[5.5, 6.5]]},
    "autopilot": {"offboard_at_s": 1.5},
    "background": {"kind": "photo", "photo": "brick"},
    "clutter": {"robots": 1, "blobs_per_s": 1.0},
    "metrics": {"settle_s": 1.0},
}
MAX_BYTES = 2 * 1024 * 1024


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="followersim.record", description=__doc__.split("\n\n")[0])
    ap.add_argument("--controller", choices=("binary", "oracle"), default="binary")
    ap.add_argument("--model", default="siamese")
    ap.add_argument("--out-dir", default=str(binmod.REPO / "tests" / "fixtures"))
    a = ap.parse_args(argv)
    sc = scmod.from_dict(SAMPLE, source="followersim/record.py")
    assert sc.leader.airframe == "procedural" and sc.background.kind == "photo", \
        "the bundled sample must not contain the authors' pixels"
    with tempfile.TemporaryDirectory() as tmp:
        try:
            res = run(sc, Path(tmp), model=a.model, controller=a.controller, record_frames=True, progress=False)
        except SimError as e:
            print(f"record: {e}", file=sys.stderr)
            return 2
        y4m = Path(tmp) / "frames.y4m"
        if y4m.stat().st_size > MAX_BYTES:
            print(f"record: {y4m.stat().st_size} bytes is over the {MAX_BYTES} limit", file=sys.stderr)
            return 1
        out = Path(a.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(y4m, out / "sample_flight.y4m")
        shutil.copyfile(Path(tmp) / "truth.jsonl", out / "sample_flight_truth.jsonl")
    from . import metrics

    m = metrics.compute(res)
    print(f"record: wrote {out / 'sample_flight.y4m'} ({len(res.records)} frames, controller {a.controller}, "
          f"model {res.info.get('model')}); track {m['track_error_mean_m']} m, loc {m['localization_error_mean_m']} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
