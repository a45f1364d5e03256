"""Weight interpolation between two trained models of the same network (WiSE-FT, Wortsman et
al. 2022): ``(1 - alpha) * A + alpha * B``, parameter by parameter, with no training after it.

Why: campaign2 trains the shipped model on for millions of passes and it gains on the
procedural simulator and the greenscreen banks while it drifts on the real webcam frames
(``models/campaign2/capture_ab.json``: flight pick 146 of 167 at 4.05 M against the shipped 166).
Both start from the same weights, so the straight line between them stays in one basin; a point
on it keeps much of each end (alpha 0.25: flight pick 164 of 167; alpha 0.5: 161, and a summed
simulator track of 433.6 cm, between the checkpoint's 352.0 and the shipped model's 463.6). The
output is a checkpoint that ``followerml export`` takes like any ``final.pt``, with the mix in
its metadata and model card.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import torch


def interpolate(a: Path, b: Path, alpha: float) -> dict[str, Any]:
    """The checkpoint ``(1 - alpha) * a + alpha * b`` (each an ONNX export, final.pt or
    checkpoint.pt of the Table I network); its metadata is ``b``'s with ``interpolated`` added."""
    from .train import load_final, passes_in_all

    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha {alpha}: must be in [0, 1]")
    ma, meta_a = load_final(a)
    mb, meta_b = load_final(b)
    sa, sb = ma.state_dict(), mb.state_dict()
    state = {k: (1.0 - alpha) * sa[k] + alpha * sb[k] for k in sb}
    meta = dict(meta_b, interpolated={"a": str(a), "b": str(b), "alpha": alpha,
                                      "a_passes": passes_in_all(meta_a), "b_passes": passes_in_all(meta_b)})
    return {"model": state, "meta": meta}


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("a", type=Path, help="model A (.onnx, final.pt or checkpoint.pt): alpha 0")
    p.add_argument("b", type=Path, help="model B: alpha 1")
    p.add_argument("--alpha", type=float, required=True, help="weight of B, in [0, 1]")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (for followerml export)")


def run(args: argparse.Namespace) -> int:
    for path in (args.a, args.b):
        if not path.is_file():
            raise SystemExit(f"interpolate: {path}: no such file")
    try:
        ck = interpolate(args.a, args.b, args.alpha)
    except ValueError as e:
        raise SystemExit(f"interpolate: {e}") from None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ck, args.out)
    print(f"wrote {args.out}: {1 - args.alpha:g} x {args.a} + {args.alpha:g} x {args.b}")
    return 0
