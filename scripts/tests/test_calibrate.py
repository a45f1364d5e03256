"""Blob area gain: the per-frame ratio by hand, and the metadata round trip through onnxruntime."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from followerml import calibrate, export
from followerml.model import FollowerNet


def test_frame_gain_takes_the_component_overlapping_the_mask_most() -> None:
    mask = np.zeros((20, 30), bool)
    mask[5:15, 5:15] = True  # 100 px
    heat = np.zeros((20, 30), np.float32)
    heat[8:12, 6:14] = 1.0  # 32 px inside the mask
    heat[0:2, 25:30] = 5.0  # 10 px of clutter, away from the mask
    assert calibrate.frame_gain(heat, mask) == pytest.approx(0.32)
    heat[7:13, 4:16] = 0.9  # grows past the mask edge: 72 px, one component
    assert calibrate.frame_gain(heat, mask) == pytest.approx(0.72)
    assert calibrate.frame_gain(np.zeros_like(heat), mask) is None
    only_clutter = np.zeros_like(heat)
    only_clutter[0:2, 25:30] = 1.0
    assert calibrate.frame_gain(only_clutter, mask) is None
    heat[:] = 0.84  # below h_m everywhere
    assert calibrate.frame_gain(heat, mask) is None


def test_gain_is_stored_in_the_model_file_and_onnxruntime_reads_it(tmp_path: Path) -> None:
    import onnxruntime as ort

    p = tmp_path / "m.onnx"
    export.export_onnx(FollowerNet().eval(), p)
    assert calibrate.read_gain(p) is None
    calibrate.write_gain(p, 0.5)
    calibrate.write_gain(p, 0.7123)  # replaces, never duplicates
    assert calibrate.read_gain(p) == pytest.approx(0.7123)
    sess = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta == {calibrate.METADATA_KEY: "0.7123"}
    x = np.random.default_rng(0).random((1, 1, 72, 96), dtype=np.float32)
    assert sess.run(None, {"frame": x})[0].shape == (1, 1, 72, 96)


def test_frame_gain_with_a_coverage_mask_counts_its_area() -> None:
    cover = np.zeros((20, 30), np.float32)
    cover[5:15, 5:15] = 1.0
    cover[5:15, 15] = 0.5  # a half-covered column: 5 px more silhouette, and overlap
    heat = np.zeros((20, 30), np.float32)
    heat[6:14, 14:17] = 1.0  # 24 px touching only the edge and the half column
    assert calibrate.frame_gain(heat, cover) == pytest.approx(24 / 105)
    cover[5:15, 15] = 0.4  # under half: no longer counts as touched
    heat[6:14, 14] = 0.0
    assert calibrate.frame_gain(heat, cover) is None


def test_procedural_frames_are_deterministic_and_cover_the_airframe() -> None:
    a = list(calibrate.procedural_frames(4, 96, 72, seed=3))
    b = list(calibrate.procedural_frames(4, 96, 72, seed=3))
    for (fa, ca), (fb, cb) in zip(a, b):
        assert fa.dtype == np.uint8 and fa.shape == (72, 96) and np.array_equal(fa, fb)
        assert np.array_equal(ca, cb) and 0.0 <= ca.min() and ca.max() <= 1.0
    # 1-5 m away: at least a few pixels of silhouette on most frames, never the whole image.
    areas = [float(c.sum()) for _, c in calibrate.procedural_frames(20, 96, 72, seed=4)]
    assert sum(a >= 6 for a in areas) >= 12 and max(areas) < 0.2 * 96 * 72
    assert not np.array_equal(a[0][0], next(calibrate.procedural_frames(1, 96, 72, seed=5))[0])


def test_the_stored_gain_holds_on_frames_calibration_never_saw() -> None:
    """The flight binary divides the blob area by follower.blob_area_gain. On procedural frames
    from a seed the calibration never drew, the blob area over the stored gain must match the
    true silhouette's area (median within 15 %): the gain generalises, it is not just what the
    calibration function returns on its own frames."""
    repo = Path(__file__).resolve().parents[2]
    model = repo / "models" / "follower_siamese_96x72.onnx"
    if not model.is_file():
        pytest.skip("no shipped model")
    stored = calibrate.read_gain(model)
    assert stored is not None and 0.5 < stored < 1.5
    heat, (w, h) = calibrate._heatmap_fn(model)
    frames = calibrate.procedural_frames(300, w, h, seed=calibrate.PROCEDURAL_SEED + 7)
    gains, eligible = calibrate._frame_gains(heat, frames, 6, calibrate.THRESHOLD)
    assert len(gains) > 0.6 * eligible > 100
    corrected = np.array(gains) / stored
    assert 0.85 < float(np.median(corrected)) < 1.15, float(np.median(corrected))
    # The real quadcopter's gain is stored too, under its own key, and differs.
    gs = calibrate.read_gain(model, calibrate.GREENSCREEN_KEY)
    assert gs is not None and abs(gs - stored) > 0.1


def test_both_keys_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "m.onnx"
    export.export_onnx(FollowerNet().eval(), p)
    calibrate.write_gain(p, 0.9)
    calibrate.write_gain(p, 0.6, calibrate.GREENSCREEN_KEY)
    calibrate.write_gain(p, 0.95)
    assert calibrate.read_gain(p) == pytest.approx(0.95)
    assert calibrate.read_gain(p, calibrate.GREENSCREEN_KEY) == pytest.approx(0.6)


def test_the_committed_variant_figures_are_what_the_models_give() -> None:
    """Issue 15.8: the blob area gain measured on airframe variants the calibration never saw
    (benches/range/blob_area_gain_variants.json, `followerml calibrate MODEL --variants JSON`) is
    re-measured here, deterministically, for the shipped Siamese model. The figure says how far the
    gain carries over: 0.61 of it on the variants against 1.10 on the calibrated airframe."""
    import json

    repo = Path(__file__).resolve().parents[2]
    model = repo / "models" / "follower_siamese_96x72.onnx"
    committed = json.loads((repo / "benches" / "range" / "blob_area_gain_variants.json").read_text())
    want = committed[model.name]
    got = calibrate.variant_gain(model)
    assert got["stored_gain"] == pytest.approx(want["stored_gain"]), "the model file changed: re-measure"
    for k in ("calibrated_airframe", "airframe_variants"):
        assert got[k]["frames"] == want[k]["frames"], k
        assert got[k]["over_stored_median"] == pytest.approx(want[k]["over_stored_median"], abs=1e-6), k
    assert got["airframe_variants"]["frames"] > 100 and got["calibrated_airframe"]["frames"] > 100


def test_the_variant_figures_go_into_the_card_once_before_the_range_fit(tmp_path: Path) -> None:
    """Issue 15.8: `calibrate --variants` puts its figures in the model card; run again, it
    replaces its section rather than adding a second, and keeps the card's other sections."""
    card = tmp_path / "m.md"
    card.write_text("# m\n\n## Evaluation\nfigures\n\n## Fitted range model\n\nformula\n\nExported 2026-12-15.\n")
    r = {"stored_gain": 0.9712, "seed": 7, "threshold": 0.85,
         "calibrated_airframe": {"frames": 249, "eligible": 300, "over_stored_median": 1.0994,
                                 "over_stored_p25": 0.72, "over_stored_p75": 1.41},
         "airframe_variants": {"frames": 0, "eligible": 300, "over_stored_median": None,
                               "over_stored_p25": None, "over_stored_p75": None}}
    assert calibrate.update_card_variants(tmp_path / "m.onnx", r, "v.json") == card
    once = card.read_text()
    assert "median 1.099 (p25 0.720, p75 1.410) over 249 of 300 renders" in once
    assert "no frame with a blob of 0.85 or more (300 renders)" in once
    assert once.index(calibrate.VARIANTS_HEADING) < once.index("## Fitted range model") < once.index("Exported")
    r["airframe_variants"] = dict(r["calibrated_airframe"], over_stored_median=0.6089)
    calibrate.update_card_variants(tmp_path / "m.onnx", r, "v.json")
    twice = card.read_text()
    assert twice.count(calibrate.VARIANTS_HEADING) == 1 and "median 0.609" in twice
    assert "## Evaluation\nfigures" in twice and "formula" in twice
    assert calibrate.update_card_variants(tmp_path / "none.onnx", r, "v.json") is None
