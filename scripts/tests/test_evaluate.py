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
    # The curve's best: every target pixel and the 9 FP from just above 0 up to 0.5.
    b = s["best_f1"]
    assert b["f1"] == pytest.approx(2 * (100 / 109) / (1 + 100 / 109))
    assert 0.0 < b["threshold"] <= 0.5 and b["recall"] == pytest.approx(1.0)


def test_far_mask_distance() -> None:
    m = np.zeros((1, 30, 30), bool)
    m[0, 15, 15] = True
    far = evaluate.far_masks(m)[0]
    assert not far[15, 25]  # exactly 10 px away: not far
    assert far[15, 26]  # 11 px
    assert not far[15, 20]
    assert far[0, 0]


def test_equal_recall_is_interpolated() -> None:
    """Recall 0.75 lies between the thresholds that give 1.0 and 0.5: the figures are halfway."""
    masks = np.zeros((2, 40, 40), bool)
    masks[:, 10:20, 10:20] = True
    p = np.zeros((2, 40, 40), np.float32)
    p[:, 10:20, 10:15] = 0.9  # half the target high
    p[:, 10:20, 15:20] = 0.5  # half low
    p[0, 35, 30:34] = 0.7  # far FP in frame 0 between the two levels
    s = evaluate.summarise(evaluate.pixel_histograms(p, masks))
    e = s["equal_recall"]["0.7"]
    c = evaluate.pr_curve(evaluate.pixel_histograms(p, masks))
    # Between threshold 0.5 (recall 1, 4 far px, 1 frame) and 0.501 (recall 0.5, 4 far px up to 0.7).
    assert e["recall"] == 0.7 and 0.5 <= e["threshold"] <= 0.501
    assert e["far_fp_pixels"] == pytest.approx(4.0) and e["frames_with_far_fp"] == pytest.approx(1.0)
    assert e["precision"] == pytest.approx(c["precision"][500] + 0.6 * (c["precision"][501] - c["precision"][500]))
    assert s["at_h_m"]["f1"] == pytest.approx(2 * 1.0 * 0.5 / 1.5)
    # A curve that never reaches the level is not compared there.
    assert evaluate.at_equal_recall(c, 1.01) is None


def test_frames_with_far_fp_follow_the_threshold() -> None:
    masks = np.zeros((3, 30, 30), bool)
    masks[:, 5:8, 5:8] = True
    p = np.zeros((3, 30, 30), np.float32)
    p[0, 25, 25], p[1, 25, 25], p[2, 25, 25] = 0.2, 0.6, 0.95
    c = evaluate.pr_curve(evaluate.pixel_histograms(p, masks))
    assert c["frames_with_far_fp"][100] == 3 and c["frames_with_far_fp"][500] == 2
    assert c["frames_with_far_fp"][900] == 1 and c["frames_with_far_fp"][960] == 0


def _group(recalls_reached: float) -> dict:
    """A summarise()-shaped group whose curve reaches recall ``recalls_reached``."""
    eq = {str(r): ({"recall": r, "precision": 0.5, "far_fp_pixels": 10.0 * r} if r <= recalls_reached else None)
          for r in evaluate.RECALL_LEVELS}
    return {"equal_recall": eq}


def test_common_recall_is_the_highest_level_every_group_reaches() -> None:
    assert evaluate.common_recall({"ws=0": _group(0.35), "ws=0.1": _group(0.25)}) == 0.2
    assert evaluate.common_recall({"ws=0": _group(0.95)}) == 0.9
    assert evaluate.common_recall({"ws=0": _group(0.95), "ws=0.1": _group(0.05)}) is None
    assert evaluate.common_recall({}) is None


def _webcam(hits: int, present: int, far: int, share: float) -> dict:
    return {"present": present, "hits": hits, "wrong": present - hits, "misses": 0, "frames": present,
            "far_fp_frames": {"all": far}, "static": {"share": share}}


def test_webcam_groups_sum_each_groups_runs() -> None:
    per_run = {"a": {"ws": 0.1, "webcam": _webcam(160, 167, 3, 0.1)},
               "b": {"ws": 0.1, "webcam": _webcam(150, 167, 9, 0.3)},
               "c": {"ws": 0.0, "webcam": _webcam(100, 167, 20, 0.5)},
               "d": {"ws": 0.0}}  # scored without --webcam: left out
    g = evaluate.webcam_groups(per_run)
    assert set(g) == {"ws=0.1", "ws=0.0"}
    s = g["ws=0.1"]
    assert s["runs"] == 2 and s["hits"] == 310 and s["present"] == 334 and s["wrong"] == 24
    assert s["hit_rate"] == pytest.approx(310 / 334) and s["far_fp_frame_rate"] == pytest.approx(12 / 334)
    assert s["static_share_mean"] == pytest.approx(0.2)
    assert g["ws=0.0"]["runs"] == 1 and g["ws=0.0"]["far_fp_frames"] == 20


