"""``scripts/sim``: run one scenario against the real binary and write results and plots.

    scripts/sim --scenario FILE --out DIR [--model M] [--speed X]
                [--controller binary|oracle] [--record-frames] [--no-plots] [--quiet]

``--model`` is a path or ``siamese`` (default, models/follower_siamese_96x72.onnx) or
``baseline`` (models/follower_baseline_96x72.onnx). ``--speed X`` paces the run at X times real
time; 0 (default) runs as fast as lockstep allows. ``--controller oracle`` replaces the binary
by a ground-truth stand-in (tests of the simulator only). It builds nothing: the binary comes
from ``scripts/setup.sh``.

Writes ``DIR/results.json`` (the metrics of ``followersim.metrics`` plus run information and
the autopilot's events), ``DIR/truth.jsonl`` (contract format), ``DIR/frames.jsonl`` (every
frame's true state and command), ``DIR/fig9.png``, ``DIR/positions_3d.png``,
``DIR/positions_t.png``, and the binary's ``follower.toml``, ``follower.log`` and
``recorder/``. Exit code 0 when the run completed, 2 when it could not run (with the reason).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from . import scenario as scmod
from .runner import RunResult, SimError, run


def write_outputs(res: RunResult, out_dir: Path, plots: bool = True) -> dict:
    from . import metrics

    m = metrics.compute(res)
    doc = metrics.results_json(res, m)
    (out_dir / "results.json").write_text(json.dumps(doc, indent=2) + "\n")
    with open(out_dir / "frames.jsonl", "w") as fh:
        for r in res.records:
            fh.write(json.dumps(dataclasses.asdict(r)) + "\n")
    if plots:
        from . import plots as plmod

        plmod.plot(res, m, out_dir)
    return doc


def summary_line(doc: dict) -> str:
    def cm(k: str) -> str:
        v = doc.get(k)
        return "  n/a" if v is None else f"{v * 100:5.1f}"

    def pct(k: str) -> str:
        v = doc.get(k)
        return " n/a" if v is None else f"{v * 100:3.0f}%"

    return (f"track {cm('track_error_mean_m')} cm (p95 {cm('track_error_p95_m')})  "
            f"loc {cm('localization_error_mean_m')} cm  det {pct('detection_rate')}  "
            f"false-lock {pct('false_lock_frac')}  max cmd {doc['max_cmd_mps']:.3f} m/s  "
            f"chatter {doc['chatter_mps']:.4f} m/s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/sim", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", required=True, help="scenario TOML file (see scripts/scenarios/README.md)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--model", default=None, help="ONNX model path, or siamese | baseline (default siamese)")
    ap.add_argument("--speed", type=float, default=0.0, help="pace at X times real time (0: as fast as possible)")
    ap.add_argument("--controller", choices=("binary", "oracle"), default="binary")
    ap.add_argument("--record-frames", action="store_true", help="also write DIR/frames.y4m")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    if a.speed < 0:
        ap.error("--speed must be >= 0")
    try:
        sc = scmod.load(a.scenario)
    except scmod.ScenarioError as e:
        print(f"sim: {e}", file=sys.stderr)
        return 2
    out = Path(a.out)
    try:
        res = run(sc, out, model=Path(a.model) if a.model and a.model not in ("siamese", "baseline") else a.model,
                  controller=a.controller, speed=a.speed, record_frames=a.record_frames,
                  progress=not a.quiet)
    except SimError as e:
        print(f"sim: {e}", file=sys.stderr)
        return 2
    doc = write_outputs(res, out, plots=not a.no_plots)
    if not a.quiet:
        print(f"{sc.name}: {summary_line(doc)}")
        print(f"results: {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
