"""Procedural quadcopter renderer: the project's own airframe, with an exact mask.

A 50 x 50 x 15 cm X-frame (body, four arms, motors, propeller discs, landing gear) built from
convex parts (boxes and 16-sided prisms). The silhouette of a convex solid in front of a pinhole
camera is the convex hull of its projected vertices, so each part is drawn as one filled convex
polygon, far parts first (painter's order). Drawing happens on a supersampled grid and is
area-averaged down, which gives both an antialiased image and a coverage mask that converges to
the exact projected silhouette. Nothing here comes from the authors' footage: all committed
fixtures use this renderer.

Body frame: x forward, y right, z down (FRD), origin at the centre of the airframe's bounding box.
Level pose seen from behind (roll = pitch = yaw = 0): body x -> camera z, body y -> camera x,
body z -> camera y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from . import forward
from .camera import HEIGHT_M, WIDTH_M, Camera


# Body-to-camera rotation at level pose seen from behind (the forward-looking camera's camera <-
# body of the forward model).
R_LEVEL = forward.CAMERA_FROM_BODY_FORWARD


# The exact-segmentation look (followersim.ideal, followerml.rangefit --ideal): a uniformly dark
# leader with opaque discs over flat gray, so a threshold halfway between finds its silhouette.
EXACT_LOOK_LEADER_GRAY = 0.1
EXACT_LOOK_BACKGROUND_GRAY = 0.5


@dataclass(frozen=True)
class Airframe:
    """Geometry and appearance. Defaults: a 450-class X-frame, 0.50 m wide, 0.15 m tall."""

    arm_length: float = 0.225  # centre to motor axis, metres
    prop_radius: float = 0.091
    body_size: tuple[float, float, float] = (0.14, 0.10, 0.04)  # x, y, z extents
    arm_width: float = 0.025
    motor_radius: float = 0.016
    motor_height: float = 0.03
    gear_height: float = 0.065  # from body bottom to skid bottom
    height: float = HEIGHT_M  # total (prop top to skid bottom)
    # Gray levels in [0, 1] (the network sees monochrome frames).
    body_gray: float = 0.18
    arm_gray: float = 0.75
    motor_gray: float = 0.10
    prop_gray: float = 0.08
    gear_gray: float = 0.35
    # Propeller disc opacity: 1 = sharp still blades seen as a solid disc, ~0.3 = spinning blur.
    prop_opacity: float = 0.45
    # Discs at or above this opacity count as part of the mask.
    prop_mask_min_opacity: float = 0.3

    @property
    def width(self) -> float:
        return 2 * (self.arm_length / math.sqrt(2) + self.prop_radius)


@dataclass(frozen=True)
class Pose:
    """Leader pose in the camera frame: bbox-centre position (m) and roll/pitch/yaw (rad)."""

    position: tuple[float, float, float] = (0.0, 0.0, 2.0)
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0


@dataclass
class Part:
    verts: np.ndarray  # [K, 3] body-frame vertices of a convex solid
    gray: float
    opacity: float = 1.0
    in_mask: bool = True
    name: str = ""


def _box(c: tuple[float, float, float], size: tuple[float, float, float],
         yaw: float = 0.0) -> np.ndarray:
    sx, sy, sz = (s / 2 for s in size)
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    cy, sy_ = math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy, -sy_, 0], [sy_, cy, 0], [0, 0, 1]])
    return v @ rz.T + np.asarray(c)


def _prism(c: tuple[float, float, float], radius: float, height: float, n: int = 16) -> np.ndarray:
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)], axis=1)
    top = ring + np.array([0, 0, -height / 2])
    bot = ring + np.array([0, 0, height / 2])
    return np.concatenate([top, bot]) + np.asarray(c)


def build_parts(af: Airframe) -> list[Part]:
    """The airframe as convex parts in the body frame (z down, bbox centred on the origin)."""
    top = -af.height / 2  # prop top
    bottom = af.height / 2  # skid bottom
    prop_t = 0.006
    z_prop = top + prop_t / 2
    z_motor_top = top + prop_t
    z_motor = z_motor_top + af.motor_height / 2
    z_arm = z_motor_top + af.motor_height - 0.01
    bx, by, bz = af.body_size
    body_bottom = bottom - af.gear_height
    z_body = body_bottom - bz / 2
    parts: list[Part] = [Part(_box((0, 0, z_body), (bx, by, bz)), af.body_gray, name="body")]
    d = af.arm_length / math.sqrt(2)
    for k, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, -1), (-1, 1))):
        ang = math.atan2(sy, sx)
        mid = (sx * d / 2, sy * d / 2, z_arm)
        parts.append(Part(_box(mid, (af.arm_length, af.arm_width, 0.02), yaw=ang),
                          af.arm_gray, name=f"arm{k}"))
        parts.append(Part(_prism((sx * d, sy * d, z_motor), af.motor_radius, af.motor_height),
                          af.motor_gray, name=f"motor{k}"))
        parts.append(Part(_prism((sx * d, sy * d, z_prop), af.prop_radius, prop_t, n=24),
                          af.prop_gray, opacity=af.prop_opacity,
                          in_mask=af.prop_opacity >= af.prop_mask_min_opacity, name=f"prop{k}"))
    skid_y = by / 2 + 0.03
    skid_len = bx + 0.08
    skid_t = 0.012
    leg_len = af.gear_height - skid_t
    for sy in (1, -1):
        parts.append(Part(_box((0, sy * skid_y, bottom - skid_t / 2), (skid_len, skid_t, skid_t)),
                          af.gear_gray, name="skid"))
        for sx in (1, -1):
            parts.append(Part(
                _box((sx * bx * 0.35, sy * (by / 2 + 0.015), body_bottom + leg_len / 2),
                     (0.01, 0.035, leg_len)), af.gear_gray, name="leg"))
    return parts


def rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body-to-level rotation, ZYX (yaw, then pitch, then roll) convention."""
    return forward.euler_zyx(roll, pitch, yaw)


