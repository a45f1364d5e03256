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


def test_the_shipped_models_gains_are_what_calibrate_measures() -> None:
    """The flight binary reads follower.blob_area_gain from the model: it must be the gain
    measured on the procedural airframe (the default [leader]), reproducibly."""
    repo = Path(__file__).resolve().parents[2]
    model = repo / "models" / "follower_siamese_96x72.onnx"
    if not model.is_file():
        pytest.skip("no shipped model")
    stored = calibrate.read_gain(model)
    r = calibrate.procedural_gain(model)
    assert stored == pytest.approx(r["gain"], abs=5e-4)
    assert 0.5 < stored < 1.5 and r["frames"] > 0.6 * calibrate.PROCEDURAL_FRAMES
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
