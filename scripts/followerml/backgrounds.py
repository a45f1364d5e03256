"""Background "videos": the authors' laboratory video and pan/zoom paths over real photographs.

The laboratory video alone is one room, so most backgrounds are made by moving a virtual camera
(pan, zoom, small roll) over photographs that ship inside the scikit-image wheel (they load
offline). Every background is a function of a frame offset ``k`` (0 for frame t, +-1 for its
partner), so both frames of a pair see one consistent, slowly moving scene.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

# Photographs bundled in the scikit-image wheel (checked to load without a download).
PHOTO_NAMES: tuple[str, ...] = (
    "camera", "astronaut", "coffee", "chelsea", "rocket", "brick", "grass", "gravel",
    "text", "page", "coins", "moon", "clock", "immunohistochemistry", "retina",
    "hubble_deep_field",
)

OUT_W, OUT_H = 320, 240

Background = Callable[[int], np.ndarray]  # frame offset -> gray uint8 [240, 320]


@functools.lru_cache(maxsize=1)
def photos() -> tuple[np.ndarray, ...]:
    """The photographs as gray uint8, upscaled so the short side is at least 480 px."""
    import skimage.data as skd

    out = []
    for name in PHOTO_NAMES:
        img = getattr(skd, name)()
        if img.ndim == 3:
            img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
        img = np.ascontiguousarray(img.astype(np.uint8))
        s = 480 / min(img.shape)
        if s > 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC)
        out.append(img)
    return tuple(out)


@dataclass
class PhotoPan:
    """A virtual camera moving over one photograph: centre, zoom and roll drift per frame."""

    photo: np.ndarray
    centre: tuple[float, float]
    velocity: tuple[float, float]  # source pixels per frame
    scale: float  # source pixels per output pixel
    scale_rate: float  # multiplicative zoom per frame
    angle: float  # radians
    angle_rate: float
    flip: bool

    def __call__(self, k: int) -> np.ndarray:
        cx = self.centre[0] + self.velocity[0] * k
        cy = self.centre[1] + self.velocity[1] * k
        s = self.scale * self.scale_rate ** k
        a = self.angle + self.angle_rate * k
        ca, sa = math.cos(a) * s, math.sin(a) * s
        # Output pixel (x, y) samples source at centre + R*s*(x - W/2, y - H/2).
        m = np.array([[ca, -sa, cx - ca * OUT_W / 2 + sa * OUT_H / 2],
                      [sa, ca, cy - sa * OUT_W / 2 - ca * OUT_H / 2]], np.float64)
        img = cv2.warpAffine(self.photo, m, (OUT_W, OUT_H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REFLECT)
        return img[:, ::-1].copy() if self.flip else img


def random_photo_pan(rng: np.random.Generator) -> PhotoPan:
    ph = photos()
    photo = ph[int(rng.integers(len(ph)))]
    h, w = photo.shape
    max_scale = min(w / OUT_W, h / OUT_H)
    scale = float(rng.uniform(0.4, 1.0) * max_scale)
    half_w, half_h = OUT_W * scale / 2, OUT_H * scale / 2
    cx = float(rng.uniform(half_w, max(half_w + 1, w - half_w)))
    cy = float(rng.uniform(half_h, max(half_h + 1, h - half_h)))
    speed = float(rng.uniform(0, 6)) * scale
    th = float(rng.uniform(0, 2 * math.pi))
    return PhotoPan(photo, (cx, cy), (speed * math.cos(th), speed * math.sin(th)), scale,
                    float(math.exp(rng.normal(0, 0.01))), float(rng.normal(0, 0.1)),
                    float(rng.normal(0, 0.005)), bool(rng.integers(2)))


@dataclass
class LabClip:
    """The laboratory video from frame ``start``, with a fixed zoom crop and optional flip."""

    frames: np.ndarray  # gray uint8 [N, 240, 320]
    start: int
    zoom: float
    cx: float
    cy: float
    flip: bool

    def __call__(self, k: int) -> np.ndarray:
        f = self.frames[int(np.clip(self.start + k, 0, len(self.frames) - 1))]
        if self.zoom > 1.0:
            s = 1.0 / self.zoom
            m = np.array([[s, 0, self.cx - s * OUT_W / 2], [0, s, self.cy - s * OUT_H / 2]])
            f = cv2.warpAffine(f, m, (OUT_W, OUT_H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REFLECT)
        return f[:, ::-1].copy() if self.flip else f


def random_lab_clip(rng: np.random.Generator, frames: np.ndarray) -> LabClip:
    n = len(frames)
    zoom = float(rng.uniform(1.0, 1.8)) if rng.random() < 0.6 else 1.0
    hw, hh = OUT_W / (2 * zoom), OUT_H / (2 * zoom)
    return LabClip(frames, int(rng.integers(1, n - 1)), zoom,
                   float(rng.uniform(hw, OUT_W - hw)), float(rng.uniform(hh, OUT_H - hh)),
                   bool(rng.integers(2)))
