"""The one forward model: camera projection, mount rotation, attitude de-rotation, and range
from blob area. The flight binary computes it in ``src/localise.rs`` (with ``mount_rotation`` in
``src/config.rs`` and the centroid in ``src/measure.rs``); this module is its only Python copy.
Every Python user (``followerml.camera.Camera``, the simulator's ``followersim.geometry``, the
renderer's ``R_LEVEL``, ``scripts/hardening/bench.py``) goes through it.
``tests/fixtures/forward_model_golden.json`` holds cases computed here, and both
``tests/forward_model.rs`` (the Rust functions) and ``scripts/tests/test_forward_model.py``
check them, together with hand-derived cases, to 1e-9 relative.

The model, in order (W x H the model-input image, pixels; angles from the config in degrees are
turned into radians as ``deg * (pi / 180)``, Rust's ``to_radians``):

1. **Pixels.** Pixel (i, j) covers [i, i+1) x [j, j+1), its centre is (i + 0.5, j + 0.5), and
   the blob centroid is the mass-weighted mean of its pixels' centres (src/measure.rs). The
   image's outer corners are (0, 0) and (W, H); the principal point is the image centre
   (W/2, H/2), on a pixel boundary for even sizes.
2. **Focal lengths**, pixels: fx = (W/2) / tan(hfov/2), fy = (H/2) / tan(vfov/2).
3. **Camera frame**: x right, y down, z forward along the optical axis, metres. A point
   (X, Y, Z) projects to u = W/2 + fx X/Z, v = H/2 + fy Y/Z.
4. **Mount** (camera -> body FRD, x forward, y right, z down):
   R_bc = R_z(yaw) R_y(pitch) R_x(roll) B, with B = [[0,0,1],[1,0,0],[0,1,0]] (a forward-looking
   camera: camera z = body forward, camera x = body right, camera y = body down) and the
   ``[camera] mount_*_deg`` angles; positive pitch tilts the camera up, positive yaw turns it
   right. camera <- body is R_bc^T.
5. **Level frame** (``link.attitude_derotation``, when the frame carries the follower's roll
   and pitch, rad): L = R_y(pitch) R_x(roll), p_level = L p_body (yaw kept: the frame the
   MAV_FRAME_BODY_NED setpoints are meant in). Attitude unknown: L = I, the body is taken as
   level.
6. **Bearing ray** through the centroid (cx, cy), camera frame, unit depth:
   q = ((cx - W/2)/fx, (cy - H/2)/fy, 1); in the level (or body) frame q_l = L R_bc q.
7. **Apparent area** along that ray, m^2 at unit depth: the leader as faces seen from behind,
   the side, above and below, normals along the level frame's forward, right and down axes:
   a(q) = g (a_f |q_l.x| + a_s |q_l.y| + a_v |q_l.z|), a_v = a_t when q_l.z > 0 (the ray
   points down: the leader below, seen from above) and a_b otherwise, a_f = width_m * height_m *
   silhouette_fill, a_s = side_area_m2, a_t = top_area_m2, a_b = bottom_area_m2 (``[leader]``),
   times the correction ``elevation_gain`` at e = q_l.z / |q_l.x| (given at e = -0.2, -0.15,
   ..., 0.2, linear between, the end values beyond), g the model's blob
   area gain (blob area / silhouette area; dividing the blob's pixels by g is the same as
   multiplying the faces by it, which is what Rust does).
8. **Range** (camera depth) from the blob's area fraction A = pixels / (W H):
   Z = sqrt(a(q) fx fy / (A W H)); no fix when A is not positive (or NaN). Forward direction
   (what the range inverts): a leader at p = Z q covers a(q) fx fy / Z^2 pixels.
9. **Position**: p_cam = Z q; p_body = R_bc p_cam + t, t = ``[camera] offset_body_m``; the
   tracking filter gets L p_body.

The rotations are built with the same arithmetic as nalgebra's (``Rotation3::from_euler_angles``
and the explicit matrices of ``level_from_body``), so Python and Rust agree to a few ulps.

``python -m followerml.forward golden`` rewrites the golden file (``--check`` compares
instead, exit 1 on a difference).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

# body <- camera for a forward-looking camera with zero mount angles (src/config.rs
# mount_rotation's B): camera z -> body x, camera x -> body y, camera y -> body z.
BODY_FROM_CAMERA_FORWARD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# camera <- body for that camera; also a level object's body -> camera seen from behind.
CAMERA_FROM_BODY_FORWARD = BODY_FROM_CAMERA_FORWARD.T.copy()

# The defaults of the flight binary's [camera] and [leader] sections (src/config.rs).
DEFAULT_CAMERA: dict[str, Any] = {"hfov_deg": 37.0, "vfov_deg": 28.0, "mount_roll_deg": 0.0,
                                  "mount_pitch_deg": 0.0, "mount_yaw_deg": 0.0,
                                  "offset_body_m": [0.0, 0.0, 0.0]}
DEFAULT_LEADER: dict[str, Any] = {"width_m": 0.50, "height_m": 0.15, "silhouette_fill": 0.344,
                                  "side_area_m2": 0.0088, "top_area_m2": 0.093, "bottom_area_m2": 0.115,
                                  "elevation_gain": [0.933, 1.089, 1.068, 1.033, 1.024, 0.865, 0.948, 1.008, 1.05]}
#: The elevations (q_d / |q_f| of the level-frame ray, down positive) of ``elevation_gain``.
ELEVATION_KNOTS = (-0.2, -0.15, -0.1, -0.05, 0.0, 0.05, 0.1, 0.15, 0.2)

REPO = Path(__file__).resolve().parents[2]
GOLDEN_PATH = REPO / "tests" / "fixtures" / "forward_model_golden.json"
GOLDEN_COMMAND = "PYTHONPATH=scripts .venv/bin/python -m followerml.forward golden"


def focal_lengths(width: float, height: float, hfov_rad: float, vfov_rad: float) -> tuple[float, float]:
    """(fx, fy) in pixels: (W/2) / tan(hfov/2), (H/2) / tan(vfov/2)."""
    return (width / 2.0) / math.tan(hfov_rad / 2.0), (height / 2.0) / math.tan(vfov_rad / 2.0)


def project(cam_m: np.ndarray, width: float, height: float, fx: float, fy: float) -> np.ndarray:
    """Camera-frame points [..., 3] -> pixel coordinates [..., 2]: (W/2 + fx X/Z, H/2 + fy Y/Z)."""
    p = np.asarray(cam_m, dtype=np.float64)
    z = p[..., 2]
    return np.stack([width / 2 + fx * p[..., 0] / z, height / 2 + fy * p[..., 1] / z], axis=-1)


def rot_x(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about x (right-handed)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_z(yaw) R_y(pitch) R_x(roll), with nalgebra's ``Rotation3::from_euler_angles`` terms."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    sy, cy = math.sin(yaw), math.cos(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def mount_rotation(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """body <- camera for the mount angles (rad): R_z(yaw) R_y(pitch) R_x(roll) B."""
    return euler_zyx(roll_rad, pitch_rad, yaw_rad) @ BODY_FROM_CAMERA_FORWARD


def level_from_body(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """level <- body for the follower's roll and pitch (rad): R_y(pitch) R_x(roll)."""
    return rot_y(pitch_rad) @ rot_x(roll_rad)


