"""Camera looks: one look per pair, applied to both frames; each effect does what it says."""

from __future__ import annotations

import dataclasses

import numpy as np

from followerml import augment, inject

PLAIN = augment.CameraLook(capture=None, jpeg_quality=None, defocus_sigma_px=0.0, motion_len_px=0.0,
                           motion_angle_rad=0.0, read_noise=0.0, shot_noise=0.0, gamma=1.0, exposure=1.0,
                           black=0.0, white=1.0, vignette=0.0)


def _scene() -> np.ndarray:
    img = np.full((240, 320), 0.6, np.float32)
    img[90:150, 130:190] = 0.1  # a dark square with sharp edges
    return img


def test_plain_look_is_an_area_resize() -> None:
    out = augment.apply(_scene(), PLAIN, np.random.default_rng(0), (96, 72))
    assert out.shape == (72, 96) and out.dtype == np.uint8
    assert out[5, 5] == round(0.6 * 255) and out[36, 48] == round(0.1 * 255)


def test_each_effect_changes_the_frame() -> None:
    base = augment.apply(_scene(), PLAIN, np.random.default_rng(0), (96, 72)).astype(int)
    changes = {
        "capture": dict(capture=(64, 48)), "jpeg": dict(jpeg_quality=20), "defocus": dict(defocus_sigma_px=1.0),
        "motion": dict(motion_len_px=3.0), "noise": dict(read_noise=5.0), "gamma": dict(gamma=1.5),
        "exposure": dict(exposure=0.7), "white": dict(white=0.5), "vignette": dict(vignette=0.4),
    }
    for name, kw in changes.items():
        out = augment.apply(_scene(), dataclasses.replace(PLAIN, **kw), np.random.default_rng(0), (96, 72))
        assert out.shape == (72, 96), name
        assert np.abs(out.astype(int) - base).max() > 2, name
    # Blur softens the square's edge: the steepest step along a row gets smaller.
    soft = augment.apply(_scene(), dataclasses.replace(PLAIN, defocus_sigma_px=1.5), np.random.default_rng(0), (96, 72))
    assert np.abs(np.diff(soft[36].astype(int))).max() < 0.6 * np.abs(np.diff(base[36])).max()


def test_both_frames_of_a_pair_share_the_look() -> None:
    """In a bank with camera looks, a static pair differs by sensor noise only."""
    spec = inject.BankSpec(n_pairs=10, seed=3, frac_procedural=0.0, frac_empty=0.0, frac_hand=0.0)
    mk = inject.PairMaker(spec, need_greenscreen=False)
    scene = _scene()
    mk._scene = lambda rng, d: [scene.copy(), scene.copy()]  # type: ignore[method-assign]
    mk.procedural_pair = lambda rng: ([scene.copy(), scene.copy()], [scene < 0.3, scene < 0.3], -1, 1)  # type: ignore
    mk.keyed = None
    pairs = [mk.make(i)[0].astype(int) for i in range(10)]
    within = [np.abs(p[0] - p[1]).mean() for p in pairs]
    across = [np.abs(pairs[i][0] - pairs[i + 1][0]).mean() for i in range(9)]
    assert max(within) < 10.0  # sensor noise of at most ~8.5 gray levels sigma
    assert np.median(across) > 2 * np.median(within)  # different looks differ more than the noise
