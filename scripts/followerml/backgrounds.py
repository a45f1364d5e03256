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


# -- Procedural indoor scenes ----------------------------------------------------------------
# The real follower flies indoors: walls, doors, desks, cabinets and chairs (dark furniture is
# what the first models fired on), windows and lamps (where auto-exposure clips), a safety net.
# A scene is drawn once per pair on a canvas twice the output size and filmed by the same
# virtual camera as the photographs, so it moves consistently between the two frames.

INDOOR_W, INDOOR_H = 2 * OUT_W, 2 * OUT_H


def _rect(img: np.ndarray, x0: float, y0: float, x1: float, y1: float, gray: float) -> None:
    cv2.rectangle(img, (int(x0), int(y0)), (int(x1), int(y1)), float(gray), -1)


def indoor_scene(rng: np.random.Generator) -> np.ndarray:
    """A random room as gray uint8 [INDOOR_H, INDOOR_W]."""
    w, h = INDOOR_W, INDOOR_H
    img = np.empty((h, w), np.float32)
    horizon = float(rng.uniform(0.45, 0.85)) * h
    wall, floor = float(rng.uniform(0.3, 0.9)), float(rng.uniform(0.15, 0.7))
    ys = np.arange(h, dtype=np.float32)[:, None]
    grad = float(rng.normal(0, 0.15))
    img[:] = wall + grad * (ys / h - 0.5)
    img[int(horizon):] = floor + grad * 0.5 * (ys[int(horizon):] / h - 0.5)
    if rng.random() < 0.5:  # floor tiles or mats: lines converging to a vanishing point
        vx = float(rng.uniform(0, w))
        for x in np.linspace(-w, 2 * w, int(rng.integers(6, 16))):
            cv2.line(img, (int(vx), int(horizon)), (int(x), h), floor * float(rng.uniform(0.6, 1.3)), 2)
    for _ in range(int(rng.integers(0, 3))):  # windows, clipped bright, with mullions
        x0, y0 = float(rng.uniform(0, w * 0.85)), float(rng.uniform(0, horizon * 0.5))
        ww, wh = float(rng.uniform(60, 220)), float(rng.uniform(60, horizon - y0))
        _rect(img, x0, y0, x0 + ww, y0 + wh, float(rng.uniform(0.85, 1.0)))
        bar = float(rng.uniform(0.1, 0.5))
        cv2.line(img, (int(x0 + ww / 2), int(y0)), (int(x0 + ww / 2), int(y0 + wh)), bar, int(rng.integers(2, 6)))
        cv2.line(img, (int(x0), int(y0 + wh / 2)), (int(x0 + ww), int(y0 + wh / 2)), bar, int(rng.integers(2, 6)))
    for _ in range(int(rng.integers(0, 3))):  # doors with frames and a handle
        dw = float(rng.uniform(70, 130))
        x0 = float(rng.uniform(0, w - dw))
        y0 = horizon - float(rng.uniform(1.8, 2.4)) * dw
        g = float(rng.uniform(0.1, 0.8))
        _rect(img, x0 - 6, y0 - 6, x0 + dw + 6, horizon, float(np.clip(g + rng.normal(0, 0.2), 0, 1)))
        _rect(img, x0, y0, x0 + dw, horizon, g)
        cv2.circle(img, (int(x0 + dw * 0.85), int((y0 + horizon) / 2)), 4, float(rng.uniform(0, 1)), -1)
    for _ in range(int(rng.integers(1, 5))):  # dark furniture: cabinets and shelves
        cw, ch = float(rng.uniform(50, 260)), float(rng.uniform(60, 300))
        x0 = float(rng.uniform(-cw / 2, w - cw / 2))
        y1 = horizon + float(rng.uniform(-10, 60))
        g = float(rng.uniform(0.0, 0.3))
        _rect(img, x0, y1 - ch, x0 + cw, y1, g)
        for k in range(1, int(rng.integers(1, 4))):
            cv2.line(img, (int(x0 + cw * k / 3), int(y1 - ch)), (int(x0 + cw * k / 3), int(y1)), g + 0.1, 2)
    for _ in range(int(rng.integers(0, 3))):  # desks and chairs
        dw = float(rng.uniform(80, 260))
        x0, top = float(rng.uniform(-40, w - dw)), horizon + float(rng.uniform(-40, 80))
        g = float(rng.uniform(0.0, 0.6))
        _rect(img, x0, top, x0 + dw, top + 10, g)
        leg = float(rng.uniform(40, 90))
        for lx in (x0 + 5, x0 + dw - 12):
            _rect(img, lx, top, lx + 7, top + leg, g * 0.8)
        if rng.random() < 0.6:  # a chair in front
            cx = x0 + float(rng.uniform(0, dw))
            cg = float(rng.uniform(0.0, 0.25))
            _rect(img, cx, top - 50, cx + 40, top + 20, cg)
            _rect(img, cx - 5, top + 20, cx + 45, top + 30, cg)
            cv2.line(img, (int(cx + 20), int(top + 30)), (int(cx + 20), int(top + 70)), cg, 5)
    for _ in range(int(rng.integers(0, 3))):  # lamps: a bright disc with a glow
        glow = np.zeros_like(img)
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, horizon)))
        cv2.circle(glow, c, int(rng.uniform(6, 25)), 1.0, -1)
        glow = cv2.GaussianBlur(glow, (0, 0), float(rng.uniform(4, 15)))
        img = np.maximum(img, glow * 1.2)
    if rng.random() < 0.3:  # the laboratory's safety net
        step, g = int(rng.integers(10, 30)), float(rng.uniform(0.0, 0.5))
        for x in range(int(rng.integers(0, step)), w, step):
            cv2.line(img, (x, 0), (x + int(rng.normal(0, 20)), h), g, 1)
        for y in range(int(rng.integers(0, step)), h, step):
            cv2.line(img, (0, y), (w, y + int(rng.normal(0, 20))), g, 1)
    img += rng.normal(0, float(rng.uniform(0.0, 0.03)), img.shape).astype(np.float32)  # texture
    img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.5, 1.5)))
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def random_indoor_pan(rng: np.random.Generator) -> PhotoPan:
    """A virtual camera moving over a freshly drawn room."""
    room = indoor_scene(rng)
    scale = float(rng.uniform(0.5, 1.0) * min(INDOOR_W / OUT_W, INDOOR_H / OUT_H))
    half_w, half_h = OUT_W * scale / 2, OUT_H * scale / 2
    cx = float(rng.uniform(half_w, max(half_w + 1, INDOOR_W - half_w)))
    cy = float(rng.uniform(half_h, max(half_h + 1, INDOOR_H - half_h)))
    speed, th = float(rng.uniform(0, 5)) * scale, float(rng.uniform(0, 2 * math.pi))
    return PhotoPan(room, (cx, cy), (speed * math.cos(th), speed * math.sin(th)), scale,
                    float(math.exp(rng.normal(0, 0.01))), float(rng.normal(0, 0.05)),
                    float(rng.normal(0, 0.004)), bool(rng.integers(2)))
