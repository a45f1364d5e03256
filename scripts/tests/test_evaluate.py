"""Precision/recall bookkeeping of the evaluation, on hand-made heatmaps."""

from __future__ import annotations

import numpy as np
import pytest

from followerml import evaluate


def test_pr_at_threshold_by_hand() -> None:
    masks = np.zeros((1, 40, 40), bool)
    masks[0, 10:20, 10:20] = True  # 100 target pixels
    p = np.zeros((1, 40, 40), np.float32)
    p[0, 10:20, 10:15] = 0.9  # 50 target pixels above h_m
    p[0, 10:20, 15:20] = 0.5  # 50 target pixels below h_m
    p[0, 21, 10:15] = 0.95  # 5 near false positives (1 px from the target)
    p[0, 35, 30:34] = 1.0  # 4 far false positives
    h = evaluate.pixel_histograms(p, masks)
    s = evaluate.summarise(h)
    a = s["at_h_m"]
    assert a["recall"] == pytest.approx(0.5)
    assert a["fp_pixels"] == 9 and a["far_fp_pixels"] == 4
    assert a["precision"] == pytest.approx(50 / 59)
    assert a["frames_with_far_fp"] == 1
    # recall 0.9 needs the 0.5 pixels: threshold 0.5, all 9 FP still count
    r9 = s["at_recall"]["0.9"]
    assert r9["threshold"] == pytest.approx(0.5) and r9["fp_pixels"] == 9
    assert s["pixels"]["target"] == 100


def test_far_mask_distance() -> None:
    m = np.zeros((1, 30, 30), bool)
    m[0, 15, 15] = True
    far = evaluate.far_masks(m)[0]
    assert not far[15, 25]  # exactly 10 px away: not far
    assert far[15, 26]  # 11 px
    assert not far[15, 20]
    assert far[0, 0]
