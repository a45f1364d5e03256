"""One forward model: the Python copy (followerml.forward) against the golden cases in
tests/fixtures/forward_model_golden.json, which tests/forward_model.rs checks against the Rust
functions, to 1e-9 relative; the same hand-derived cases as on the Rust side; and the Python
users (Camera, the simulator's geometry, the renderer) going through forward.py.

Regenerate the golden file after a deliberate change of the model or of the case list with
``PYTHONPATH=scripts .venv/bin/python -m followerml.forward golden`` (and run both tests).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from followerml import forward
from followerml.camera import Camera

REL = 1e-9
GOLDEN = json.loads(forward.GOLDEN_PATH.read_text())


def _close(got: float, want: float) -> bool:
    return abs(got - want) <= REL * abs(want)


def _close_norm(got, want) -> bool:
    got, want = np.asarray(got, float), np.asarray(want, float)
    return float(np.linalg.norm(got - want)) <= REL * float(np.linalg.norm(want))


def test_the_golden_file_is_the_generators_case_list() -> None:
    assert GOLDEN["tolerance_rel"] == REL and GOLDEN["generator"] == forward.GOLDEN_COMMAND
    assert len(GOLDEN["cases"]) >= 40
    # Inputs exactly (a changed case list needs the file regenerated), outputs to REL below.
    want = json.loads(json.dumps(forward.golden_inputs()))
    assert [{"name": c["name"], **c["inputs"]} for c in GOLDEN["cases"]] == want


@pytest.mark.parametrize("case", GOLDEN["cases"], ids=[c["name"] for c in GOLDEN["cases"]])
def test_python_matches_the_golden_case(case: dict) -> None:
    inp, exp = case["inputs"], case["expected"]
    cam = {k: inp[k] for k in forward.DEFAULT_CAMERA}
    m = forward.CameraModel.from_config(inp["width"], inp["height"], cam, inp["leader"], inp["blob_area_gain"])
    att = inp["attitude_rad"]
    level = None if att is None else forward.level_from_body(*att)
    assert _close(m.fx, exp["fx"]) and _close(m.fy, exp["fy"])
    assert _close_norm(m.body_from_camera, exp["body_from_camera"])
    assert (level is None) == (exp["level_from_body"] is None)
    if level is not None:
        assert _close_norm(level, exp["level_from_body"])
    assert _close_norm(m.leader_faces_m2, exp["leader_faces_m2"])
    q = m.ray(inp["centroid_px"])
    assert _close_norm(q, exp["ray_cam"])
    assert _close_norm(m.level_ray(q, level), exp["ray_level"])
    assert _close(m.shown_area_m2(q, level), exp["shown_area_m2"])
    fix = m.fix(inp["centroid_px"], inp["area_frac"], level)
    assert (fix is None) == (exp["cam_m"] is None)
    if fix is None:
        return
    p_cam, p_body = fix
    assert _close(float(p_cam[2]), exp["range_m"])
    assert _close(m.range_m(inp["centroid_px"], inp["area_frac"], level), exp["range_m"])
    assert _close_norm(p_cam, exp["cam_m"]) and _close_norm(p_body, exp["body_m"])
    px = m.leader_pixels(p_cam, level)
    assert _close(px, exp["pixels"]) and _close(px, inp["area_frac"] * inp["width"] * inp["height"])
    # The projection puts the fix back on its centroid (to REL of the image width).
    for back in (m.project(p_cam), m.project_body(p_body)):
        assert float(np.linalg.norm(back - inp["centroid_px"])) <= REL * inp["width"]


# -- hand-derived cases (the same five in tests/forward_model.rs) ------------------------------

DEFAULT_LEADER = {"width_m": 0.5, "height_m": 0.15, "silhouette_fill": 0.344, "side_area_m2": 0.0088,
                  "top_area_m2": 0.104, "bottom_area_m2": 0.115, "elevation_gain": [1.0] * 9}


def _near(got, want) -> None:
    got, want = np.asarray(got, float), np.asarray(want, float)
    assert float(np.linalg.norm(got - want)) <= 1e-12 * max(float(np.linalg.norm(want)), 1.0), (got, want)


def test_hand_centre_pixel_zero_attitude() -> None:
    """The image centre at zero attitude, forward camera: Z = sqrt(a_f fx fy / (A W H)), on
    the optical axis and straight ahead in the body frame."""
    m = forward.CameraModel.from_config(96, 72, {"hfov_deg": 37.0, "vfov_deg": 28.0}, DEFAULT_LEADER)
    fx = 48.0 / math.tan(math.radians(18.5))
    fy = 36.0 / math.tan(math.radians(14.0))
    z = math.sqrt(0.5 * 0.15 * 0.344 * fx * fy / (0.01 * 96 * 72))
    for level in (None, forward.level_from_body(0.0, 0.0)):
        cam, body = m.fix([48.0, 36.0], 0.01, level)
        _near(cam[2], z)
        _near(cam, [0.0, 0.0, z])
        _near(body, [z, 0.0, 0.0])


def test_hand_right_edge_shows_the_side() -> None:
    """hfov 90 deg: u = W is 45 deg right, q = (1, 0, 1); front 0.075 + side 0.025 m^2, gain 1.3."""
    leader = {"width_m": 0.5, "height_m": 0.15, "silhouette_fill": 1.0, "side_area_m2": 0.025, "top_area_m2": 0.3,
              "elevation_gain": [1.0] * 9}
    m = forward.CameraModel.from_config(96, 72, {"hfov_deg": 90.0, "vfov_deg": 70.0}, leader, 1.3)
    fy = 36.0 / math.tan(math.radians(35.0))
    _near(m.fx, 48.0)
    z = math.sqrt(1.3 * 0.1 * 48.0 * fy / (0.02 * 96 * 72))
    cam, body = m.fix([96.0, 36.0], 0.02)
    _near(cam, [z, 0.0, z])
    _near(body, [z, z, 0.0])


def test_hand_tilted_camera_on_a_pitched_follower_looks_level() -> None:
    """Camera tilted up 10 deg, follower pitched 10 deg nose down: the centre ray is level, the
    front only shows, body position Z (cos 10, 0, -sin 10), level (Z, 0, 0) de-rotated."""
    m = forward.CameraModel.from_config(96, 72, {"hfov_deg": 37.0, "vfov_deg": 28.0, "mount_pitch_deg": 10.0},
                                        DEFAULT_LEADER)
    t = math.radians(10.0)
    level = forward.level_from_body(0.0, -t)
    fx = 48.0 / math.tan(math.radians(18.5))
    fy = 36.0 / math.tan(math.radians(14.0))
    z = math.sqrt(0.5 * 0.15 * 0.344 * fx * fy / (0.01 * 96 * 72))
    cam, body = m.fix([48.0, 36.0], 0.01, level)
    _near(cam, [0.0, 0.0, z])
    _near(body, [z * math.cos(t), 0.0, -z * math.sin(t)])
    _near(level @ body, [z, 0.0, 0.0])


def test_hand_pitched_follower_sees_the_top() -> None:
    """Follower pitched down 0.1 rad, leader straight ahead of its body (below its level plane,
    seen from above): a = a_f cos 0.1 + a_t sin 0.1."""
    m = forward.CameraModel.from_config(96, 72, {"hfov_deg": 37.0, "vfov_deg": 28.0}, DEFAULT_LEADER)
    level = forward.level_from_body(0.0, -0.1)
    a = 0.5 * 0.15 * 0.344 * math.cos(0.1) + 0.104 * math.sin(0.1)
    _near(m.shown_area_m2(np.array([0.0, 0.0, 1.0]), level), a)
    z = math.sqrt(a * m.fx * m.fy / (0.004 * 96 * 72))
    _near(m.range_m([48.0, 36.0], 0.004, level), z)


def test_hand_follower_pitched_up_sees_the_bottom() -> None:
    """Follower pitched up 0.1 rad, leader straight ahead of its body (above its level plane,
    seen from below): a = a_f cos 0.1 + a_b sin 0.1."""
    m = forward.CameraModel.from_config(96, 72, {"hfov_deg": 37.0, "vfov_deg": 28.0}, DEFAULT_LEADER)
    level = forward.level_from_body(0.0, 0.1)
    a = 0.5 * 0.15 * 0.344 * math.cos(0.1) + 0.115 * math.sin(0.1)
    _near(m.shown_area_m2(np.array([0.0, 0.0, 1.0]), level), a)


# -- the Python users go through forward.py ----------------------------------------------------

def test_camera_and_simulator_geometry_use_the_forward_model() -> None:
    from followerml import render
    from followersim import geometry

    for w, h, hf, vf in ((96, 72, 37.0, 28.0), (192, 144, 60.0, 45.0)):
        c = Camera(w, h, hf, vf)
        assert (c.fx, c.fy) == forward.focal_lengths(w, h, math.radians(hf), math.radians(vf))
        m = c.model(DEFAULT_LEADER)
        p = np.array([0.3, -0.2, 2.5])
        assert np.array_equal(c.project(p), m.project(p))
    for r, p, y in ((0.0, 0.0, 0.0), (0.0, 10.0, 0.0), (4.0, 20.0, -8.0)):
        assert np.array_equal(geometry.camera_from_body(r, p, y),
                              forward.mount_rotation(math.radians(r), math.radians(p), math.radians(y)).T)
    assert np.array_equal(geometry.BODY_TO_CAM, forward.BODY_FROM_CAMERA_FORWARD.T)
    assert np.array_equal(render.R_LEVEL, forward.CAMERA_FROM_BODY_FORWARD)
    # The de-rotation is the ZYX attitude with yaw zero, as the simulator's rotations have it.
    # The closed-form Euler matrix against the product of the elementary rotations.
    rxyz = forward.rot_z(-0.3) @ forward.rot_y(0.2) @ forward.rot_x(0.1)
    _near(forward.euler_zyx(0.1, 0.2, -0.3), rxyz)
    _near(forward.level_from_body(0.25, -0.4), forward.euler_zyx(0.25, -0.4, 0.0))
    _near(forward.mount_rotation(0.1, 0.2, -0.3), rxyz @ forward.BODY_FROM_CAMERA_FORWARD)


def test_the_defaults_are_the_binarys_config() -> None:
    import tomllib

    cfg = tomllib.loads((forward.REPO / "config" / "follower.toml").read_text())
    for k, v in forward.DEFAULT_CAMERA.items():
        assert cfg["camera"].get(k, v) == v, k
    assert {k: cfg["leader"][k] for k in forward.DEFAULT_LEADER} == forward.DEFAULT_LEADER
