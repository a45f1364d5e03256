"""The procedural renderer: its mask against the projected geometry, and silhouette_fill."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from pathlib import Path

from followerml import render
from followerml.camera import Camera

POSES = [
    render.Pose((0.0, 0.0, 2.0)),
    render.Pose((0.3, -0.1, 2.5), roll=0.3, pitch=-0.2, yaw=0.8),
    render.Pose((-0.2, 0.15, 1.5), roll=-0.2, pitch=0.5, yaw=2.5),
]


def test_airframe_is_50_by_50_by_15_cm() -> None:
    af = render.Airframe()
    v = np.concatenate([p.verts for p in render.build_parts(af)])
    ext = v.max(0) - v.min(0)
    # Prism polygons inscribe the prop circles, so the x/y extent is at most 0.50 m.
    assert ext[0] == pytest.approx(0.50, abs=0.005) and ext[1] == pytest.approx(0.50, abs=0.005)
    assert ext[2] == pytest.approx(0.15, abs=1e-9)
    assert np.allclose((v.max(0) + v.min(0)) / 2, 0, atol=0.005)  # origin = bbox centre


@pytest.mark.parametrize("pose", POSES)
def test_mask_bbox_matches_projected_vertices(pose: render.Pose) -> None:
    cam = Camera(320, 240)
    r = render.render(pose, cam, supersample=8)
    uv = render.projected_vertices(pose, cam)
    ys, xs = np.nonzero(r.mask > 0.5)
    # Pixel i covers [i, i+1): the mask's extent equals the projected extent within a pixel.
    assert xs.min() == pytest.approx(uv[:, 0].min(), abs=1.0)
    assert xs.max() + 1 == pytest.approx(uv[:, 0].max(), abs=1.0)
    assert ys.min() == pytest.approx(uv[:, 1].min(), abs=1.0)
    assert ys.max() + 1 == pytest.approx(uv[:, 1].max(), abs=1.0)


def test_single_part_coverage_equals_polygon_area() -> None:
    cam = Camera(320, 240)
    pose = render.Pose((0.05, 0.02, 1.0), roll=0.2, pitch=0.3, yaw=0.5)
    part = render.Part(render._box((0, 0, 0), (0.2, 0.1, 0.05)), gray=1.0)
    r = render.render(pose, cam, supersample=8, parts=[part])
    hull = cv2.convexHull(cam.project(render.to_camera(part.verts, pose)).astype(np.float32))
    area = cv2.contourArea(hull)
    assert r.mask.sum() == pytest.approx(area, rel=0.01)
    # Centroid of the coverage equals the polygon centroid.
    mom = cv2.moments(hull)
    ys, xs = np.mgrid[0:240, 0:320]
    cx = ((xs + 0.5) * r.mask).sum() / r.mask.sum()
    cy = ((ys + 0.5) * r.mask).sum() / r.mask.sum()
    assert cx == pytest.approx(mom["m10"] / mom["m00"], abs=0.05)
    assert cy == pytest.approx(mom["m01"] / mom["m00"], abs=0.05)


def test_level_pose_from_behind_is_centred_and_symmetric() -> None:
    cam = Camera(96, 72)
    r = render.render(render.Pose((0.0, 0.0, 2.0)), cam, supersample=8)
    ys, xs = np.nonzero(r.mask > 0.5)
    assert (xs.min() + xs.max() + 1) / 2 == pytest.approx(48, abs=0.6)
    # Left-right symmetric, up to the rasteriser's 1/16-pixel vertex rounding at the edges.
    assert np.abs(r.mask - r.mask[:, ::-1]).max() < 0.2
    assert abs(r.mask[:, :48].sum() - r.mask[:, 48:].sum()) < 0.01 * r.mask.sum()
    # Width of the silhouette: about 0.50 m at 2 m (props nearer/farther change it slightly).
    assert xs.max() + 1 - xs.min() == pytest.approx(cam.fx * 0.5 / 2.0, rel=0.1)


def test_silhouette_fill_is_plausible() -> None:
    fill = render.silhouette_fill()
    assert 0.25 < fill < 0.6


def test_range_from_area_recovers_distance() -> None:
    cam = Camera(96, 72)
    # The binary's forward model (followerml.forward): the default [leader] section with the
    # measured fill; on the axis only the front counts.
    m = cam.model({"silhouette_fill": render.silhouette_fill()})
    # The contract's area formula holds from about 2 m; nearer, the 0.5 m depth of the airframe
    # makes perspective enlarge the near props (at 1 m the estimate is ~10 % short).
    for z in (2.0, 3.0, 4.0):
        r = render.render(render.Pose((0.0, 0.0, z)), cam, supersample=8)
        est = m.range_m(cam.project(np.array([0.0, 0.0, z])), float(r.mask.sum()) / (96 * 72))
        assert est == pytest.approx(z, rel=0.05)


def test_range_from_area_off_the_axis_needs_the_side_and_top() -> None:
    """Off the axis the leader shows its top (and side): the binary's model (the default
    [leader] section: front, side, top and bottom) keeps range from the rendered silhouette within a
    few per cent, where the frontal term alone, the Python formula before the forward model was
    shared, came out 23-30 % short."""
    cam = Camera(96, 72)
    full = cam.model()
    front = cam.model({"side_area_m2": 0.0, "top_area_m2": 0.0, "bottom_area_m2": 0.0, "elevation_gain": [1.0] * 9})
    ys, xs = np.mgrid[0:72, 0:96] + 0.5
    for qx, qy, z in ((0.0, 0.15, 3.0), (0.2, 0.2, 3.0), (0.25, -0.2, 2.5)):
        m = render.render(render.Pose((qx * z, qy * z, z)), cam, supersample=8).mask
        c = [float((m * xs).sum() / m.sum()), float((m * ys).sum() / m.sum())]
        a = float(m.sum()) / (96 * 72)
        assert full.range_m(c, a) == pytest.approx(z, rel=0.07)
        assert front.range_m(c, a) < 0.8 * z


def test_transparent_props_leave_the_mask() -> None:
    cam = Camera(96, 72)
    pose = render.Pose((0.0, 0.0, 1.5), pitch=-math.radians(60))
    solid = render.render(pose, cam, render.Airframe(prop_opacity=1.0))
    faint = render.render(pose, cam, render.Airframe(prop_opacity=0.1))
    assert faint.mask.sum() < 0.8 * solid.mask.sum()
    assert solid.alpha.max() == pytest.approx(1.0)


def test_apparent_area_model_matches_the_config_and_the_geometry() -> None:
    import tomllib

    m = render.apparent_area_model()
    af = render.Airframe()
    # The front agrees with the silhouette seen straight from behind; the top grows with the
    # four propeller discs (less than their whole 4 pi r^2: parts overlap in projection).
    assert m["fill"] == pytest.approx(render.silhouette_fill(), rel=0.06)
    assert 0.5 * 4 * math.pi * af.prop_radius**2 < m["top_m2"] < 1.1 * 4 * math.pi * af.prop_radius**2
    assert 0.0 < m["side_m2"] < m["front_m2"] and m["median_rel_residual"] < 0.1
    # Below the areas seen at 90 degrees, which a box would give.
    side90, top90 = render.side_and_top_areas()
    assert m["side_m2"] < side90 and m["top_m2"] < top90
    # From below, arms and landing gear show beside the discs: more than from above, still
    # less than straight from below (the same outline as from above, seen from far).
    assert m["top_m2"] < m["bottom_m2"] < top90
    cfg = tomllib.loads((Path(__file__).resolve().parents[2] / "config" / "follower.toml").read_text())
    assert cfg["leader"]["silhouette_fill"] == pytest.approx(m["fill"], abs=1e-3)
    assert cfg["leader"]["side_area_m2"] == pytest.approx(m["side_m2"], abs=1e-4)
    assert cfg["leader"]["top_area_m2"] == pytest.approx(m["top_m2"], abs=1e-3)
    assert cfg["leader"]["bottom_area_m2"] == pytest.approx(m["bottom_m2"], abs=1e-3)
    assert cfg["leader"]["elevation_gain"] == pytest.approx(m["elevation_gain"], abs=1e-3)
    # The correction earns its place: it fits the views better than the line alone, and on
    # views the fit never saw it ranges better than the line, which ranges better than one
    # symmetric term.
    assert m["median_rel_residual"] < 0.8 * m["median_rel_residual_linear"]
    held = m["held_out"]["range_ratio"]
    dev = {form: held[form]["median_abs_dev"] for form in held}
    assert dev["corrected"] < 0.7 * dev["linear"] < 0.7 * dev["symmetric_linear"]
    assert abs(held["corrected"]["below_axis_seen_from_above"] - 1) < 0.01
    assert abs(held["corrected"]["above_axis_seen_from_below"] - 1) < 0.02