def test_model_card_compares_groups_at_their_common_recall(tmp_path) -> None:
    from followerml import export

    onnx = tmp_path / "m.onnx"
    onnx.write_bytes(b"x")
    at = {"precision": 0.5, "recall": 0.3, "fp_pixels": 7, "far_fp_pixels": 3, "frames_with_far_fp": 2}
    groups = {"ws=0.0": {**_group(0.35), "at_h_m": at, "frames": 8},
              "ws=0.1": {**_group(0.25), "at_h_m": at, "frames": 8}}
    ev = {"h_m": 0.85, "far_px": 10.0, "common_recall": evaluate.common_recall(groups), "groups": groups,
          "webcam_groups": evaluate.webcam_groups({"a": {"ws": 0.1, "webcam": _webcam(160, 167, 3, 0.1)}}),
          "runs": {}}
    card = export.model_card("m", onnx, {}, {"max_abs_P": 0.0, "max_abs_H": 0.0}, False, ev)
    assert "| precision @recall 0.2 | far FP px @recall 0.2 |" in card
    assert "| ws=0.1 | 0.5000 | 0.3000 | 7 | 3 | 2 / 8 | 0.5000 | 2 |" in card
    assert "| ws=0.1 | 1 | 0.958 | 7 | 3 / 167 | 0.100 |" in card


def test_card_section_is_rewritten_in_place(tmp_path) -> None:
    card = tmp_path / "m.md"
    card.write_text("# m\n\n## Training\n- t\n\n## Evaluation\nold figures\n\nRuns: old\n\n"
                    "## Blob area gain on airframes calibration never saw\n\nv\n\n## Fitted range model\n\nf\n\n"
                    "Exported 2026-12-15.\n")
    at = {"precision": 0.5, "recall": 0.3, "fp_pixels": 7, "far_fp_pixels": 3, "frames_with_far_fp": 2}
    groups = {"ws=0.1": {**_group(0.25), "at_h_m": at, "frames": 8}}
    res = {"note": "the recipe's folds, not this model", "h_m": 0.85, "far_px": 10.0,
           "common_recall": 0.2, "groups": groups, "runs": {}}
    evaluate.write_card_section(card, res)
    evaluate.write_card_section(card, res)  # twice: still one section
    text = card.read_text()
    assert "old figures" not in text and text.count("## Evaluation") == 1
    assert text.index("## Training") < text.index("## Evaluation\nthe recipe's folds, not this model") \
        < text.index("## Blob area gain") < text.index("## Fitted range model") < text.index("Exported")
    assert "| ws=0.1 | 0.5000 | 0.3000 | 7 | 3 | 2 / 8 | 0.5000 | 2 |" in text


def test_equal_recall_never_reaches_past_the_last_positive_threshold() -> None:
    """Half the target has P = 0: recall is 0.5 from threshold 0.001 up, so recall 0.7 exists only
    at threshold 0, where everything fires; no comparison there."""
    masks = np.zeros((1, 40, 40), bool)
    masks[0, 10:20, 10:20] = True
    p = np.zeros((1, 40, 40), np.float32)
    p[0, 10:20, 10:15] = 0.9
    s = evaluate.summarise(evaluate.pixel_histograms(p, masks))
    assert s["equal_recall"]["0.7"] is None
    assert s["equal_recall"]["0.5"]["recall"] == 0.5
    assert evaluate.common_recall({"a": s}) == 0.5


def test_evaluate_refuses_a_missing_run_or_card_before_evaluating(tmp_path, capsys) -> None:
    import argparse

    ap = argparse.ArgumentParser()
    evaluate.add_args(ap)
    args = ap.parse_args([str(tmp_path / "no_run"), "--json", str(tmp_path / "e.json"),
                          "--card", str(tmp_path / "missing.md")])
    assert evaluate.run(args) == 2
    assert "no final.pt or checkpoint.pt in" in capsys.readouterr().err
    run = tmp_path / "run"
    run.mkdir()
    (run / "final.pt").write_bytes(b"")
    args = ap.parse_args([str(run), "--json", str(tmp_path / "e.json"), "--card", str(tmp_path / "missing.md")])
    assert evaluate.run(args) == 2
    assert "no model card" in capsys.readouterr().err and not (tmp_path / "e.json").exists()


def test_model_card_says_what_the_banks_held_and_when_the_recipe_changed(tmp_path) -> None:
    """The card's data line follows the bank spec actually trained on, not the spec's defaults."""
    import dataclasses

    from followerml import export, inject

    onnx = tmp_path / "m.onnx"
    onnx.write_bytes(b"x")
    plain = dataclasses.asdict(inject.BankSpec(camera_looks=False, hard_negatives=False, frac_indoor=0.0, frac_hand=0.0))
    meta = {"bank": {"spec": plain, "n_pairs": 20000, "n_greenscreen": 14000, "n_procedural": 6000},
            "bank_every": 500000, "bank_change": [[9, "frac_capture", 0.5], [9, "hard_negatives", True]]}
    card = export.model_card("m", onnx, meta, {"max_abs_P": 0.0, "max_abs_H": 0.0}, False, None)
    assert "no camera looks (contrast, brightness and 3.0 gray levels of sensor noise), exact procedural masks" in card
    assert "people and dark static objects" not in card and "indoor" not in card
    assert "; from bank 9 on, frac_capture = 0.5; from bank 9 on, hard_negatives = True" in card
    full = export.bank_recipe(dataclasses.asdict(inject.BankSpec(frac_capture=0.5)))
    assert full.startswith("camera looks (") and "0.25 of the backgrounds procedural indoor scenes" in full
    assert "0.5 of those pairs through the webcam's capture size" in full and "people and dark static objects" in full
