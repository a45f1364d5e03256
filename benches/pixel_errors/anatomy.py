"""Where the pixel F1 of issue 12 is lost: target pixels by depth inside the mask, frames by
target size, false positives by distance from the mask, for each model given, on one greenscreen
test block (followerml's test bank, h_m = 0.85). Writes a JSON beside this file.

    PYTHONPATH=scripts .venv/bin/python benches/pixel_errors/anatomy.py OUT.json BLOCK PAIRS MODEL...

MODEL: an exported .onnx, a run's final.pt or a checkpoint.pt.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from followerml import evaluate, inject
from followerml.train import load_final

DEPTHS = ((0.0, 1.01), (1.01, 2.01), (2.01, 3.01), (3.01, 1e9))  # px from the mask's edge (1 = edge pixel)
AREAS = ((1, 20), (20, 60), (60, 150), (150, 400), (400, 10**6))  # target pixels per frame at 96x72


def anatomy(p: np.ndarray, masks: np.ndarray) -> dict:
    fire = p >= evaluate.H_M
    depth = np.zeros(masks.shape, np.float32)
    near2 = np.zeros(masks.shape, bool)
    for i, m in enumerate(masks):
        if m.any():
            depth[i] = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, 3)
            near2[i] = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 3) <= 2
    by_depth = []
    for lo, hi in DEPTHS:
        s = masks & (depth >= lo) & (depth < hi)
        by_depth.append({"depth_px": [lo, hi], "target_px": int(s.sum()),
                         "recall_at_h_m": float(fire[s].mean()) if s.any() else None,
                         "share_p_zero": float((p[s] == 0).mean()) if s.any() else None})
    area = masks.reshape(len(masks), -1).sum(1)
    by_area = []
    for lo, hi in AREAS:
        sel = ((area >= lo) & (area < hi))[:, None, None]
        tp = int((fire & masks & sel).sum())
        fp = int((fire & ~masks & sel).sum())
        n_t = int((masks & sel).sum())
        by_area.append({"target_px_per_frame": [lo, hi], "frames": int(sel.sum()), "target_px": n_t,
                        "recall_at_h_m": tp / n_t if n_t else None,
                        "precision_at_h_m": tp / (tp + fp) if tp + fp else None})
    fp = fire & ~masks
    far = evaluate.far_masks(masks)
    return {"target_px": int(masks.sum()), "fired_px": int(fire.sum()),
            "share_target_p_zero": float((p[masks] == 0).mean()),
            "by_depth": by_depth, "by_target_area": by_area,
            "false_positives": {"px": int(fp.sum()), "within_2px_of_mask": int((fp & near2).sum()),
                                "far": int((fp & far).sum())}}


def main(argv: list[str]) -> int:
    out, block, pairs, models = Path(argv[0]), int(argv[1]), int(argv[2]), argv[3:]
    torch.set_num_threads(1)
    bank = inject.load_or_build(inject.test_spec(block, pairs), progress=False)
    frames = bank.frames.reshape(-1, *bank.frames.shape[2:])
    masks = bank.masks.reshape(-1, *bank.masks.shape[2:])
    result = {"block": block, "test_pairs": pairs, "h_m": evaluate.H_M, "models": {}}
    for m in models:
        net = m if m.endswith(".onnx") else load_final(m)[0]
        result["models"][m] = anatomy(evaluate.heatmaps(net, frames), masks)
        a = result["models"][m]
        print(f"{m}: target P=0 {a['share_target_p_zero']:.2f}; recall by depth "
              + ", ".join(f"{d['recall_at_h_m']:.2f}" for d in a["by_depth"] if d["recall_at_h_m"] is not None)
              + f"; FP {a['false_positives']['px']} ({a['false_positives']['within_2px_of_mask']} within 2 px)")
    out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
