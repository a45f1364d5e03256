"""Builds banks of augmented consecutive frame pairs for Siamese training and evaluation.

A pair is frame t and its neighbour t+d, d = +-1 from an unbiased coin. Two sources:
- greenscreen injection: the authors' keyed quadcopter (frames t and t+d of the greenscreen
  video) warped by one random similarity transform, brightness and contrast, over a background
  "video" (laboratory video or a pan/zoom over a photograph) with moving clutter;
- the procedural renderer (about 30 %): a random airframe and pose, moved slightly for t+d.
Every random choice of a sample comes from ``np.random.default_rng([seed, i])``, so a sample
depends only on (seed, i): banks are reproducible, order-free and can be built in parallel.
Work happens at 320x240; the mask coverage is area-averaged to the model input (96x72) and
thresholded at 0.5. Version 3 banks make the data look like the follower's camera and its rooms:
- a random camera look (``augment.py``: resolution round trip, JPEG, blur, noise, tone curve,
  exposure, white clipping, vignetting), the same for both frames of a pair;
- procedural indoor scenes beside the laboratory video and the photographs;
- hard negatives labelled background: the hand and forearm of the greenscreen video kept in the
  image (as in the real footage, where a person holds the leader), people, dark static objects;
- exact procedural masks: the renderer insets each outline by half a pixel, as the simulator,
  calibration and fixtures do (without it cv2's fill covers every pixel an edge touches and the
  silhouette is ~25 % too large at 320x240).
The held-out test banks (:func:`test_spec`) keep the plain version-2 look: the authors' injected
quadcopter with the skin removed, over their laboratory and the photographs.

Folds: 4 contiguous blocks of raw greenscreen frame index, with boundaries at the quartiles of
the frames that contain the quadcopter (half of the video is empty greenscreen, so equal index
blocks would leave some folds almost without a target). Procedural samples have index -1.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from . import augment, backgrounds, clutter, keying, paths, render
from .camera import Camera

OUT_W, OUT_H = 96, 72
PairOut = tuple[list[np.ndarray], list[np.ndarray], int, int]  # frames, masks, gs index, d
WORK_W, WORK_H = 320, 240
N_FOLDS = 4
BANK_VERSION = 3


@dataclass(frozen=True)
class BankSpec:
    """Everything that determines a bank (it is also the cache key)."""

    n_pairs: int = 20000
    seed: int = 0
    frac_procedural: float = 0.3
    frac_empty: float = 0.08  # greenscreen samples taken from empty frames (pure negatives)
    frac_lab: float = 0.35  # backgrounds from the laboratory video (rest: photographs)
    block: int = -1  # -1: all greenscreen blocks; K: only block K (test banks)
    noise_sigma: float = 3.0  # sensor noise, gray levels (independent per frame; without camera looks)
    frac_indoor: float = 0.25  # backgrounds from the procedural indoor scenes
    frac_hand: float = 0.5  # greenscreen samples that keep the holding hand, labelled background
    hard_negatives: bool = True  # people and dark static objects among the clutter
    camera_looks: bool = True  # augment.random_look on every pair (else contrast, brightness, noise)
    exact_masks: bool = True  # procedural outlines inset by half a pixel
    version: int = BANK_VERSION
    keying_version: int = keying.KEY_VERSION
    out_w: int = OUT_W  # output size, pixels: the model input (96x72, or 192x144 for the finer one)
    out_h: int = OUT_H
    portrait_frac: float = 0.0  # scenes with a near person's head and shoulders (clutter.Portrait)
    # Pairs without camera looks that go through the webcam's capture size (2/3 of the input:
    # 64x48 for 96x72) and back up linearly, as the flight binary brings the authors' clip up.
    frac_capture: float = 0.0
    portrait_style: int = 1  # clutter.random_portrait's style: 2 adds beards and glasses

    def key(self) -> str:
        d = asdict(self)
        if self.portrait_frac == 0.0:
            del d["portrait_frac"]  # joined the spec after banks were cached: leave their key alone
        if self.frac_capture == 0.0:
            del d["frac_capture"]  # likewise
        if self.portrait_style == 1:
            del d["portrait_style"]  # likewise
        if (self.out_w, self.out_h) == (OUT_W, OUT_H):
            # The size joined the spec after the 96x72 banks were cached: leave their key alone.
            del d["out_w"], d["out_h"]
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


@dataclass
class Bank:
    frames: np.ndarray  # uint8 [N, 2, out_h, out_w]: [:, 0] = frame t, [:, 1] = frame t+d
    masks: np.ndarray  # bool [N, 2, out_h, out_w]
    gs_index: np.ndarray  # int32 [N], raw greenscreen frame index t, -1 for procedural
    offset: np.ndarray  # int8 [N], d = +-1
    block: np.ndarray  # int8 [N], fold block of gs_index, -1 for procedural
    spec: BankSpec = field(default_factory=BankSpec)

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def subset(self, idx: np.ndarray) -> "Bank":
        return Bank(self.frames[idx], self.masks[idx], self.gs_index[idx], self.offset[idx],
                    self.block[idx], self.spec)

    def train_indices(self, fold: int | None) -> np.ndarray:
        """Samples whose block differs from ``fold`` (procedural samples always train)."""
        if fold is None or fold < 0:
            return np.arange(len(self))
        return np.nonzero(self.block != fold)[0]

    def describe(self) -> dict:
        return {
            "spec": asdict(self.spec),
            "n_pairs": len(self),
            "n_procedural": int((self.gs_index < 0).sum()),
            "n_greenscreen": int((self.gs_index >= 0).sum()),
            "target_pixel_frac": float(self.masks.mean()),
        }


def block_bounds(mask_area: np.ndarray, n_folds: int = N_FOLDS) -> np.ndarray:
    """Start indices of the fold blocks (length n_folds + 1, last = n_frames)."""
    nonempty = np.nonzero(mask_area > 0)[0]
    n = len(mask_area)
    if len(nonempty) < n_folds:
        return np.linspace(0, n, n_folds + 1).astype(int)
    qs = [int(nonempty[int(len(nonempty) * k / n_folds)]) for k in range(1, n_folds)]
    return np.array([0, *qs, n])


def frame_blocks(mask_area: np.ndarray, n_folds: int = N_FOLDS) -> np.ndarray:
    b = block_bounds(mask_area, n_folds)
    idx = np.arange(len(mask_area))
    return (np.searchsorted(b, idx, side="right") - 1).clip(0, n_folds - 1)


def coin(rng: np.random.Generator) -> int:
    """The unbiased choice of partner: t-1 or t+1."""
    return 1 if rng.integers(0, 2) == 1 else -1


@dataclass
class Similarity:
    """One random similarity + photometric transform, applied identically to both frames."""

    matrix: np.ndarray  # 2x3, source (320x240 greenscreen) -> output (320x240)
    contrast: float
    brightness: float

    def warp(self, img: np.ndarray, interp: int = cv2.INTER_LINEAR) -> np.ndarray:
        return cv2.warpAffine(img, self.matrix, (WORK_W, WORK_H), flags=interp,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def photometric(self, gray: np.ndarray) -> np.ndarray:
        return np.clip((gray - 0.5) * self.contrast + 0.5 + self.brightness, 0, 1)


def random_similarity(rng: np.random.Generator, centre: tuple[float, float]) -> Similarity:
    scale = float(math.exp(rng.uniform(math.log(0.2), math.log(1.3))))
    angle = float(rng.uniform(-30, 30))
    m = cv2.getRotationMatrix2D(centre, angle, scale)
    tx = float(rng.uniform(0.0, WORK_W))
    ty = float(rng.uniform(0.0, WORK_H))
    m[0, 2] += tx - centre[0]
    m[1, 2] += ty - centre[1]
    if rng.random() < 0.5:  # mirror about the destination point
        m[0] = -m[0]
        m[0, 2] += 2 * tx
    return Similarity(m, float(rng.uniform(0.6, 1.4)), float(rng.uniform(-0.15, 0.15)))


def _finish(img: np.ndarray, rng_noise: np.random.Generator, sigma: float,
            gcontrast: float, gbright: float, size: tuple[int, int] = (OUT_W, OUT_H),
            capture: tuple[int, int] | None = None) -> np.ndarray:
    """A float gray scene -> uint8 model input ``size``: contrast and brightness, area resize (to
    ``capture`` when given: sensor noise and quantisation there, then a linear resize to ``size``)."""
    img = (img - 0.5) * gcontrast + 0.5 + gbright
    small = cv2.resize(img.astype(np.float32), capture or size, interpolation=cv2.INTER_AREA)
    if sigma > 0:
        small = small + rng_noise.normal(0, sigma / 255.0, small.shape).astype(np.float32)
    q = np.clip(np.round(small * 255), 0, 255).astype(np.uint8)
    if capture is not None and capture != size:
        q = cv2.resize(q, size, interpolation=cv2.INTER_LINEAR)
    return q


def _mask_small(cov: np.ndarray, size: tuple[int, int] = (OUT_W, OUT_H)) -> np.ndarray:
    return cv2.resize(cov.astype(np.float32), size, interpolation=cv2.INTER_AREA) >= 0.5


class PairMaker:
    """Makes sample i of a bank spec (keeps the decoded sources in memory)."""

    def __init__(self, spec: BankSpec, need_greenscreen: bool = True) -> None:
        self.spec = spec
        self.cam = Camera(WORK_W, WORK_H)
        self.keyed = None
        self.lab = None
        if need_greenscreen:
            from . import video

            self.keyed = keying.keyed_greenscreen()
            self.lab = video.background_frames_gray()
            area = self.keyed.mask.reshape(self.keyed.n, -1).sum(1)
            self.blocks = frame_blocks(area)
            n = self.keyed.n
            idx = np.arange(1, n - 1)
            same = (self.blocks[idx - 1] == self.blocks[idx]) & (self.blocks[idx + 1] == self.blocks[idx])
            ok = idx[same]
            if spec.block >= 0:
                ok = ok[self.blocks[ok] == spec.block]
            self.full = ok[area[ok] > 0]
            self.empty = ok[area[ok] == 0]

    # -- backgrounds and clutter ---------------------------------------------------------------
    def _background(self, rng: np.random.Generator) -> backgrounds.Background:
        r = rng.random()
        if self.lab is not None and r < self.spec.frac_lab:
            return backgrounds.random_lab_clip(rng, self.lab)
        if r < self.spec.frac_lab + self.spec.frac_indoor:
            return backgrounds.random_indoor_pan(rng)
        return backgrounds.random_photo_pan(rng)

    def _scene(self, rng: np.random.Generator, d: int) -> list[np.ndarray]:
        bg = self._background(rng)
        items = clutter.hard_negatives(rng, self.spec.portrait_frac, self.spec.portrait_style) if self.spec.hard_negatives else []
        items += clutter.random_clutter(rng, d)
        out = []
        for k in (0, d):
            img = bg(k).astype(np.float32) / 255.0
            for it in items:
                it.draw(img, k)
            out.append(img)
        return out

    # -- sources -------------------------------------------------------------------------------
    def greenscreen_pair(self, rng: np.random.Generator) -> PairOut:
        assert self.keyed is not None
        use_empty = len(self.empty) > 0 and (rng.random() < self.spec.frac_empty or len(self.full) == 0)
        pool = self.empty if use_empty else self.full
        t = int(pool[int(rng.integers(len(pool)))])
        d = coin(rng)
        m0 = self.keyed.mask[t]
        if m0.any():
            ys, xs = np.nonzero(m0)
            centre = (float(xs.mean()), float(ys.mean()))
        else:
            centre = (WORK_W / 2, WORK_H / 2)
        tr = random_similarity(rng, centre)
        keep_hand = self.spec.frac_hand > 0 and rng.random() < self.spec.frac_hand
        scene = self._scene(rng, d)
        frames, masks = [], []
        for img, tt in zip(scene, (t, t + d)):
            quad = tr.photometric(tr.warp(self.keyed.gray[tt]).astype(np.float32) / 255.0)
            cov = tr.warp(self.keyed.mask[tt].astype(np.float32))
            shown = tr.warp((self.keyed.mask[tt] | self.keyed.hand[tt]).astype(np.float32)) if keep_hand else cov
            frames.append(img * (1 - shown) + quad * shown)
            masks.append(cov)
        return frames, masks, t, d

    def procedural_pair(self, rng: np.random.Generator) -> PairOut:
        d = coin(rng)
        af = render.random_airframe(rng) if rng.random() < 0.7 else render.Airframe()
        z = float(math.exp(rng.uniform(math.log(0.8), math.log(6.0))))
        u, v = float(rng.uniform(-0.05, 1.05) * WORK_W), float(rng.uniform(-0.05, 1.05) * WORK_H)
        pos = np.array([(u - WORK_W / 2) * z / self.cam.fx, (v - WORK_H / 2) * z / self.cam.fy, z])
        att = np.array([rng.normal(0, 0.25), rng.normal(0, 0.25),
                        rng.normal(0, 0.6) if rng.random() < 0.6 else rng.uniform(-math.pi, math.pi)])
        vel = rng.normal(0, 0.02, 3) * np.array([1, 1, 2])
        rate = rng.normal(0, 0.04, 3)
        scene = self._scene(rng, d)
        parts = render.build_parts(af)
        frames, masks = [], []
        for img, k in zip(scene, (0, d)):
            p = pos + vel * k
            a = att + rate * k
            r = render.render(render.Pose(tuple(p), float(a[0]), float(a[1]), float(a[2])), self.cam, af,
                              supersample=1, parts=parts, edge_inset_px=0.5 if self.spec.exact_masks else 0.0)
            frames.append(r.over(img))
            masks.append(r.mask)
        return frames, masks, -1, d

    def make(self, i: int) -> tuple[np.ndarray, np.ndarray, int, int]:
        """Sample i: frames uint8 [2, out_h, out_w], masks bool [2, out_h, out_w], gs index, offset."""
        rng = np.random.default_rng([self.spec.seed, i])
        procedural = self.keyed is None or rng.random() < self.spec.frac_procedural
        frames, masks, t, d = (self.procedural_pair(rng) if procedural else self.greenscreen_pair(rng))
        noise = np.random.default_rng([self.spec.seed, i, 1])
        size = (self.spec.out_w, self.spec.out_h)
        if self.spec.camera_looks:
            look = augment.random_look(rng, size)
            f = np.stack([augment.apply(x, look, noise, size) for x in frames])
        else:
            gc, gb = float(rng.uniform(0.8, 1.2)), float(rng.uniform(-0.08, 0.08))
            # Drawn only when asked for, so that the banks cached before the field keep their pairs.
            capture = augment.webcam_capture(size) if (
                self.spec.frac_capture > 0 and rng.random() < self.spec.frac_capture) else None
            f = np.stack([_finish(x, noise, self.spec.noise_sigma, gc, gb, size, capture) for x in frames])
        m = np.stack([_mask_small(x, size) for x in masks])
        return f, m, t, d


def _make_range(spec: BankSpec, need_greenscreen: bool, start: int, stop: int) -> tuple[np.ndarray, ...]:
    """Samples start..stop-1 of a bank (the body of one worker of :func:`build_bank`)."""
    maker = PairMaker(spec, need_greenscreen=need_greenscreen)
    n = stop - start
    frames = np.zeros((n, 2, spec.out_h, spec.out_w), np.uint8)
    masks = np.zeros((n, 2, spec.out_h, spec.out_w), bool)
    gs = np.zeros(n, np.int32)
    off = np.zeros(n, np.int8)
    for j in range(n):
        frames[j], masks[j], gs[j], off[j] = maker.make(start + j)
    return frames, masks, gs, off


def build_bank(spec: BankSpec, progress: bool = True, need_greenscreen: bool = True,
               workers: int = 1) -> Bank:
    """Renders a bank; with ``workers`` > 1 in that many processes (a sample depends only on
    (seed, i), so the bank is the same whatever the count)."""
    maker = PairMaker(spec, need_greenscreen=need_greenscreen)
    n = spec.n_pairs
    if workers > 1 and n >= 64 * workers:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        bounds = np.linspace(0, n, 4 * workers + 1).astype(int)
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            parts = list(pool.map(_make_range, [spec] * (len(bounds) - 1), [need_greenscreen] * (len(bounds) - 1),
                                  bounds[:-1], bounds[1:]))
        frames, masks, gs, off = (np.concatenate([p[k] for p in parts]) for k in range(4))
    else:
        frames = np.zeros((n, 2, spec.out_h, spec.out_w), np.uint8)
        masks = np.zeros((n, 2, spec.out_h, spec.out_w), bool)
        gs = np.zeros(n, np.int32)
        off = np.zeros(n, np.int8)
        it = range(n)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc=f"bank seed={spec.seed} block={spec.block}", unit="pair", mininterval=2)
        for i in it:
            frames[i], masks[i], gs[i], off[i] = maker.make(i)
    if maker.keyed is not None:
        blk = np.where(gs >= 0, maker.blocks[np.clip(gs, 0, None)], -1).astype(np.int8)
    else:
        blk = np.full(n, -1, np.int8)
    return Bank(frames, masks, gs, off, blk, spec)


def bank_path(spec: BankSpec) -> Path:
    return paths.CACHE_DIR / f"bank_{spec.key()}_n{spec.n_pairs}_s{spec.seed}_b{spec.block}.npz"


def load_or_build(spec: BankSpec, progress: bool = True, need_greenscreen: bool = True,
                  workers: int = 1) -> Bank:
    """The bank from its cache file under out/cache/, built (and cached) when missing."""
    p = bank_path(spec)
    if need_greenscreen and p.is_file():
        z = np.load(p)
        return Bank(z["frames"], np.unpackbits(z["masks"], axis=-1).astype(bool), z["gs_index"],
                    z["offset"], z["block"], spec)
    t0 = time.time()
    bank = build_bank(spec, progress=progress, need_greenscreen=need_greenscreen, workers=workers)
    if progress:
        print(f"built {len(bank)} pairs in {time.time() - t0:.1f} s", flush=True)
    if need_greenscreen:
        paths.ensure_dir(p.parent)
        tmp = p.with_name(p.name + f".tmp{np.random.randint(1 << 30)}.npz")
        np.savez(tmp, frames=bank.frames, masks=np.packbits(bank.masks, axis=-1),
                 gs_index=bank.gs_index, offset=bank.offset, block=bank.block)
        tmp.replace(p)
    return bank


def test_spec(block: int, n_pairs: int = 2000) -> BankSpec:
    """The held-out test bank of one fold block: real quadcopter only, a fixed separate seed."""
    return BankSpec(n_pairs=n_pairs, seed=1_000_003 + block, frac_procedural=0.0, block=block,
                    frac_indoor=0.0, frac_hand=0.0, hard_negatives=False, camera_looks=False)
