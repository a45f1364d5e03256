"""The camera model of the contract (shared with the Rust side).

Pinhole, principal point at (W/2, H/2), fx = (W/2)/tan(hfov/2), fy = (H/2)/tan(vfov/2),
hfov = 37 deg, vfov = 28 deg; camera frame x right, y down, z forward, metres. Pixel (i, j)
covers [i, i+1) x [j, j+1), so pixel centres are at (i + 0.5, j + 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

HFOV_DEG = 37.0
VFOV_DEG = 28.0
WIDTH_M = 0.50
HEIGHT_M = 0.15


@dataclass(frozen=True)
class Camera:
    width: int = 96
    height: int = 72
    hfov_deg: float = HFOV_DEG
    vfov_deg: float = VFOV_DEG

    @property
    def fx(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def fy(self) -> float:
        return (self.height / 2) / math.tan(math.radians(self.vfov_deg) / 2)

    def project(self, pts: np.ndarray) -> np.ndarray:
        """Project camera-frame points [..., 3] to pixel coordinates [..., 2]."""
        pts = np.asarray(pts, dtype=np.float64)
        z = pts[..., 2]
        u = self.width / 2 + self.fx * pts[..., 0] / z
        v = self.height / 2 + self.fy * pts[..., 1] / z
        return np.stack([u, v], axis=-1)

    def scaled(self, width: int, height: int) -> "Camera":
        """Same field of view at another resolution."""
        return Camera(width, height, self.hfov_deg, self.vfov_deg)


def range_from_area(area_frac: float, cam: Camera, fill: float,
                    width_m: float = WIDTH_M, height_m: float = HEIGHT_M) -> float:
    """Contract formula: Z = sqrt(width*height*fill * fx*fy / (area_frac * W * H))."""
    return math.sqrt(width_m * height_m * fill * cam.fx * cam.fy
                     / (area_frac * cam.width * cam.height))
