"""Inspection grid: injected pairs with their mask outlines, for a person to check by eye.

Written to out/inspect/ (never into the repository: it contains the authors' pixels). Each tile
shows frame t and its partner t+d side by side at 2x, the mask outline in red, and the source
(greenscreen frame index or "proc") with d.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from . import inject, paths


def grid(bank: inject.Bank, n: int, cols: int = 3, zoom: int = 2) -> np.ndarray:
    tiles = []
    for i in range(min(n, len(bank))):
        pair = np.hstack([bank.frames[i, 0], np.full((bank.frames.shape[2], 2), 255, np.uint8),
                          bank.frames[i, 1]])
        pair = cv2.resize(pair, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST)
        tile = cv2.cvtColor(pair, cv2.COLOR_GRAY2BGR)
        w = bank.frames.shape[3]
        for k, x0 in ((0, 0), (1, (w + 2) * zoom)):
            m = cv2.resize(bank.masks[i, k].astype(np.uint8), None, fx=zoom, fy=zoom,
                           interpolation=cv2.INTER_NEAREST)
            cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(tile, [c + np.array([x0, 0]) for c in cs], -1, (0, 0, 255), 1)
        src = "proc" if bank.gs_index[i] < 0 else f"gs {bank.gs_index[i]}"
        cv2.putText(tile, f"{src} d={int(bank.offset[i]):+d}", (3, 11), cv2.FONT_HERSHEY_SIMPLEX,
                    0.35, (0, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[r:r + cols]) for r in range(0, len(tiles), cols)]
    return np.vstack(rows)


def run(args: argparse.Namespace) -> int:
    spec = inject.BankSpec(n_pairs=args.n, seed=args.seed)
    bank = inject.build_bank(spec, progress=False)
    default = paths.ensure_dir(paths.OUT_DIR / "inspect") / f"pairs_seed{args.seed}.png"
    out = Path(args.out) if args.out else default
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), grid(bank, args.n))
    print(f"wrote {out}")
    return 0
