"""Camera looks: what the follower's webcam does to a scene before the network sees it.

The real frames (the authors' webcam clip) are small, JPEG-compressed, soft, noisy and
auto-exposed. A :class:`CameraLook` is one random draw of those effects; the bank applies the
same look to both frames of a pair (only the sensor noise differs from frame to frame, as it does
on a real sensor), so the temporal Siamese loss never sees a change the camera did not make.
The order is the physical one: exposure and tone curve, lens (vignetting, defocus, motion blur),
sampling at the capture size, sensor noise and quantisation, JPEG, then the resize to the
model's input that the flight binary or the evaluation does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class CameraLook:
    """One camera's rendering of a scene; sizes are (width, height) in pixels."""

    capture: tuple[int, int] | None  # sensor size of a resolution round trip; None: straight to the input
    jpeg_quality: int | None  # None: no compression
    defocus_sigma_px: float  # Gaussian blur, in model-input pixels (0: sharp)
    motion_len_px: float  # length of a linear motion blur, model-input pixels (0: none)
    motion_angle_rad: float
    read_noise: float  # sensor noise sigma, gray levels of 255, independent per frame
    shot_noise: float  # extra sigma at full white, gray levels (grows as sqrt of the signal)
    gamma: float  # tone curve exponent on [0, 1]
    exposure: float  # gain before the tone curve
    black: float  # black-level offset, fraction of full scale
    white: float  # level that saturates to 255 (auto-exposure clipping highlights), in (0, 1]
    vignette: float  # brightness lost in the corners, fraction


def webcam_capture(out_size: tuple[int, int]) -> tuple[int, int]:
    """The authors' webcam's capture size for a model input of ``out_size``: 2/3 of it (64x48
    for 96x72)."""
    return out_size[0] * 2 // 3, out_size[1] * 2 // 3


def random_look(rng: np.random.Generator, out_size: tuple[int, int]) -> CameraLook:
    """A random look for a model input of ``out_size``."""
    ow, oh = out_size
    r = rng.random()
    if r < 0.4:
        capture: tuple[int, int] | None = webcam_capture(out_size)
    elif r < 0.55:
        capture = (ow * 5 // 6, oh * 5 // 6)
    else:
        capture = None
    jpeg = int(rng.integers(25, 96)) if rng.random() < 0.6 else None
    defocus = float(rng.uniform(0.3, 1.2)) if rng.random() < 0.5 else 0.0
    motion = float(rng.uniform(1.5, 4.0)) if rng.random() < 0.25 else 0.0
    return CameraLook(
        capture=capture, jpeg_quality=jpeg, defocus_sigma_px=defocus, motion_len_px=motion,
        motion_angle_rad=float(rng.uniform(0, math.pi)),
        read_noise=float(rng.uniform(1.0, 6.0)), shot_noise=float(rng.uniform(0.0, 6.0)),
        gamma=float(math.exp(rng.uniform(math.log(0.6), math.log(1.6)))),
        exposure=float(math.exp(rng.uniform(math.log(0.6), math.log(1.6)))),
        black=float(rng.uniform(-0.05, 0.08)), white=float(rng.uniform(0.75, 1.0)),
        vignette=float(rng.uniform(0.1, 0.45)) if rng.random() < 0.5 else 0.0,
    )


def _motion_kernel(length: float, angle: float) -> np.ndarray:
    n = max(3, int(math.ceil(length)) | 1)
    k = np.zeros((n, n), np.float32)
    c = n // 2
    dx, dy = math.cos(angle) * length / 2, math.sin(angle) * length / 2
    cv2.line(k, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1)
    return k / max(float(k.sum()), 1e-6)


def _vignette(shape: tuple[int, int], strength: float) -> np.ndarray:
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((x - (w - 1) / 2) / (w / 2)) ** 2 + ((y - (h - 1) / 2) / (h / 2)) ** 2
    return 1.0 - strength * (r2 / 2.0)  # corners (r2 = 2) lose ``strength``


def apply(img: np.ndarray, look: CameraLook, noise_rng: np.random.Generator,
          out_size: tuple[int, int]) -> np.ndarray:
    """A float gray scene in [0, 1] (any size, e.g. 320x240) -> uint8 model input ``out_size``."""
    ow, oh = out_size
    scale = img.shape[1] / ow  # work pixels per model-input pixel
    v = np.clip(img.astype(np.float32) * look.exposure + look.black, 0.0, None)
    v = np.clip(v / look.white, 0.0, 1.0) ** look.gamma
    if look.vignette > 0:
        v = v * _vignette(v.shape, look.vignette)
    if look.defocus_sigma_px > 0:
        v = cv2.GaussianBlur(v, (0, 0), look.defocus_sigma_px * scale)
    if look.motion_len_px > 0:
        v = cv2.filter2D(v, -1, _motion_kernel(look.motion_len_px * scale, look.motion_angle_rad))
    size = look.capture or (ow, oh)
    small = cv2.resize(v, size, interpolation=cv2.INTER_AREA)
    sigma = np.sqrt(look.read_noise ** 2 + look.shot_noise ** 2 * np.clip(small, 0, 1)) / 255.0
    small = small + noise_rng.standard_normal(small.shape).astype(np.float32) * sigma
    q = np.clip(np.round(small * 255), 0, 255).astype(np.uint8)
    if look.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", q, [cv2.IMWRITE_JPEG_QUALITY, look.jpeg_quality])
        if ok:
            q = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    if size != (ow, oh):
        q = cv2.resize(q, (ow, oh), interpolation=cv2.INTER_LINEAR)
    return q
