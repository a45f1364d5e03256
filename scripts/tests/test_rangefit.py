"""The range model fit (followerml.rangefit): the regression recovers known coefficients, the
spread fit recovers a known noise law, the gain model is today's estimator, and the features
come from the real binary."""

from __future__ import annotations

import math

import numpy as np
import pytest

from followerml import rangefit


def _synthetic(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    area = rng.uniform(8, 400, n)
    x = np.stack([np.log(area), np.log(area * rng.uniform(1.0, 1.6, n)), np.log(area * rng.uniform(1.0, 2.0, n)),
                  np.log(area * rng.uniform(1.5, 3.0, n)), (rng.random(n) < 0.2).astype(float)], axis=1)
    truth = np.array([0.5, 0.2, 0.2, 0.1, 0.4])
    sigma = np.sqrt(0.1 ** 2 + 0.8 ** 2 / area + 0.3 ** 2 * x[:, 4])
    y = 0.3 + x @ truth + rng.normal(0, 1, n) * sigma
    return x, y, truth


def test_huber_fit_recovers_coefficients_and_ignores_outliers() -> None:
    x, y, truth = _synthetic(4000, 1)
    y = y.copy()
    y[:200] += 3.0  # blobs on the wrong object: far off, and a least-squares fit would follow them
    b, c = rangefit.huber_fit(x, y)
    assert abs(b - 0.3) < 0.15 and np.abs(c - truth).max() < 0.08, (b, c)
    ols = np.linalg.lstsq(np.hstack([np.ones((len(x), 1)), x]), y, rcond=None)[0]
    assert abs(ols[0] - 0.3) > abs(b - 0.3), "the outliers must pull plain least squares further"


def test_spread_fit_recovers_the_noise_law_and_calibrates() -> None:
    x, y, _ = _synthetic(6000, 2)
    model = rangefit.fit(x, y)
    s = model["spread"]
    assert abs(s["base"] - 0.1) < 0.03 and abs(s["per_sqrt_px"] - 0.8) < 0.15 and abs(s["border"] - 0.3) < 0.06, s
    xt, yt, _ = _synthetic(3000, 3)
    sc = rangefit.score(model, xt, yt)
    assert 0.62 < sc["within_1_sigma"] < 0.74 and 0.92 < sc["within_2_sigma"] < 0.98, sc
    assert abs(sc["range_ratio_median"] - 1) < 0.02


def test_gain_model_is_the_area_estimate() -> None:
    x, y, _ = _synthetic(500, 4)
    g = rangefit.gain_model(x, y)
    area = np.exp(x[:, 0])
    assert np.allclose(np.exp(rangefit.predict(g, x)), area / g["gain"])
    # Its median silhouette error is zero by construction (g is the median blob/silhouette).
    assert abs(np.median(y - rangefit.predict(g, x))) < 1e-9


def test_design_row_follows_the_documented_features() -> None:
    f = {"area_px": 20, "soft_mass": 25.5, "hysteresis_px": 30, "bbox_w_px": 6, "bbox_h_px": 4, "border_px": 0}
    assert np.allclose(rangefit.design_row(f), [math.log(20), math.log(25.5), math.log(30), math.log(24), 1.0])
    assert rangefit.design_row({**f, "border_px": 3})[4] == 0.0
    assert rangefit.FEATURES == ("ln_area_px", "ln_soft_mass", "ln_hysteresis_px", "ln_bbox_px", "touches_border")


def test_features_come_from_the_binary_on_rendered_frames(tmp_path) -> None:
    from followerml import flightbin, paths

    exe, model = flightbin.find_binary(), paths.MODELS_DIR / "follower_siamese_96x72.onnx"
    if exe is None or not model.is_file():
        pytest.skip("needs the release binary and the shipped model (scripts/setup.sh)")
    fr = rangefit.procedural_frames(12, 96, 72, seed=7)
    feats = rangefit.binary_features(fr.frames, model, exe)
    assert len(feats) == 12
    idx = rangefit.usable(fr, feats)
    assert len(idx) >= 4, f"the shipped model finds the rendered leader on {len(idx)} of 12 frames"
    for i in idx:
        f = feats[i]
        assert f["hysteresis_px"] >= f["area_px"] > 0 and f["soft_mass"] > 0
        assert 0 < f["bbox_w_px"] <= 96 and 0 < f["bbox_h_px"] <= 72
    # A fit on these frames and the JSON the binary reads round-trip through the metadata.
    idx, x, y = rangefit._xy(fr, feats)
    m = rangefit.fit(x, y, n_folds=2)
    m["airframe"] = "procedural"
    import shutil

    copy = tmp_path / "m.onnx"
    shutil.copy(model, copy)
    rangefit.write_model(copy, m, rangefit.RANGE_MODEL_KEY)
    back = rangefit.read_model(copy)
    assert back is not None and back["coef"] == m["coef"] and back["features"] == list(rangefit.FEATURES)
    assert "fit" not in back


def test_shipped_models_carry_their_committed_fit_and_it_helps_on_held_out_frames() -> None:
    """The coefficients in each shipped model are those of its committed report (a rerunnable
    fit), and that report scores the fit on frames it was not fitted on, where it beats the
    gain estimator: a refit that does worse there fails here."""
    import json

    from followerml import paths

    for stem in ("follower_siamese_96x72", "follower_baseline_96x72"):
        onnx, report = paths.MODELS_DIR / f"{stem}.onnx", paths.MODELS_DIR / f"range_fit_{stem}.json"
        rep = json.loads(report.read_text())
        assert f"rangefit models/{stem}.onnx" in rep["command"]
        for air, key in (("procedural", rangefit.RANGE_MODEL_KEY), ("greenscreen", rangefit.GREENSCREEN_RANGE_MODEL_KEY)):
            stored = rangefit.read_model(onnx, key)
            assert stored is not None, f"{onnx} has no {key}"
            assert stored["coef"] == rep[air]["model"]["coef"] and stored["intercept"] == rep[air]["model"]["intercept"]
            assert abs(sum(stored["coef"][:4]) - 1) < 1e-5, "the fit is scale-free"
        sc = rep["procedural"]["scores"]
        for held in ("held_out_seed", "held_out_airframe"):
            f, g = sc[held]["fitted"], sc[held]["gain"]
            assert f["frames"] >= 200 and f["range_error_frac_mean"] < g["range_error_frac_mean"], (stem, held, f, g)
            assert 0.5 < f["within_1_sigma"] < 0.85, "the spread is roughly calibrated"
        for block, v in rep["greenscreen"]["scores"]["held_out_block"].items():
            assert v["fitted"]["range_error_frac_mean"] < v["gain"]["range_error_frac_mean"], (stem, block, v)
