"""Pair augmentation: one transform for both frames, an unbiased t-1/t+1 coin, fold filtering."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from followerml import clutter, inject, keying


def test_coin_is_unbiased() -> None:
    rng = np.random.default_rng(2024)
    draws = np.array([inject.coin(rng) for _ in range(40_000)])
    assert set(np.unique(draws)) == {-1, 1}
    # sd of the mean of 40k fair draws is 0.0025: 0.01 is four sd.
    assert abs((draws == 1).mean() - 0.5) < 0.01


def test_bank_offsets_are_balanced() -> None:
    bank = inject.build_bank(inject.BankSpec(n_pairs=400, seed=5, frac_procedural=1.0),
                             progress=False, need_greenscreen=False)
    assert set(np.unique(bank.offset)) <= {-1, 1}
    assert 0.40 < (bank.offset == 1).mean() < 0.60  # 5 sd of 400 fair draws = 0.125
    assert (bank.gs_index == -1).all() and (bank.block == -1).all()


def _static_maker() -> inject.PairMaker:
    """A maker whose greenscreen 'video' is one frame repeated and whose scene is static."""
    spec = inject.BankSpec(n_pairs=10, seed=1, frac_procedural=0.0, noise_sigma=0.0, frac_empty=0.0,
                            camera_looks=False)
    mk = inject.PairMaker(spec, need_greenscreen=False)
    gray = np.full((240, 320), 120, np.uint8)
    mask = np.zeros((240, 320), bool)
    mask[100:140, 120:200] = True
    gray[mask] = 30
    gray[110:120, 130:150] = 250  # asymmetric detail, so a flip or rotation would show
    n = 12
    mk.keyed = keying.KeyedVideo(gray=np.repeat(gray[None], n, 0), mask=np.repeat(mask[None], n, 0),
                                   hand=np.zeros((n, *mask.shape), bool))
    mk.blocks = np.zeros(n, int)
    mk.full = np.arange(1, n - 1)
    mk.empty = np.array([], int)
    bg = np.random.default_rng(0).random((240, 320)).astype(np.float32)
    mk._scene = lambda rng, d: [bg.copy(), bg.copy()]  # type: ignore[method-assign]
    return mk


def test_same_transform_on_both_frames() -> None:
    mk = _static_maker()
    for i in range(10):
        rng = np.random.default_rng([1, i])
        rng.random()  # the procedural/greenscreen draw of make()
        frames, masks, t, d = mk.greenscreen_pair(rng)
        assert d in (-1, 1) and 1 <= t <= 10
        # Identical source frames + identical background: the outputs must be identical.
        assert np.array_equal(frames[0], frames[1])
        assert np.array_equal(masks[0], masks[1])
    f, m, t, d = mk.make(3)
    assert np.array_equal(f[0], f[1]) and np.array_equal(m[0], m[1])
    assert m[0].any()


def test_different_samples_get_different_transforms() -> None:
    mk = _static_maker()
    a = mk.make(0)[1][0]
    b = mk.make(1)[1][0]
    assert not np.array_equal(a, b)


def test_samples_are_reproducible() -> None:
    spec = inject.BankSpec(n_pairs=4, seed=9, frac_procedural=1.0)
    a = inject.PairMaker(spec, need_greenscreen=False).make(2)
    b = inject.PairMaker(spec, need_greenscreen=False).make(2)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_short_lived_blob_exists_in_one_frame_only() -> None:
    blob = clutter.Blob(50, 50, 10, 8, 0.0, 1.0, only_k=-1)
    img0 = np.zeros((240, 320), np.float32)
    img1 = img0.copy()
    blob.draw(img0, 0)
    blob.draw(img1, -1)
    assert img0.max() == 0 and img1.max() > 0.9


def test_fold_filter() -> None:
    blk = np.array([-1, 0, 1, 2, 3, 0, -1], np.int8)
    n = len(blk)
    bank = inject.Bank(np.zeros((n, 2, 72, 96), np.uint8), np.zeros((n, 2, 72, 96), bool),
                       np.array([-1, 5, 300, 500, 700, 6, -1], np.int32), np.ones(n, np.int8), blk)
    assert bank.train_indices(0).tolist() == [0, 2, 3, 4, 6]
    assert bank.train_indices(3).tolist() == [0, 1, 2, 3, 5, 6]
    assert bank.train_indices(-1).tolist() == list(range(n))


def test_block_bounds_balance_nonempty_frames() -> None:
    area = np.zeros(100, int)
    area[40:80] = 5  # only frames 40..79 show the quadcopter
    b = inject.block_bounds(area)
    assert b.tolist() == [0, 50, 60, 70, 100]
    blocks = inject.frame_blocks(area)
    assert np.bincount(blocks[area > 0]).tolist() == [10, 10, 10, 10]


@pytest.mark.skipif(not __import__("followerml.paths", fromlist=["x"]).have_data(
    "defaultGreenscreenVideo.avi", "defaultBackgroundVideo.avi"), reason="authors' data missing")
def test_real_injection_masks_follow_the_quadcopter() -> None:
    spec = inject.BankSpec(n_pairs=30, seed=11, frac_procedural=0.0, frac_empty=0.0, block=2)
    bank = inject.build_bank(spec, progress=False)
    assert (bank.block == 2).all()
    frac = bank.masks.reshape(len(bank), -1).mean(1)
    assert (frac > 0).mean() > 0.8  # some quads leave the frame after a shift
    assert frac.max() < 0.5


def test_parallel_build_is_the_same_bank() -> None:
    spec = inject.BankSpec(n_pairs=130, seed=21, frac_procedural=1.0)
    a = inject.build_bank(spec, progress=False, need_greenscreen=False)
    b = inject.build_bank(spec, progress=False, need_greenscreen=False, workers=2)
    assert np.array_equal(a.frames, b.frames) and np.array_equal(a.masks, b.masks)
    assert np.array_equal(a.offset, b.offset) and np.array_equal(a.gs_index, b.gs_index)


def test_portraits_leave_the_banks_made_before_them_alone() -> None:
    """Portraits joined mid-campaign: without them a bank's cache key and random stream are what
    they were, so a resumed campaign reloads and rebuilds its earlier banks bit for bit."""
    assert inject.BankSpec().key() == "d784d3e2bdb8"  # the key of the default bank before portraits
    assert inject.BankSpec(seed=104).key() == "9a4f10ba75ed"  # the campaign's bank 4
    assert inject.BankSpec(portrait_frac=0.3).key() != inject.BankSpec().key()
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    clutter.hard_negatives(a)
    clutter.hard_negatives(b, 0.0)
    assert a.random() == b.random(), "portrait_frac 0 must draw nothing more"
    with_portraits = [clutter.hard_negatives(np.random.default_rng(s), 1.0) for s in range(20)]
    assert all(isinstance(items[0], clutter.Portrait) for items in with_portraits)


def test_a_portrait_has_dark_hair_over_a_lighter_face_and_moves() -> None:
    p = clutter.Portrait(x=160, y=90, vx=3, vy=0, head_r=25, face_gray=0.6, hair_gray=0.05, hair_frac=0.4,
                         torso_gray=0.3, tilt=0.0)
    img0 = np.full((clutter.H, clutter.W), 0.9, np.float32)
    img1 = img0.copy()
    p.draw(img0, 0)
    p.draw(img1, 1)
    ry = 25 * 1.3
    assert img0[int(90 - ry * 0.8), 160] < 0.1, "hair at the top of the head"
    assert 0.5 < img0[int(90 + ry * 0.3), 160 - 12] < 0.7, "face below it"
    assert img0[clutter.H - 1, 160] == pytest.approx(0.3, abs=0.02), "the torso runs off the bottom"
    assert img0[5, 5] == pytest.approx(0.9), "the background elsewhere"
    assert np.abs(img1 - img0).max() > 0.3, "it drifts between the two frames"


def test_portrait_style_2_adds_beards_and_glasses_and_leaves_style_1_alone() -> None:
    """Style 2 joined mid-campaign: at style 1 the key and the random stream are what they were;
    at style 2 the style-1 values come first and unchanged, then a beard or glasses on some."""
    spec = inject.BankSpec(portrait_frac=0.3, frac_capture=0.5)
    assert dataclasses.replace(spec, portrait_style=1).key() == spec.key()
    assert dataclasses.replace(spec, portrait_style=2).key() != spec.key()
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    p1, p2 = clutter.random_portrait(a), clutter.random_portrait(b, 2)
    assert (p1.x, p1.head_r, p1.face_gray, p1.hair_frac) == (p2.x, p2.head_r, p2.face_gray, p2.hair_frac)
    assert (p1.beard_frac, p1.glasses) == (0.0, 0)
    styled = [clutter.random_portrait(np.random.default_rng(s), 2) for s in range(60)]
    assert 15 < sum(p.beard_frac > 0 for p in styled) < 45 and 10 < sum(p.glasses > 0 for p in styled) < 40
    bearded = clutter.Portrait(x=160, y=90, vx=0, vy=0, head_r=25, face_gray=0.6, hair_gray=0.05, hair_frac=0.3,
                               torso_gray=0.3, tilt=0.0, beard_frac=0.4, beard_gray=0.1, glasses=1)
    plain = dataclasses.replace(bearded, beard_frac=0.0, glasses=0)
    img_b, img_p = (np.full((clutter.H, clutter.W), 0.9, np.float32) for _ in range(2))
    bearded.draw(img_b, 0)
    plain.draw(img_p, 0)
    ry = 25 * 1.3
    assert img_b[int(90 + ry * 0.8), 160 - 8] < 0.15 < 0.5 < img_p[int(90 + ry * 0.8), 160 - 8], "a dark chin"
    assert img_b[90, 160 + 10 - 7] < 0.3 < img_p[90, 160 + 10 - 7], "a glasses rim beside the eye"
    assert img_b[90, 160 + 10 - 4] > 0.4, "inside the rim, the face"
    lenses = dataclasses.replace(bearded, glasses=2)
    img_l = np.full((clutter.H, clutter.W), 0.9, np.float32)
    lenses.draw(img_l, 0)
    assert img_l[90, 160 + 10 - 4] < 0.15, "dark lenses fill the rim"
    assert {p.glasses for p in styled} == {0, 1, 2}


def test_portraits_start_at_the_bank_the_recipe_names() -> None:
    from followerml import train

    import argparse

    parser = argparse.ArgumentParser()
    train.add_args(parser)
    args = parser.parse_args(["--portrait-frac", "0.3", "--portraits-from-bank", "5", "--out", "x",
                              "--passes", "1000"])
    assert [train.bank_spec(args, k).portrait_frac for k in (0, 4, 5, 9)] == [0.0, 0.0, 0.3, 0.3]
    assert train.bank_spec(args, 4).key() == inject.BankSpec(seed=4).key()


def test_bank_set_overrides_spec_fields_and_refuses_unknown_ones() -> None:
    from followerml import train

    import argparse

    parser = argparse.ArgumentParser()
    train.add_args(parser)
    args = parser.parse_args(["--out", "x", "--passes", "1000", "--bank-set", "camera_looks=false",
                              "--bank-set", "frac_indoor=0", "--bank-set", "frac_indoor=0.1"])
    spec = train.bank_spec(args, 2)
    assert (spec.camera_looks, spec.frac_indoor, spec.seed) == (False, 0.1, 2), "the last value of a field wins"
    assert spec.key() != inject.BankSpec(seed=2).key(), "an override changes the cache key"
    assert train.bank_spec(parser.parse_args(["--out", "x", "--passes", "1"]), 2).key() == inject.BankSpec(seed=2).key()
    later = parser.parse_args(["--out", "x", "--passes", "1", "--bank-set", "camera_looks=false",
                               "--bank-set-from-bank", "8"])
    assert [train.bank_spec(later, k).camera_looks for k in (0, 7, 8, 12)] == [True, True, False, False]
    assert train.bank_spec(later, 7).key() == inject.BankSpec(seed=7).key(), "earlier banks keep their bits"
    for bad in ("seed=3", "no_such_field=1", "camera_looks=maybe", "frac_indoor=lots", "camera_looks"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--out", "x", "--passes", "1", "--bank-set", bad])
    # A recipe change mid-run: plain banks throughout, capture round trips and hard negatives from bank 9.
    changed = parser.parse_args(["--out", "x", "--passes", "1", "--bank-set", "camera_looks=false",
                                 "--bank-set", "hard_negatives=false", "--bank-change", "9:frac_capture=0.5",
                                 "--bank-change", "9:hard_negatives=true", "--bank-change", "11:frac_capture=0.25"])
    plain = parser.parse_args(["--out", "x", "--passes", "1", "--bank-set", "camera_looks=false",
                               "--bank-set", "hard_negatives=false"])
    assert train.bank_spec(changed, 8).key() == train.bank_spec(plain, 8).key(), "banks before K keep their bits"
    assert [(s.camera_looks, s.hard_negatives, s.frac_capture) for s in (train.bank_spec(changed, k) for k in (8, 9, 10, 11))] \
        == [(False, False, 0.0), (False, True, 0.5), (False, True, 0.5), (False, True, 0.25)]
    for bad in ("frac_capture=0.5", "x:frac_capture=0.5", "-1:frac_capture=0.5", "9:seed=3", "9:frac_capture=much"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--out", "x", "--passes", "1", "--bank-change", bad])


def test_capture_round_trip_softens_plain_pairs_and_leaves_old_banks_alone() -> None:
    """frac_capture sends plain pairs through the webcam's 64x48 and back up linearly: the
    quadcopter's edges soften as in the authors' clip; at 0 the key and the pairs are unchanged."""
    plain = inject.BankSpec(n_pairs=8, seed=11, frac_procedural=1.0, camera_looks=False, hard_negatives=False,
                            frac_indoor=0.0, frac_hand=0.0, noise_sigma=0.0)
    assert inject.BankSpec(camera_looks=False).key() == inject.BankSpec(camera_looks=False, frac_capture=0.0).key()
    assert inject.BankSpec(frac_capture=0.5).key() != inject.BankSpec().key()
    captured = dataclasses.replace(plain, frac_capture=1.0)
    a = inject.PairMaker(plain, need_greenscreen=False)
    b = inject.PairMaker(captured, need_greenscreen=False)
    steep_plain, steep_captured = [], []
    for i in range(8):
        fa, ma, _, _ = a.make(i)
        fb, mb, _, _ = b.make(i)
        assert fb.shape == fa.shape == (2, 72, 96) and fb.dtype == np.uint8
        assert np.array_equal(ma, mb), "the labels are the same silhouette"
        assert np.abs(fa.astype(int) - fb.astype(int)).max() > 0, "the round trip changes the pixels"
        steep_plain.append(np.abs(np.diff(fa.astype(int), axis=2)).max())
        steep_captured.append(np.abs(np.diff(fb.astype(int), axis=2)).max())
    # A 2/3 capture and a linear upscale cannot keep the steepest steps of the sharp render.
    assert np.median(steep_captured) < np.median(steep_plain)


def test_campaign2_recipe_gives_each_bank_its_stage() -> None:
    """scripts/recipe.sh's campaign2 recipe, parsed by the trainer: plain banks, the capture round
    trip and hard negatives from bank 9, the styled near heads from bank 12; the plain banks keep
    the keys they were cached under."""
    import argparse
    import subprocess

    from followerml import paths, train

    out = subprocess.run(["bash", "-c", 'source scripts/recipe.sh && recipe_continue_args 9450000 && '
                          'printf "%s\\0" "${RECIPE[@]}"'], cwd=paths.REPO_ROOT, capture_output=True,
                         text=True, check=True).stdout
    parser = argparse.ArgumentParser()
    train.add_args(parser)
    args = parser.parse_args(out.split("\0")[:-1] + ["--out", "x", "--passes", "9450000"])
    specs = {k: train.bank_spec(args, k) for k in (0, 8, 9, 11, 12, 18)}
    assert [s.seed for s in specs.values()] == [200, 208, 209, 211, 212, 218]
    assert [(s.frac_capture, s.hard_negatives, s.portrait_frac, s.portrait_style) for s in specs.values()] == [
        (0.0, False, 0.0, 1), (0.0, False, 0.0, 1), (0.5, True, 0.3, 1), (0.5, True, 0.3, 1),
        (0.5, True, 0.5, 2), (0.5, True, 0.5, 2)]
    # The cache keys the campaign's banks 8 and 11 were built under (out/cache/bank_KEY_...).
    assert (specs[8].key(), specs[11].key()) == ("38eff10b7f4e", "bc93fa1590ab")