def elevation_gain_at(gain: Sequence[float], e: float) -> float:
    """``gain`` (at ELEVATION_KNOTS) at elevation ``e``: linear between the knots, the end
    values beyond them (NaN gives the first); the arithmetic of localise::elevation_gain_at."""
    first, step, last = ELEVATION_KNOTS[0], 0.05, len(ELEVATION_KNOTS) - 1
    x = (e - first) / step
    x = 0.0 if math.isnan(x) else min(max(x, 0.0), float(last))
    i = min(int(math.floor(x)), last - 1)
    frac = x - i
    return float(gain[i] + frac * (gain[i + 1] - gain[i]))


def elevation_gain(leader: Mapping[str, Any] | None = None) -> tuple[float, ...]:
    """The ``[leader]`` section's elevation_gain (missing: the binary's default)."""
    g = tuple(float(v) for v in {**DEFAULT_LEADER, **(leader or {})}["elevation_gain"])
    if len(g) != len(ELEVATION_KNOTS):
        raise ValueError(f"leader.elevation_gain must hold {len(ELEVATION_KNOTS)} values, got {len(g)}")
    return g


def face_areas_m2(leader: Mapping[str, float] | None = None) -> np.ndarray:
    """(a_f, a_s, a_t, a_b), m^2, of a ``[leader]`` section (missing keys: the binary's defaults)."""
    ld = {**DEFAULT_LEADER, **(leader or {})}
    return np.array([ld["width_m"] * ld["height_m"] * ld["silhouette_fill"], ld["side_area_m2"],
                     ld["top_area_m2"], ld["bottom_area_m2"]], dtype=np.float64)


