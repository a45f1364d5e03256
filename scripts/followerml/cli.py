"""Command line of the training side: ``python -m followerml <command> ...``.

Run from the repository root with ``PYTHONPATH=scripts .venv/bin/python -m followerml ...``
or through the wrapper ``scripts/followerml.sh ...`` (which does exactly that).

Commands:
  train     train a model (see train.py; works under torchrun for DDP)
  calibrate measure an exported model's blob area gain (calibrate.py)
  evaluate  pixel P/R of run folders on held-out test banks (JSON + plot)
  webcam    strip of real webcam frames with each model's heatmap
  export    final.pt -> self-contained ONNX (opset 17) + onnxruntime parity + model card
  inspect   PNG grid of injected pairs with mask outlines, in out/inspect/
  fixtures  replay clip (procedural quadcopter only) and golden frames for the Rust side
  fill      print the procedural airframe's [leader] silhouette_fill, side and top areas
  forward-golden  rewrite tests/fixtures/forward_model_golden.json (forward.py; --check compares)
  label     hand labels of the webcam clip: contact sheets, check sheets, metrics (labels.py)
  rangefit  fit a model's range model (blob features -> silhouette pixels, with a spread; rangefit.py)
  interpolate  weights (1 - alpha) A + alpha B of two trained models, for export (interpolate.py)
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="followerml", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)

    from . import train

    train.add_args(sub.add_parser("train", help="train a model"))

    from . import evaluate

    evaluate.add_args(sub.add_parser("evaluate", help="P/R on held-out test banks"))
    pw = sub.add_parser("webcam", help="webcam strip with heatmaps")
    pw.add_argument("models", nargs="+", help="ONNX files")
    pw.add_argument("--out", default=None)

    pe = sub.add_parser("export", help="export final.pt to ONNX with a model card")
    pe.add_argument("checkpoint")
    pe.add_argument("onnx")
    pe.add_argument("--dynamic", action="store_true", help="dynamic H and W (multiples of 8)")
    pe.add_argument("--eval", default=None, help="evaluation JSON to quote in the model card")
    pe.add_argument("--name", default=None, help="model name for the card")
    pe.add_argument("--size", type=train.parse_size, default=None,
                    help="fixed input WxH of the file (default: the size the model was trained at)")
    pe.add_argument("--area-gain", default="auto",
                    help="blob area gain stored in the file: auto (measured on the procedural airframe, and "
                         "on the greenscreen test banks when the authors' data are present), none, or a number")

    from . import calibrate

    calibrate.add_args(sub.add_parser("calibrate", help="measure a model's blob area gain"))

    pi = sub.add_parser("inspect", help="grid of injected pairs with mask outlines")
    pi.add_argument("--n", type=int, default=24)
    pi.add_argument("--seed", type=int, default=0)
    pi.add_argument("--out", default=None)

    pf = sub.add_parser("fixtures", help="replay clip and golden frames for the Rust side")
    pf.add_argument("--golden-model", default=None, help="ONNX model for the golden frames")
    pf.add_argument("--no-clip", action="store_true")

    fl = sub.add_parser("fill", help="print the procedural airframe's [leader] area model")
    fl.add_argument("--json", default=None, help="also write the whole fit to this JSON file")
    pg = sub.add_parser("forward-golden", help="rewrite the forward model's golden file (forward.py)")
    pg.add_argument("--check", action="store_true", help="compare with the file instead")

    from . import labels

    labels.add_args(sub.add_parser("label", help="webcam hand labels: sheets, check, eval"))

    from . import rangefit

    rangefit.add_args(sub.add_parser("rangefit", help="fit the model's range model from blob features"))

    from . import interpolate

    interpolate.add_args(sub.add_parser("interpolate", help="weights (1 - alpha) A + alpha B of two models"))

    args = p.parse_args(argv)
    if args.cmd == "train":
        return train.run(args)
    if args.cmd == "evaluate":
        return evaluate.run(args)
    if args.cmd == "calibrate":
        return calibrate.run(args)
    if args.cmd == "webcam":
        from pathlib import Path

        from . import paths

        out = Path(args.out) if args.out else paths.OUT_DIR / "eval" / "webcam_strip.png"
        print(f"wrote {evaluate.webcam_strip([Path(m) for m in args.models], out)}")
        return 0
    if args.cmd == "export":
        from . import export

        return export.run(args)
    if args.cmd == "inspect":
        from . import inspection as insp

        return insp.run(args)
    if args.cmd == "fixtures":
        from . import fixtures

        return fixtures.run(args)
    if args.cmd == "label":
        return labels.run(args)
    if args.cmd == "rangefit":
        return rangefit.run(args)
    if args.cmd == "interpolate":
        return interpolate.run(args)
    if args.cmd == "forward-golden":
        from . import forward

        return forward.main(["golden"] + (["--check"] if args.check else []))
    if args.cmd == "fill":
        from . import render

        m = render.apparent_area_model()
        print(f"silhouette_fill = {m['fill']:.3f}\nside_area_m2 = {m['side_m2']:.4f}\ntop_area_m2 = {m['top_m2']:.3f}\n"
              f"bottom_area_m2 = {m['bottom_m2']:.3f}\n"
              f"elevation_gain = [{', '.join(f'{g:.3f}' for g in m['elevation_gain'])}]\n"
              f"# least squares over 1.5-4 m, |q| <= 0.2: median relative residual {m['median_rel_residual']:.3f} "
              f"({m['median_rel_residual_linear']:.3f} without elevation_gain)")
        if args.json:
            import json
            from pathlib import Path

            Path(args.json).write_text(json.dumps({"command": "scripts/followerml.sh fill --json " + args.json, **m},
                                                  indent=1) + "\n")
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
