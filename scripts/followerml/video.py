"""Decoding of the authors' footage: the two AVI videos (cv2's bundled ffmpeg) and the webcam zip.

Decoded frames are kept in memory once per process (the videos are small: 854 and 641 frames at
320x240), because bank generation samples them many times.
"""

from __future__ import annotations

import functools
import zipfile
from pathlib import Path

import cv2
import numpy as np

from . import paths


def read_avi(path: Path | str) -> np.ndarray:
    """All frames of a video as uint8 BGR array [N, H, W, 3]."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise RuntimeError(f"cannot open video {path}")
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    if not frames:
        raise RuntimeError(f"no frames decoded from {path}")
    return np.stack(frames)


@functools.lru_cache(maxsize=4)
def greenscreen_frames() -> np.ndarray:
    """The authors' greenscreen video (BGR, 854 x 240 x 320 x 3)."""
    return read_avi(paths.require_data(paths.GREENSCREEN_NAME))


@functools.lru_cache(maxsize=4)
def background_frames_gray() -> np.ndarray:
    """The laboratory background video as gray uint8 [N, 240, 320]."""
    bgr = read_avi(paths.require_data(paths.BACKGROUND_NAME))
    return np.stack([cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in bgr])


def read_webcam_zip(path: Path | str | None = None) -> np.ndarray:
    """The webcam clip as gray uint8 [N, 48, 64], in frame-number order."""
    p = Path(path) if path else paths.require_data(paths.WEBCAM_NAME)
    with zipfile.ZipFile(p) as z:
        names = sorted(n for n in z.namelist() if n.lower().endswith(".jpg"))
        out = []
        for n in names:
            buf = np.frombuffer(z.read(n), np.uint8)
            img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise RuntimeError(f"cannot decode {n} in {p}")
            out.append(img)
    return np.stack(out)


def to_gray(bgr: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)


