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