def to_camera(verts: np.ndarray, pose: Pose) -> np.ndarray:
    r = R_LEVEL @ rotation(pose.roll, pose.pitch, pose.yaw)
    return verts @ r.T + np.asarray(pose.position)


@dataclass
class Rendered:
    gray: np.ndarray  # float32 [H, W] premultiplied colour (gray level times coverage)
    alpha: np.ndarray  # float32 [H, W] total opacity coverage in [0, 1]
    mask: np.ndarray  # float32 [H, W] coverage of mask parts in [0, 1]

    def over(self, background: np.ndarray) -> np.ndarray:
        """Composite over a float background in [0, 1] of the same size."""
        return background * (1.0 - self.alpha) + self.gray


NEAR_Z = 0.05


def inset_convex(hull: np.ndarray, d: float) -> np.ndarray | None:
    """Move every edge of a convex polygon [K, 2] inward by ``d`` pixels; None if it vanishes.

    cv2.fillConvexPoly also fills the pixels its edges pass through, so a filled polygon is
    about one pixel wider and taller than the centre-inside rule gives (a 10 x 10 px square
    fills 11 x 11); insetting by half a pixel first removes that bias (added for the simulator,
    which needs the airframe at its physical size: see ``render(..., edge_inset_px=)``).
    The inset polygon is the intersection of the shifted edge half-planes: edges that shrink
    to nothing are dropped until every remaining edge keeps its direction.
    """
    p = hull.reshape(-1, 2).astype(np.float64)
    if len(p) < 3:
        return None
    area2 = float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
    if area2 == 0:
        return None
    if area2 < 0:
        p = p[::-1]
    e = np.roll(p, -1, axis=0) - p  # edge i: p[i] -> p[i+1], counter-clockwise
    ln = np.linalg.norm(e, axis=1)
    keep = ln > 1e-9
    p, e, ln = p[keep], e[keep], ln[keep]
    u = e / ln[:, None]  # edge directions
    n = np.stack([-u[:, 1], u[:, 0]], axis=1)  # inward normals
    c = np.sum(n * p, axis=1) + d  # shifted lines: n . x = c
    while len(n) >= 3:
        # Vertex i: where line i-1 meets line i.
        n0, c0 = np.roll(n, 1, axis=0), np.roll(c, 1)
        det = n0[:, 0] * n[:, 1] - n0[:, 1] * n[:, 0]
        if np.any(np.abs(det) < 1e-12):
            return None
        q = np.stack([(c0 * n[:, 1] - c * n0[:, 1]) / det, (n0[:, 0] * c - n[:, 0] * c0) / det], axis=1)
        # Edge i runs from vertex i to vertex i+1; it vanished if that runs backwards.
        along = np.sum((np.roll(q, -1, axis=0) - q) * u, axis=1)
        bad = along <= 1e-9
        if not bad.any():
            return q.astype(np.float32)
        k = int(np.argmin(along))
        n, c, u = np.delete(n, k, axis=0), np.delete(c, k), np.delete(u, k, axis=0)
    return None


