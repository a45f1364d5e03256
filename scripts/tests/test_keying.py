"""Green key and skin removal on real frames of the authors' greenscreen video."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from followerml import keying, paths

pytestmark = pytest.mark.skipif(not paths.have_data(paths.GREENSCREEN_NAME),
                                reason=paths.skip_reason(paths.GREENSCREEN_NAME))

# Frames where the hand holds the quadcopter in mid-screen (checked by eye on a contact sheet),
# and frames of empty greenscreen.
HELD = (250, 300, 350, 400, 500)
EMPTY = (0, 60, 760)


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    from followerml import video

    return video.greenscreen_frames()


@pytest.mark.parametrize("i", HELD)
def test_mask_is_one_compact_blob_of_plausible_size(frames: np.ndarray, i: int) -> None:
    m = keying.quad_mask(frames[i])
    frac = m.mean()
    assert 0.01 < frac < 0.25, f"mask covers {frac:.3f} of the frame"
    # After closing the gaps (<= 15 px at 320x240) between props, arms and body, one component
    # holds almost all of it.
    closed = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((15, 15), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(closed)
    biggest = stats[1:, cv2.CC_STAT_AREA].argmax() + 1
    assert (m & (lab == biggest)).sum() >= 0.85 * m.sum()
    # Compact: the blob's bounding box is well inside the frame size.
    x, y, w, h = stats[biggest, :4]
    assert w < 0.8 * m.shape[1] and h < 0.8 * m.shape[0]


@pytest.mark.parametrize("i", HELD)
def test_mask_has_no_green_and_no_skin(frames: np.ndarray, i: int) -> None:
    f = frames[i]
    m = keying.quad_mask(f)
    green = keying.green_mask(f)
    skin = keying.skin_mask(f)
    assert green.sum() > 0.5 * green.size  # the screen fills most of the frame
    assert skin.sum() > 500, "the forearm is in view in these frames: skin must be found"
    assert not (m & green).any()
    assert not (m & skin).any()


@pytest.mark.parametrize("i", HELD)
def test_forearm_is_removed(frames: np.ndarray, i: int) -> None:
    # Without skin removal the arm, which reaches the right edge, would be in the mask.
    f = frames[i]
    m = keying.quad_mask(f)
    not_green = ~keying.green_mask(f)
    right = slice(300, 320)
    assert not_green[:, right].sum() > 50, "expected the forearm at the right edge"
    assert m[:, right].sum() < 0.2 * not_green[:, right].sum()


@pytest.mark.parametrize("i", EMPTY)
def test_empty_greenscreen_gives_empty_mask(frames: np.ndarray, i: int) -> None:
    assert not keying.quad_mask(frames[i]).any()


def test_fold_blocks_are_contiguous_and_balanced() -> None:
    from followerml import inject

    k = keying.keyed_greenscreen()
    area = k.mask.reshape(k.n, -1).sum(1)
    blocks = inject.frame_blocks(area)
    assert (np.diff(blocks) >= 0).all() and blocks[0] == 0 and blocks[-1] == 3
    per_block = np.bincount(blocks[area > 0], minlength=4)
    assert per_block.min() >= 0.8 * per_block.max(), per_block
