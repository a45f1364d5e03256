"""The camera model of the contract (shared with the Rust side), for the renderer and the
simulator: the image size and field of view. Its formulas are ``followerml.forward``'s (the
one Python copy of src/localise.rs: pixel convention, focal lengths, projection, mount
rotation, attitude de-rotation and range from blob area); see that module's notes.

Pinhole, principal point at (W/2, H/2), fx = (W/2)/tan(hfov/2), fy = (H/2)/tan(vfov/2),
hfov = 37 deg, vfov = 28 deg; camera frame x right, y down, z forward, metres. Pixel (i, j)
covers [i, i+1) x [j, j+1), so pixel centres are at (i + 0.5, j + 0.5).

Range from area is :meth:`Camera.model` (a ``forward.CameraModel``) and its ``camera_point`` /
``range_m``: the leader's apparent area along the ray, front, side and top, as the binary has
it. (The front-only ``range_from_area`` that was here is gone: off the axis it made the range
short, by 31 % at the corner of a 96 x 72 image with the default [leader] section.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from . import forward

HFOV_DEG = forward.DEFAULT_CAMERA["hfov_deg"]
VFOV_DEG = forward.DEFAULT_CAMERA["vfov_deg"]
WIDTH_M = forward.DEFAULT_LEADER["width_m"]
HEIGHT_M = forward.DEFAULT_LEADER["height_m"]


@dataclass(frozen=True)
class Camera:
    width: int = 96
    height: int = 72
    hfov_deg: float = HFOV_DEG
    vfov_deg: float = VFOV_DEG

    @property
    def fx(self) -> float:
        return forward.focal_lengths(self.width, self.height, math.radians(self.hfov_deg),
                                     math.radians(self.vfov_deg))[0]

    @property
    def fy(self) -> float:
        return forward.focal_lengths(self.width, self.height, math.radians(self.hfov_deg),
                                     math.radians(self.vfov_deg))[1]

    def project(self, pts: np.ndarray) -> np.ndarray:
        """Project camera-frame points [..., 3] to pixel coordinates [..., 2]."""
        return forward.project(pts, self.width, self.height, self.fx, self.fy)

    def scaled(self, width: int, height: int) -> "Camera":
        """Same field of view at another resolution."""
        return Camera(width, height, self.hfov_deg, self.vfov_deg)

    def model(self, leader: Mapping[str, float] | None = None, blob_area_gain: float = 1.0,
              camera: Mapping[str, Any] | None = None) -> forward.CameraModel:
        """The binary's localisation model for this image: ``leader`` a [leader] section
        (missing keys: the binary's defaults), ``camera`` the mount keys of a [camera] section
        (its field of view is this camera's)."""
        cam = {**(camera or {}), "hfov_deg": self.hfov_deg, "vfov_deg": self.vfov_deg}
        return forward.CameraModel.from_config(self.width, self.height, cam, leader, blob_area_gain)