def render(pose: Pose, cam: Camera, af: Airframe | None = None, supersample: int = 4,
           parts: list[Part] | None = None, edge_inset_px: float = 0.0) -> Rendered:
    """Render the airframe at ``pose`` into an image of ``cam``'s size.

    Parts that reach behind the near plane are skipped (the leader is never that close).
    ``edge_inset_px`` (default 0: unchanged) insets each part's outline by that many
    supersampled pixels before filling; 0.5 cancels cv2's inclusive edges (see
    :func:`inset_convex`), so the coverage matches the physical silhouette.
    """
    af = af or Airframe()
    parts = parts if parts is not None else build_parts(af)
    ss = supersample
    W, H = cam.width * ss, cam.height * ss
    hi = cam.scaled(W, H)
    col = np.zeros((H, W), np.float32)
    alp = np.zeros((H, W), np.float32)
    msk = np.zeros((H, W), np.float32)
    cams = [to_camera(p.verts, pose) for p in parts]
    order = sorted(range(len(parts)), key=lambda i: -float(cams[i][:, 2].mean()))
    tmp = np.zeros((H, W), np.uint8)
    SHIFT = 4  # fixed-point subpixel vertices for cv2
    for i in order:
        pc = cams[i]
        if pc[:, 2].min() < NEAR_Z:
            continue
        uv = hi.project(pc)
        hull = cv2.convexHull(uv.astype(np.float32))
        if edge_inset_px > 0:
            hull = inset_convex(hull, edge_inset_px)
            if hull is None:
                continue
        x0, y0 = np.floor(hull.reshape(-1, 2).min(0)).astype(int)
        x1, y1 = np.ceil(hull.reshape(-1, 2).max(0)).astype(int) + 1
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, W), min(y1, H)
        if x0 >= x1 or y0 >= y1:
            continue
        roi = tmp[y0:y1, x0:x1]
        roi[:] = 0
        # cv2 fills pixel (i, j) when its centre (i + 0.5, j + 0.5) is inside: shift by -0.5.
        pts = np.round((hull.reshape(-1, 2) - np.array([x0 + 0.5, y0 + 0.5])) * (1 << SHIFT))
        cv2.fillConvexPoly(roi, pts.astype(np.int32), 1, lineType=cv2.LINE_8, shift=SHIFT)
        m = roi.astype(np.float32) * parts[i].opacity
        a = alp[y0:y1, x0:x1]
        c = col[y0:y1, x0:x1]
        c *= 1.0 - m
        c += m * parts[i].gray
        a *= 1.0 - m
        a += m
        if parts[i].in_mask:
            mk = msk[y0:y1, x0:x1]
            np.maximum(mk, roi, out=mk)
    if ss > 1:
        size = (cam.width, cam.height)
        col = cv2.resize(col, size, interpolation=cv2.INTER_AREA)
        alp = cv2.resize(alp, size, interpolation=cv2.INTER_AREA)
        msk = cv2.resize(msk, size, interpolation=cv2.INTER_AREA)
    return Rendered(col, alp, msk)


