"""Green key plus skin removal: turns a greenscreen frame into the quadcopter mask.

The paper keys the greenscreen and then removes the hand and forearm that hold the quadcopter
with a pixel-based skin model. We do the same with fixed thresholds measured on the authors'
video: the screen is a pale olive green (OpenCV HSV hue 27-44 of 180, saturation 56-99,
value 132-156); skin is the classic YCrCb box (Cr 138-180, Cb 77-130) restricted to reddish hues
so the quadcopter's red/orange parts are not all lost. What remains, cleaned of specks, is the
quadcopter mask.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass

import cv2
import numpy as np

from . import paths

# Thresholds (OpenCV conventions: H in [0,180), S and V in [0,255]).
GREEN_H = (22, 52)
GREEN_S_MIN = 35
GREEN_V_MIN = 70
SKIN_CR = (138, 180)
SKIN_CB = (77, 130)
SKIN_HUE_MAX = 20  # reddish hues only: hue <= 20 or >= 165
SKIN_HUE_WRAP = 165
SKIN_DILATE_PX = 2  # skin edges are blurred by motion; eat a thin rim around them
MIN_COMPONENT_FRAC = 0.05  # components smaller than this fraction of the largest are specks
MIN_MASK_PX = 40  # below this the frame counts as "no quadcopter" (at 320x240)
KEY_VERSION = 3  # bump when the keying code changes (part of the cache key)
HAND_OPEN_PX = 3  # opening of the held-in-hand mask: drops the keyed screen's edge fringe


def green_mask(bgr: np.ndarray) -> np.ndarray:
    """Boolean mask of greenscreen pixels."""
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    return (h >= GREEN_H[0]) & (h <= GREEN_H[1]) & (s >= GREEN_S_MIN) & (v >= GREEN_V_MIN)


def skin_mask(bgr: np.ndarray) -> np.ndarray:
    """Boolean mask of skin-coloured pixels (YCrCb box, reddish hue)."""
    ycc = cv2.cvtColor(bgr, cv2.COLOR_BGR2YCrCb)
    cr, cb = ycc[..., 1], ycc[..., 2]
    h = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)[..., 0]
    return (
        (cr >= SKIN_CR[0]) & (cr <= SKIN_CR[1]) & (cb >= SKIN_CB[0]) & (cb <= SKIN_CB[1])
        & ((h <= SKIN_HUE_MAX) | (h >= SKIN_HUE_WRAP))
    )


def quad_mask(bgr: np.ndarray) -> np.ndarray:
    """Boolean quadcopter mask of one greenscreen frame: not green, not (near) skin, no specks."""
    green = green_mask(bgr)
    skin = skin_mask(bgr)
    k = 2 * SKIN_DILATE_PX + 1
    skin_d = cv2.dilate(skin.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    base = ~green & ~skin_d
    q = base.astype(np.uint8)
    # Opening removes isolated noise pixels of the compressed video.
    q = cv2.morphologyEx(q, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    # Decide which parts belong together on a closed copy (thin props and arms join the body),
    # but keep only the original pixels so the mask never grows onto green or skin.
    closed = cv2.morphologyEx(q, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
    if n <= 1:
        return np.zeros(q.shape, bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.zeros(n, bool)
    keep[1:] = areas >= MIN_COMPONENT_FRAC * areas.max()
    out = keep[lab] & (q > 0) & base  # an even-kernel opening can shift pixels by one
    if out.sum() < MIN_MASK_PX:
        return np.zeros(q.shape, bool)
    return out


def hand_mask(bgr: np.ndarray, quad: np.ndarray) -> np.ndarray:
    """Boolean mask of what holds the quadcopter: neither greenscreen nor quadcopter, opened so
    the screen's edge fringe and compression specks drop out. Training keeps these pixels in the
    image, labelled background: in the real footage a person's hand and arm hold the leader."""
    rest = (~green_mask(bgr) & ~quad).astype(np.uint8)
    k = np.ones((HAND_OPEN_PX, HAND_OPEN_PX), np.uint8)
    return cv2.morphologyEx(rest, cv2.MORPH_OPEN, k) > 0


@dataclass
class KeyedVideo:
    """The greenscreen video keyed once: gray frames, the quadcopter's and the hand's masks."""

    gray: np.ndarray  # uint8 [N, 240, 320]
    mask: np.ndarray  # bool [N, 240, 320]: the quadcopter
    hand: np.ndarray  # bool [N, 240, 320]: hand and forearm (and anything else held in view)

    @property
    def n(self) -> int:
        return int(self.gray.shape[0])


def fold_block(frame_index: int, n_frames: int, n_folds: int = 4) -> int:
    """Contiguous block (0..n_folds-1) of a raw greenscreen frame index; -1 stays -1."""
    if frame_index < 0:
        return -1
    return min(n_folds - 1, frame_index * n_folds // n_frames)


@functools.lru_cache(maxsize=1)
def keyed_greenscreen() -> KeyedVideo:
    """Key the whole greenscreen video (cached in out/cache/, keyed by the thresholds)."""
    from . import video

    src = paths.require_data(paths.GREENSCREEN_NAME)
    tag = hashlib.sha1(
        repr((KEY_VERSION, GREEN_H, GREEN_S_MIN, GREEN_V_MIN, SKIN_CR, SKIN_CB, SKIN_HUE_MAX, SKIN_HUE_WRAP,
              SKIN_DILATE_PX, MIN_COMPONENT_FRAC, MIN_MASK_PX, HAND_OPEN_PX, src.stat().st_size)).encode()
    ).hexdigest()[:12]
    cache = paths.ensure_dir(paths.CACHE_DIR) / f"keyed_{tag}.npz"
    if cache.is_file():
        z = np.load(cache)
        return KeyedVideo(gray=z["gray"], mask=np.unpackbits(z["mask"], axis=-1).astype(bool),
                          hand=np.unpackbits(z["hand"], axis=-1).astype(bool))
    frames = video.greenscreen_frames()
    gray = np.stack([cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames])
    mask = np.stack([quad_mask(f) for f in frames])
    hand = np.stack([hand_mask(f, m) for f, m in zip(frames, mask)])
    tmp = cache.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, gray=gray, mask=np.packbits(mask, axis=-1), hand=np.packbits(hand, axis=-1))
    tmp.replace(cache)
    return KeyedVideo(gray=gray, mask=mask, hand=hand)