@dataclass(frozen=True)
class CameraModel:
    """Python twin of ``localise::CameraModel``: intrinsics, mounting and the leader's faces
    (already times the blob area gain)."""

    width: int
    height: int
    fx: float
    fy: float
    body_from_camera: np.ndarray = field(default_factory=lambda: BODY_FROM_CAMERA_FORWARD.copy())
    offset_body_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    leader_faces_m2: np.ndarray = field(default_factory=face_areas_m2)
    elevation_gain: tuple[float, ...] = field(default_factory=elevation_gain)

    @classmethod
    def from_config(cls, width: int, height: int, camera: Mapping[str, Any] | None = None,
                    leader: Mapping[str, float] | None = None, blob_area_gain: float = 1.0) -> "CameraModel":
        """From the binary's ``[camera]`` and ``[leader]`` sections (dicts, as in
        config/follower.toml; missing keys take the binary's defaults) and a blob area gain."""
        c = {**DEFAULT_CAMERA, **(camera or {})}
        fx, fy = focal_lengths(width, height, math.radians(c["hfov_deg"]), math.radians(c["vfov_deg"]))
        r = mount_rotation(math.radians(c["mount_roll_deg"]), math.radians(c["mount_pitch_deg"]),
                           math.radians(c["mount_yaw_deg"]))
        return cls(width, height, fx, fy, r, np.asarray(c["offset_body_m"], dtype=np.float64),
                   face_areas_m2(leader), elevation_gain(leader)).with_blob_area_gain(blob_area_gain)

    def with_blob_area_gain(self, gain: float) -> "CameraModel":
        return replace(self, leader_faces_m2=self.leader_faces_m2 * gain)

    def ray(self, centroid_px: Sequence[float]) -> np.ndarray:
        """Camera-frame ray through a pixel position, z = 1."""
        return np.array([(centroid_px[0] - self.width / 2.0) / self.fx,
                         (centroid_px[1] - self.height / 2.0) / self.fy, 1.0])

    def level_ray(self, q: np.ndarray, level: np.ndarray | None = None) -> np.ndarray:
        """The camera-frame vector ``q`` in the level frame (the body frame when ``level`` is None)."""
        body = self.body_from_camera @ np.asarray(q, dtype=np.float64)
        return body if level is None else level @ body

    def shown_area_m2(self, q: np.ndarray, level: np.ndarray | None = None) -> float:
        """a(q), m^2 at unit depth, gain included, for the camera-frame ray ``q`` (z = 1)."""
        f, l = self.leader_faces_m2, self.level_ray(q, level)
        vertical = f[2] if l[2] > 0.0 else f[3]
        linear = f[0] * abs(l[0]) + f[1] * abs(l[1]) + vertical * abs(l[2])
        return float(linear * elevation_gain_at(self.elevation_gain, l[2] / max(abs(l[0]), 1e-9)))

    def leader_pixels(self, cam_m: np.ndarray, level: np.ndarray | None = None) -> float:
        """Pixels the leader covers at camera-frame position ``cam_m`` (the forward direction)."""
        p = np.asarray(cam_m, dtype=np.float64)
        return self.shown_area_m2(p / p[2], level) * self.fx * self.fy / (p[2] * p[2])

    def camera_point(self, centroid_px: Sequence[float], area_frac: float,
                     level: np.ndarray | None = None) -> np.ndarray | None:
        """Camera-frame leader position from centroid and area fraction; None if the area is
        not positive."""
        if math.isnan(area_frac) or area_frac <= 0.0:
            return None
        w, h = float(self.width), float(self.height)
        q = self.ray(centroid_px)
        z = math.sqrt(self.shown_area_m2(q, level) * self.fx * self.fy / (area_frac * w * h))
        return q * z

    def range_m(self, centroid_px: Sequence[float], area_frac: float, level: np.ndarray | None = None) -> float | None:
        p = self.camera_point(centroid_px, area_frac, level)
        return None if p is None else float(p[2])

    def to_body(self, cam_m: np.ndarray) -> np.ndarray:
        return self.body_from_camera @ np.asarray(cam_m, dtype=np.float64) + self.offset_body_m

    def fix(self, centroid_px: Sequence[float], area_frac: float,
            level: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """(camera frame, body FRD) positions, or None."""
        cam = self.camera_point(centroid_px, area_frac, level)
        return None if cam is None else (cam, self.to_body(cam))

    def project(self, cam_m: np.ndarray) -> np.ndarray:
        return project(cam_m, self.width, self.height, self.fx, self.fy)

    def project_body(self, body_m: np.ndarray) -> np.ndarray | None:
        cam = self.body_from_camera.T @ (np.asarray(body_m, dtype=np.float64) - self.offset_body_m)
        return self.project(cam) if cam[2] > 1e-6 else None


# -- the golden file ---------------------------------------------------------------------------

FRONT_ONLY = {"width_m": 0.50, "height_m": 0.15, "silhouette_fill": 0.344, "side_area_m2": 0.0, "top_area_m2": 0.0,
              "bottom_area_m2": 0.0, "elevation_gain": [1.0] * 9}
BOX = {"width_m": 0.40, "height_m": 0.20, "silhouette_fill": 1.0, "side_area_m2": 0.05, "top_area_m2": 0.16,
       "bottom_area_m2": 0.16, "elevation_gain": [1.0] * 9}


def _pixels(w: int, h: int) -> list[tuple[str, list[float]]]:
    return [("centre", [w / 2, h / 2]), ("corner_tl", [0.0, 0.0]), ("corner_tr", [float(w), 0.0]),
            ("corner_bl", [0.0, float(h)]), ("corner_br", [float(w), float(h)]),
            ("pixel_0_0", [0.5, 0.5]), ("pixel_last", [w - 0.5, h - 0.5]),
            ("off_axis", [0.625 * w + 0.25, 0.3 * h + 0.125])]


def golden_inputs() -> list[dict[str, Any]]:
    """The cases of the golden file: a fixed sweep over image size, field of view, pixel
    position, blob area, gain, mount, attitude and area model, and a few edge cases."""
    sizes = [(96, 72), (192, 144)]
    fovs = [(37.0, 28.0), (60.0, 45.0), (90.0, 70.0)]
    areas = [0.0015, 0.007, 0.03, 0.2, 0.00035]
    gains = [1.0, 0.6, 1.35, 0.8]
    mounts = [(0.0, 0.0, 0.0), (0.0, 10.0, 0.0), (0.0, -15.0, 0.0), (4.0, 20.0, -8.0)]
    attitudes = [None, (0.1, -0.2), (0.3, 0.3), (-0.3, 0.25), (0.0, -0.3), (0.22, 0.0)]
    leaders = [("default", DEFAULT_LEADER), ("front_only", FRONT_ONLY), ("box", BOX)]
    offsets = [[0.0, 0.0, 0.0], [0.1, -0.02, 0.05]]
    cases = []
    for i in range(36):
        w, h = sizes[i % 2]
        hf, vf = fovs[(i // 2) % 3]
        pname, px = _pixels(w, h)[i % 8]
        mr, mp, my = mounts[(i // 3) % 4]
        att = attitudes[i % 6 if i < 18 else (i * 5) % 6]
        lname, leader = leaders[(i // 4) % 3]
        cases.append({
            "name": f"{i:02d}_{w}x{h}_fov{hf:g}x{vf:g}_{pname}_mount{mr:g},{mp:g},{my:g}_{lname}"
                    f"_gain{gains[(i // 7) % 4]:g}" + ("_noatt" if att is None else f"_att{att[0]:g},{att[1]:g}"),
            "width": w, "height": h, "hfov_deg": hf, "vfov_deg": vf,
            "mount_roll_deg": mr, "mount_pitch_deg": mp, "mount_yaw_deg": my,
            "offset_body_m": offsets[(i // 5) % 2], "leader": dict(leader),
            "blob_area_gain": gains[(i // 7) % 4], "centroid_px": px, "area_frac": areas[i % 5],
            "attitude_rad": None if att is None else list(att)})
    base = {"width": 96, "height": 72, "hfov_deg": 37.0, "vfov_deg": 28.0, "mount_roll_deg": 0.0,
            "mount_pitch_deg": 0.0, "mount_yaw_deg": 0.0, "offset_body_m": [0.0, 0.0, 0.0],
            "leader": dict(DEFAULT_LEADER), "blob_area_gain": 1.0, "centroid_px": [48.0, 36.0],
            "area_frac": 0.01, "attitude_rad": None}
    cases += [
        {**base, "name": "36_centre_defaults_noatt"},
        {**base, "name": "37_centre_zero_attitude", "attitude_rad": [0.0, 0.0]},
        {**base, "name": "38_level_optical_axis_mount10_pitch-10", "mount_pitch_deg": 10.0,
         "attitude_rad": [0.0, -math.radians(10.0)]},
        {**base, "name": "39_192x144_centre_gain0.6", "width": 192, "height": 144, "blob_area_gain": 0.6},
        {**base, "name": "40_zero_area_no_fix", "area_frac": 0.0},
        {**base, "name": "41_negative_area_no_fix", "area_frac": -0.01, "attitude_rad": [0.1, 0.1]},
    ]
    return cases


def _model_of(case: Mapping[str, Any]) -> CameraModel:
    cam = {k: case[k] for k in DEFAULT_CAMERA}
    return CameraModel.from_config(case["width"], case["height"], cam, case["leader"], case["blob_area_gain"])


def _level_of(case: Mapping[str, Any]) -> np.ndarray | None:
    att = case["attitude_rad"]
    return None if att is None else level_from_body(att[0], att[1])


def evaluate_case(case: Mapping[str, Any]) -> dict[str, Any]:
    """The expected outputs of one case (plain floats and lists, for JSON)."""
    m = _model_of(case)
    level = _level_of(case)
    q = m.ray(case["centroid_px"])
    lr = m.level_ray(q, level)
    out: dict[str, Any] = {
        "fx": m.fx, "fy": m.fy,
        "body_from_camera": m.body_from_camera.tolist(),
        "level_from_body": None if level is None else level.tolist(),
        "leader_faces_m2": m.leader_faces_m2.tolist(),
        "elevation_gain_at_ray": elevation_gain_at(m.elevation_gain, float(lr[2] / max(abs(lr[0]), 1e-9))),
        "ray_cam": q.tolist(),
        "ray_level": lr.tolist(),
        "shown_area_m2": m.shown_area_m2(q, level),
    }
    fix = m.fix(case["centroid_px"], case["area_frac"], level)
    if fix is None:
        out.update(range_m=None, cam_m=None, body_m=None, pixels=None)
    else:
        cam, body = fix
        out.update(range_m=float(cam[2]), cam_m=cam.tolist(), body_m=body.tolist(),
                   pixels=m.leader_pixels(cam, level))
    return out


def golden() -> dict[str, Any]:
    cases = []
    for c in golden_inputs():
        name = c["name"]
        inputs = {k: v for k, v in c.items() if k != "name"}
        cases.append({"name": name, "inputs": inputs, "expected": evaluate_case(c)})
    return {
        "about": ("Formula-level golden cases of the forward model (camera projection, mount "
                  "rotation, attitude de-rotation, range from blob area) shared by "
                  "src/localise.rs and scripts/followerml/forward.py. Generated by "
                  f"`{GOLDEN_COMMAND}` from the case list in forward.golden_inputs(); floats are "
                  "Python repr (round-trip exact). Angles: *_deg in degrees as in "
                  "config/follower.toml, attitude_rad = [roll, pitch] in rad or null (unknown). "
                  "area_frac = blob pixels / (W H). Outputs: fx, fy (px); body_from_camera, "
                  "level_from_body (row-major); leader_faces_m2 = gain * (a_f, a_s, a_t, a_b); elevation_gain_at_ray = the elevation gain along ray_level; "
                  "ray_cam = q; ray_level = L R_bc q; shown_area_m2 = a(q) with the gain; "
                  "range_m = Z; cam_m = Z q; body_m = R_bc cam_m + offset; pixels = the pixels "
                  "the leader at cam_m covers (= area_frac W H). Checked by tests/forward_model.rs "
                  "and scripts/tests/test_forward_model.py at 1e-9 relative."),
        "generator": GOLDEN_COMMAND,
        "tolerance_rel": 1e-9,
        "cases": cases,
    }


def golden_text() -> str:
    """The golden file's text: one line for the inputs of a case and one for its outputs."""
    g = golden()
    head = {k: v for k, v in g.items() if k != "cases"}
    lines = ["{"] + [f" {json.dumps(k)}: {json.dumps(v)}," for k, v in head.items()] + [' "cases": [']
    for i, c in enumerate(g["cases"]):
        lines += [f'  {{"name": {json.dumps(c["name"])},', f'   "inputs": {json.dumps(c["inputs"])},',
                  f'   "expected": {json.dumps(c["expected"])}}}' + ("," if i + 1 < len(g["cases"]) else "")]
    text = "\n".join(lines + [" ]", "}"]) + "\n"
    assert json.loads(text) == g
    return text


def main(argv: Iterable[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m followerml.forward", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("golden", help=f"write {GOLDEN_PATH.relative_to(REPO)}")
    g.add_argument("--out", default=str(GOLDEN_PATH))
    g.add_argument("--check", action="store_true", help="compare with the file instead of writing it")
    args = ap.parse_args(list(argv) if argv is not None else None)
    text = golden_text()
    out = Path(args.out)
    if args.check:
        same = out.exists() and out.read_text() == text
        print(f"{out}: {'up to date' if same else 'differs from the generator'}")
        return 0 if same else 1
    out.write_text(text)
    print(f"wrote {out} ({len(golden()['cases'])} cases)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