def projected_vertices(pose: Pose, cam: Camera, af: Airframe | None = None,
                       mask_only: bool = True) -> np.ndarray:
    """All projected vertices of the (mask) parts, pixel coordinates [K, 2]."""
    af = af or Airframe()
    parts = [p for p in build_parts(af) if p.in_mask or not mask_only]
    return np.concatenate([cam.project(to_camera(p.verts, pose)) for p in parts])


def silhouette_fill(af: Airframe | None = None, yaw_deg: float = 10.0, n: int = 9,
                    z: float = 3.0) -> float:
    """Mean silhouette area of the level airframe seen from behind, over yaw in +-yaw_deg,
    divided by the 0.50 x 0.15 m box (contract's silhouette_fill). The mask parts count."""
    af = af or Airframe()
    cam = Camera(960, 720)
    parts = build_parts(af)
    areas = []
    for yaw in np.linspace(-yaw_deg, yaw_deg, n):
        r = render(Pose((0.0, 0.0, z), yaw=math.radians(yaw)), cam, af, supersample=2,
                   parts=parts)
        px = float(r.mask.sum())
        areas.append(px * (z / cam.fx) * (z / cam.fy))
    return float(np.mean(areas) / (WIDTH_M * HEIGHT_M))


def _apparent_areas(af: Airframe, parts, zs, qs, yaws) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q_x, q_y) of each view, its exact silhouette's area (m^2 at unit depth, from the
    pixels at 96 x 72) and its depth, over the grid zs x qs x qs x yaws; drawn as the simulator
    and the fixtures draw it (320 x 240, edge inset 0.5, area-averaged to 96 x 72)."""
    cam, small = Camera(320, 240), Camera(96, 72)
    q, area, depth = [], [], []
    for z in zs:
        for qx in qs:
            for qy in qs:
                for yaw in yaws:
                    r = render(Pose((qx * z, qy * z, z), yaw=yaw), cam, af, supersample=2, parts=parts,
                               edge_inset_px=0.5)
                    px = float(cv2.resize(r.mask.astype(np.float32), (small.width, small.height),
                                          interpolation=cv2.INTER_AREA).sum())
                    q.append((qx, qy))
                    area.append(px * z * z / (small.fx * small.fy))
                    depth.append(z)
    return np.array(q), np.array(area), np.array(depth)


#: The elevations of leader.elevation_gain (forward.py and src/localise.rs).
ELEVATION_KNOTS = np.array(forward.ELEVATION_KNOTS)


def apparent_area_model(af: Airframe | None = None) -> dict:
    """The model of the level airframe's apparent area that range from area uses
    (src/localise.rs), in m^2 at unit depth for a leader on the camera ray q = (X/Z, Y/Z, 1)
    (y down: q_y > 0 is a leader below the camera, seen from above):

        area(q) = (front + side |q_x| + top max(q_y, 0) + bottom max(-q_y, 0)) k(q_y)

    The linear part by least squares over the views a follower has of it: 1.5-4 m away, |q_x|,
    |q_y| up to 0.2 (the nine elevations of the knots), yaw -0.1, 0, 0.1 rad. A convex box
    would give its side and top areas; a quadcopter's parts overlap in projection, so the fit
    gives less than the areas seen at 90 degrees (side 0.025, top 0.134 m^2 for the default
    airframe). Top and bottom apart, and then k, the elevation gain (what the binary's
    leader.elevation_gain holds: the median of true over linear at each knot), because the area
    is neither symmetric nor linear in elevation: from below the arms, motors and landing gear
    show beside the discs, and seen from just above the discs hide behind the arms' plane.

    Returns front_m2, side_m2, top_m2, bottom_m2, fill (front over the 0.50 x 0.15 m box),
    elevation_gain, the median relative residuals of the linear and the corrected model on the
    fit's views, and ``held_out``: on views the fit never saw (1.75, 2.5 and 3.5 m, q between
    the fit's grid points, yaw -0.05 and 0.05), range from the exact silhouette over the true
    range (sqrt of predicted over true area), median below, on and above the axis, for one
    symmetric linear term (the model before top and bottom came apart), the linear model and
    the corrected one, with each one's median |ratio - 1|."""
    af = af or Airframe()
    parts = build_parts(af)
    q, b, _ = _apparent_areas(af, parts, (1.5, 2.0, 3.0, 4.0), ELEVATION_KNOTS, (-0.1, 0.0, 0.1))

    def rows(q: np.ndarray) -> np.ndarray:
        return np.c_[np.ones(len(q)), np.abs(q[:, 0]), np.maximum(q[:, 1], 0.0), np.maximum(-q[:, 1], 0.0)]

    def sym_rows(q: np.ndarray) -> np.ndarray:
        return np.c_[np.ones(len(q)), np.abs(q[:, 0]), np.abs(q[:, 1])]

    coef = np.linalg.lstsq(rows(q), b, rcond=None)[0]
    sym_coef = np.linalg.lstsq(sym_rows(q), b, rcond=None)[0]
    linear = rows(q) @ coef
    gain = [float(np.median((b / linear)[np.abs(q[:, 1] - k) < 1e-9])) for k in ELEVATION_KNOTS]
    corrected = linear * np.interp(q[:, 1], ELEVATION_KNOTS, gain)

    hq, hb, _ = _apparent_areas(af, parts, (1.75, 2.5, 3.5), np.linspace(-0.175, 0.175, 8), (-0.05, 0.05))
    forms = {"symmetric_linear": sym_rows(hq) @ sym_coef, "linear": rows(hq) @ coef}
    forms["corrected"] = forms["linear"] * np.interp(hq[:, 1], ELEVATION_KNOTS, gain)
    sides = {"below_axis_seen_from_above": hq[:, 1] > 0.0, "above_axis_seen_from_below": hq[:, 1] < 0.0}
    held_out = {}
    for form, pred in forms.items():
        ratio = np.sqrt(pred / hb)
        held_out[form] = {**{side: float(np.median(ratio[m])) for side, m in sides.items()},
                          "median_abs_dev": float(np.median(np.abs(ratio - 1.0)))}
    return {"front_m2": float(coef[0]), "side_m2": float(coef[1]), "top_m2": float(coef[2]),
            "bottom_m2": float(coef[3]), "fill": float(coef[0] / (WIDTH_M * HEIGHT_M)),
            "elevation_gain": gain,
            "median_rel_residual_linear": float(np.median(np.abs(linear - b) / b)),
            "median_rel_residual": float(np.median(np.abs(corrected - b) / b)),
            "held_out": {"views": int(len(hb)), "range_ratio": held_out}}


def side_and_top_areas(af: Airframe | None = None, z: float = 6.0) -> tuple[float, float]:
    """Projected areas of the level airframe seen from the side (yaw 90 deg) and from above
    (pitch 90 deg), m^2: what a box's side and top would contribute to apparent_area_model.
    Seen from far (z = 6 m) so that perspective does not enlarge the near parts."""
    af = af or Airframe()
    cam = Camera(960, 720)
    parts = build_parts(af)
    out = []
    for pose in (Pose((0.0, 0.0, z), yaw=math.pi / 2), Pose((0.0, 0.0, z), pitch=math.pi / 2)):
        r = render(pose, cam, af, supersample=2, parts=parts)
        out.append(float(r.mask.sum()) * (z / cam.fx) * (z / cam.fy))
    return out[0], out[1]


def random_airframe(rng: np.random.Generator) -> Airframe:
    """A varied airframe for training (the default geometry with jittered size and shades)."""
    base = Airframe()
    return replace(
        base,
        arm_length=float(rng.uniform(0.20, 0.25)),
        prop_radius=float(rng.uniform(0.08, 0.10)),
        body_gray=float(rng.uniform(0.05, 0.6)),
        arm_gray=float(rng.uniform(0.05, 0.95)),
        motor_gray=float(rng.uniform(0.02, 0.4)),
        prop_gray=float(rng.uniform(0.02, 0.9)),
        gear_gray=float(rng.uniform(0.05, 0.95)),
        prop_opacity=float(rng.uniform(0.3, 0.9)),
    )
