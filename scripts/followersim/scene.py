"""The follower's camera: what it sees, frame by frame, at the configured size and field of view.

Each frame is composed at a working resolution (320 x 240 for the 96 x 72 model, like the
training pipeline) and then area-averaged down to the camera size, with sensor noise added last:

1. **Background**: the authors' laboratory video (``lab_video``; frames played forward and
   backward) when ``../shared/data/`` is present, or a real photograph (one of those that ship
   with scikit-image, as in training) hung on a wall ``distance_m`` ahead, seen through the
   follower's true camera pose with a homography, so it moves with the follower (``photo``);
   ``flat`` is a uniform gray; ``indoor`` hangs a procedural room (``followerml.backgrounds
   .indoor_scene``) on that wall instead, drawn from a seed stream training never uses (the
   training banks draw theirs from ``[bank seed, sample]``, the simulator from
   ``[scenario seed, INDOOR_STREAM]``), so the table measures a model on scenes it never saw.
   ``auto`` picks the video when present, else a photograph.
2. **Clutter behind the leader**: ground robots (a kind training saw), and kinds training never
   saw: flapping birds, bouncing balls, swaying cables.
3. **The leader** at its true pose relative to the camera (position and full attitude), either
   by the project's procedural renderer (``followerml.render``, exact mask) or from the real
   quadcopter cut-outs of the authors' greenscreen video (``followerml.keying``), scaled so the
   cut-out's bounding box is 0.50 m wide at the true range, centred on the true position and
   rolled with the leader. The cut-outs play in video order, so the airframe's look changes
   smoothly, as a real one would.
4. **Clutter in front**: passing hands and one-frame bright/dark blobs (training kinds).
5. **Photometry**: lighting flicker (never seen in training), global gain/offset, sensor noise.

Nothing here is written into the repository except by ``record`` (procedural leader only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from followerml import backgrounds as fml_backgrounds
from followerml import clutter as fml_clutter
from followerml import paths as fml_paths
from followerml import render as fml_render
from followerml.camera import HEIGHT_M, WIDTH_M, Camera

from .geometry import camera_from_body, matrix_to_euler
from .scenario import Scenario

BASE_W, BASE_H = 320, 240  # clutter and cut-out coordinates are in these units


def data_present() -> bool:
    return fml_paths.have_data(fml_paths.GREENSCREEN_NAME, fml_paths.BACKGROUND_NAME)


INDOOR_STREAM = 90_001  # second key of the simulator's indoor-scene seed (no bank uses it)


def resolve_airframe(kind: str) -> str:
    if kind == "auto":
        return "greenscreen" if data_present() else "procedural"
    return kind


def resolve_background(kind: str) -> str:
    if kind == "auto":
        return "lab_video" if fml_paths.have_data(fml_paths.BACKGROUND_NAME) else "photo"
    return kind


def work_size(width: int, height: int) -> tuple[int, int]:
    """Working resolution: 320 x 240 for cameras up to that size (as training), else 2x."""
    if width <= BASE_W and height <= BASE_H and width * BASE_H == height * BASE_W:
        return BASE_W, BASE_H
    return 2 * width, 2 * height


@dataclass
class View:
    """The camera's pose: world-to-camera rotation and optical centre (world NED)."""

    r_cw: np.ndarray
    centre: np.ndarray

    def to_camera(self, p_world: np.ndarray) -> np.ndarray:
        return self.r_cw @ (np.asarray(p_world, float) - self.centre)


# -- backgrounds -------------------------------------------------------------------------------

class PhotoWall:
    """A photograph on a vertical wall facing the follower, seen through the true camera pose."""

    def __init__(self, photo: np.ndarray, wall_x: float, centre_yz: tuple[float, float],
                 width_m: float, cam: Camera) -> None:
        self.photo = photo
        ph, pw = photo.shape
        s = width_m / pw
        e0, d0 = centre_yz
        # Photo pixel (pu, pv, 1) -> world point on the wall.
        self.a = np.array([[0.0, 0.0, wall_x], [s, 0.0, e0 - s * pw / 2], [0.0, s, d0 - s * ph / 2]])
        self.k = np.array([[cam.fx, 0.0, cam.width / 2], [0.0, cam.fy, cam.height / 2], [0.0, 0.0, 1.0]])
        self.size = (cam.width, cam.height)

    def __call__(self, k: int, view: View) -> np.ndarray:
        m = self.a.copy()
        m[:, 2] -= view.centre
        h = self.k @ view.r_cw @ m
        # cv2's pixel centres are at integers, the contract's at +0.5: shift in and out.
        sh_in = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
        sh_out = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
        h = sh_out @ h @ sh_in
        img = cv2.warpPerspective(self.photo, h, self.size, flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REFLECT)
        return img.astype(np.float32) / 255.0


class LabVideo:
    """The authors' laboratory video, played forward then backward (it has its own motion)."""

    def __init__(self, frames: np.ndarray, start: int, size: tuple[int, int]) -> None:
        self.frames = frames
        self.start = start
        self.size = size

    def __call__(self, k: int, view: View) -> np.ndarray:
        n = len(self.frames)
        i = (self.start + k) % (2 * n - 2)
        i = i if i < n else 2 * n - 2 - i
        f = self.frames[i]
        if (f.shape[1], f.shape[0]) != self.size:
            f = cv2.resize(f, self.size, interpolation=cv2.INTER_LINEAR)
        return f.astype(np.float32) / 255.0


class Flat:
    def __init__(self, gray: float, size: tuple[int, int]) -> None:
        self.img = np.full((size[1], size[0]), gray, np.float32)

    def __call__(self, k: int, view: View) -> np.ndarray:
        return self.img.copy()


# -- clutter -----------------------------------------------------------------------------------

@dataclass
class Sprite:
    """One clutter item alive over frames [k0, k1), drawn at working resolution."""

    k0: int
    k1: int
    front: bool
    kind: str

    def draw(self, img: np.ndarray, k: int, s: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError


@dataclass
class RobotSprite(Sprite):
    robot: fml_clutter.Robot = None  # type: ignore[assignment]
    span: float = BASE_W + 200

    def draw(self, img: np.ndarray, k: int, s: float) -> None:
        r = self.robot
        x = (r.x + r.vx * (k - self.k0) + 100) % self.span - 100
        fml_clutter.Robot(x * s, r.y * s, 0, 0, r.size * s, r.gray, r.wheel_gray).draw(img, 0)


@dataclass
class HandSprite(Sprite):
    hand: fml_clutter.Hand = None  # type: ignore[assignment]

    def draw(self, img: np.ndarray, k: int, s: float) -> None:
        h = self.hand
        d = k - self.k0
        fml_clutter.Hand((h.x + h.vx * d) * s, (h.y + h.vy * d) * s, 0, 0, h.size * s, h.angle,
                         h.gray).draw(img, 0)


@dataclass
class BlobSprite(Sprite):
    blob: fml_clutter.Blob = None  # type: ignore[assignment]

    def draw(self, img: np.ndarray, k: int, s: float) -> None:
        b = self.blob
        fml_clutter.Blob(b.x * s, b.y * s, b.rx * s, b.ry * s, b.angle, b.gray, 0).draw(img, 0)


def _blend(img: np.ndarray, layer: np.ndarray, gray: float | np.ndarray, blur: float) -> None:
    a = layer.astype(np.float32)
    if blur > 0:
        a = cv2.GaussianBlur(a, (0, 0), blur)
    img *= 1.0 - a
    img += a * gray


@dataclass
class BirdSprite(Sprite):
    """A flapping dark chevron crossing the view (never seen in training)."""

    x: float = 0.0
    y: float = 0.0
    vx: float = 0.0
    size: float = 10.0
    flap_hz: float = 4.0
    fps: float = 30.0
    gray: float = 0.1

    def draw(self, img: np.ndarray, k: int, s: float) -> None:
        d = k - self.k0
        t = d / self.fps
        x = (self.x + self.vx * d) * s
        y = (self.y + 6 * math.sin(2 * math.pi * 0.5 * t)) * s
        w = self.size * s
        lift = math.sin(2 * math.pi * self.flap_hz * t) * 0.6 * w
        pts = np.array([[x - w, y - lift], [x, y], [x + w, y - lift]], np.int32)
        layer = np.zeros(img.shape, np.float32)
        cv2.polylines(layer, [pts], False, 1.0, max(1, int(round(0.25 * w))))
        _blend(img, layer, self.gray, 0.6 * s)


@dataclass
class BallSprite(Sprite):
    """A shaded ball bouncing on the floor (never seen in training)."""

    x: float = 0.0
    vx: float = 0.0
    radius: float = 10.0
    floor: float = 220.0
    height: float = 80.0
    period_s: float = 1.2
    fps: float = 30.0
    gray: float = 0.8

    def draw(self, img: np.ndarray, k: int, s: float) -> None:
        d = k - self.k0
        t = (d / self.fps) % self.period_s
        u = 2 * t / self.period_s - 1  # -1..1 over one bounce
        y = self.floor - self.radius - self.height * (1 - u * u)
        x = (self.x + self.vx * d) % (BASE_W + 40) - 20
        r = self.radius * s
        hh, ww = img.shape
        yy, xx = np.ogrid[:hh, :ww]
        dx, dy = (xx + 0.5 - x * s) / r, (yy + 0.5 - y * s) / r
        inside = (dx * dx + dy * dy) <= 1.0
        if not inside.any():
            return
        shade = np.clip(self.gray * (1.1 - 0.5 * (dx + 0.3) ** 2 - 0.5 * (dy + 0.3) ** 2), 0, 1)
        _blend(img, inside, shade.astype(np.float32), 0.5 * s)


@dataclass
class CableSprite(Sprite):
    """A thin cable hanging from the top edge, swaying like a pendulum (never seen)."""

    x: float = 0.0
    length: float = 150.0
    swing: float = 0.3  # radians
    period_s: float = 3.0
    phase: float = 0.0
    fps: float = 30.0
    gray: float = 0.15
    width: float = 1.5

    def draw(self, img: np.ndarray, k: int, s: float) -> None:
        t = k / self.fps
        a = self.swing * math.sin(2 * math.pi * t / self.period_s + self.phase)
        x0, y0 = self.x * s, 0.0
        x1, y1 = x0 + math.sin(a) * self.length * s, math.cos(a) * self.length * s
        layer = np.zeros(img.shape, np.float32)
        cv2.line(layer, (int(x0), int(y0)), (int(x1), int(y1)), 1.0, max(1, int(round(self.width * s))))
        cv2.circle(layer, (int(x1), int(y1)), max(1, int(3 * s)), 1.0, -1)
        _blend(img, layer, self.gray, 0.5 * s)


def make_clutter(sc: Scenario, rng: np.random.Generator) -> list[Sprite]:
    """All clutter sprites of a run, decided up front from the seed (so runs repeat)."""
    cl = sc.clutter
    fps = sc.fps
    n = sc.n_frames
    k_start = int(round(cl.start_s * fps))
    out: list[Sprite] = []
    for _ in range(cl.robots):
        r = fml_clutter.Robot(float(rng.uniform(0, BASE_W)), float(rng.uniform(BASE_H * 0.55, BASE_H * 0.95)),
                              float(rng.choice([-1, 1]) * rng.uniform(0.5, 2.5)), 0.0,
                              float(rng.uniform(20, 70)), float(rng.uniform(0.05, 0.95)),
                              float(rng.uniform(0.0, 0.3)))
        out.append(RobotSprite(k_start, n, False, "robot", robot=r))
    # Hands: Poisson arrivals, each sweeping across the view in about a second.
    if cl.hands > 0:
        k = k_start
        while True:
            k += int(rng.exponential(60.0 * fps / cl.hands)) + 1
            if k >= n:
                break
            side = rng.choice([-1, 1])
            speed = float(rng.uniform(6, 14)) * 30.0 / fps
            x0 = BASE_W / 2 - side * (BASE_W / 2 + 60)
            h = fml_clutter.Hand(x0, float(rng.uniform(0, BASE_H)), side * speed, float(rng.normal(0, 2)),
                                 float(rng.uniform(50, 110)), float(0.0 if side > 0 else math.pi) + float(rng.normal(0, 0.3)),
                                 float(rng.uniform(0.45, 0.9)))
            life = int((BASE_W + 120) / speed) + 1
            out.append(HandSprite(k, min(n, k + life), True, "hand", hand=h))
    # One-frame blobs.
    if cl.blobs_per_s > 0:
        p = min(1.0, cl.blobs_per_s / fps)
        for k in range(k_start, n):
            if rng.random() < p:
                r = float(rng.uniform(3, 30))
                b = fml_clutter.Blob(float(rng.uniform(0, BASE_W)), float(rng.uniform(0, BASE_H)), r,
                                     r * float(rng.uniform(0.3, 1.0)), float(rng.uniform(0, math.pi)),
                                     float(rng.choice([rng.uniform(0.0, 0.15), rng.uniform(0.85, 1.0)])), 0)
                out.append(BlobSprite(k, k + 1, True, "blob", blob=b))
    for i in range(cl.birds):
        # Birds cross repeatedly: a new one starts when the previous leaves.
        k = k_start + int(rng.uniform(0, 3 * fps))
        while k < n:
            side = rng.choice([-1, 1])
            speed = float(rng.uniform(3, 8)) * 30.0 / fps
            life = int((BASE_W + 60) / speed)
            out.append(BirdSprite(k, min(n, k + life), False, "bird",
                                  x=BASE_W / 2 - side * (BASE_W / 2 + 30), y=float(rng.uniform(10, BASE_H * 0.6)),
                                  vx=side * speed, size=float(rng.uniform(5, 14)),
                                  flap_hz=float(rng.uniform(3, 6)), fps=fps, gray=float(rng.uniform(0.0, 0.25))))
            k += life + int(rng.uniform(0, 4 * fps))
    for _ in range(cl.balls):
        out.append(BallSprite(k_start, n, False, "ball", x=float(rng.uniform(0, BASE_W)),
                              vx=float(rng.uniform(-2, 2)) * 30.0 / fps, radius=float(rng.uniform(6, 18)),
                              floor=float(rng.uniform(0.8, 1.0) * BASE_H), height=float(rng.uniform(40, 120)),
                              period_s=float(rng.uniform(0.8, 1.6)), fps=fps,
                              gray=float(rng.choice([rng.uniform(0.05, 0.2), rng.uniform(0.7, 0.95)]))))
    for _ in range(cl.cables):
        out.append(CableSprite(k_start, n, False, "cable", x=float(rng.uniform(20, BASE_W - 20)),
                               length=float(rng.uniform(80, 200)), swing=float(rng.uniform(0.1, 0.4)),
                               period_s=float(rng.uniform(2, 5)), phase=float(rng.uniform(0, 2 * math.pi)),
                               fps=fps, gray=float(rng.uniform(0.05, 0.3)), width=float(rng.uniform(1, 2.5))))
    return out


# -- the leader --------------------------------------------------------------------------------

@dataclass
class LeaderImage:
    gray: np.ndarray  # premultiplied gray at working resolution
    alpha: np.ndarray  # coverage in [0, 1]
    mask: np.ndarray  # target coverage in [0, 1]


class ProceduralLeader:
    """The project's procedural airframe (followerml.render), drawn at its physical size.

    cv2's polygon fill also fills every pixel an edge passes through, which inflates thin parts
    on a coarse raster (measured, silhouette area of the level airframe at 3 m, against the
    converged value: +25 % at 320 x 240, +6 % even at 4x supersampling). The camera must see
    the airframe at its physical size, or range from area is biased, so the leader is drawn
    with ``edge_inset_px = 0.5`` (render's correction; within 0.5 % of the converged area at 2x
    supersampling).
    """

    SUPERSAMPLE = 2
    EDGE_INSET_PX = 0.5

    def __init__(self, sc: Scenario, cam: Camera) -> None:
        ld = sc.leader
        self.af = fml_render.Airframe(prop_opacity=ld.prop_opacity, body_gray=ld.body_gray,
                                      arm_gray=ld.arm_gray, motor_gray=ld.motor_gray,
                                      prop_gray=ld.prop_gray, gear_gray=ld.gear_gray)
        self.parts = fml_render.build_parts(self.af)
        self.cam = cam

    def draw(self, p_cam: np.ndarray, euler: tuple[float, float, float], k: int) -> LeaderImage | None:
        r = fml_render.render(fml_render.Pose(tuple(float(x) for x in p_cam), *euler), self.cam, self.af,
                              supersample=self.SUPERSAMPLE, parts=self.parts,
                              edge_inset_px=self.EDGE_INSET_PX)
        return LeaderImage(r.gray, r.alpha, r.mask)


class GreenscreenLeader:
    """Real quadcopter cut-outs from the authors' greenscreen video (never written to the repo)."""

    MIN_AREA_PX = 300
    WIDTH_M = WIDTH_M  # each cut-out is drawn as wide as the config's leader.width_m default

    def __init__(self, cam: Camera, rng: np.random.Generator) -> None:
        from followerml import keying

        kv = keying.keyed_greenscreen()
        self.gray = kv.gray
        self.mask = kv.mask
        good = []
        self.boxes: dict[int, tuple[float, float, float]] = {}
        for i in range(kv.n):
            m = kv.mask[i]
            area = int(m.sum())
            if area < self.MIN_AREA_PX:
                continue
            ys, xs = np.nonzero(m)
            x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
            if x0 <= 1 or y0 <= 1 or x1 >= m.shape[1] - 1 or y1 >= m.shape[0] - 1:
                continue  # clipped by the frame edge
            w, h = x1 - x0, y1 - y0
            if not 1.5 <= w / h <= 8:
                continue  # not seen roughly from behind / the side
            good.append(i)
            self.boxes[i] = ((x0 + x1) / 2, (y0 + y1) / 2, float(w))
        if not good:
            raise RuntimeError("no usable greenscreen cut-outs")
        self.good = good
        self.start = int(rng.integers(len(good)))
        self.cam = cam
        # Each cut-out is drawn WIDTH_M wide: its silhouette is then mask px * (WIDTH_M / w)^2.
        self.front_area_m2 = float(np.mean([kv.mask[i].sum() * (self.WIDTH_M / self.boxes[i][2]) ** 2
                                            for i in good]))

    def leader_config(self, model: Path | None) -> dict:
        """What a user flying this quadcopter would put in the binary's config: its frontal area
        (as silhouette_fill of the 0.50 x 0.15 m box), no side, top or bottom growth and no
        elevation gain (that is the procedural airframe's; the cut-outs are flat: they look the
        same from any elevation), and the model's blob area gain measured
        on the real quadcopter (its follower.blob_area_gain_greenscreen, when the file has it),
        and, when the file has follower.range_model_greenscreen, ``inference.range_model =
        "model_greenscreen"`` (the range model fitted on it; the runner keeps it when a bench
        asks for the fitted estimator, and the area estimator overrides it)."""
        from followerml import calibrate, rangefit

        cfg: dict = {"leader": {"silhouette_fill": min(1.0, self.front_area_m2 / (WIDTH_M * HEIGHT_M)),
                                "side_area_m2": 0.0, "top_area_m2": 0.0, "bottom_area_m2": 0.0,
                                "elevation_gain": [1.0] * 9}}
        gain = calibrate.read_gain(model, calibrate.GREENSCREEN_KEY) if model and Path(model).suffix == ".onnx" else None
        if gain is not None:
            cfg["inference"] = {"blob_area_gain": gain}
        if model and Path(model).suffix == ".onnx" and rangefit.read_model(model, rangefit.GREENSCREEN_RANGE_MODEL_KEY):
            cfg.setdefault("inference", {})["range_model"] = "model_greenscreen"
        return cfg

    def draw(self, p_cam: np.ndarray, euler: tuple[float, float, float], k: int) -> LeaderImage | None:
        n = len(self.good)
        j = (self.start + k) % (2 * n - 2) if n > 1 else 0
        j = j if j < n else 2 * n - 2 - j
        idx = self.good[j]
        cx, cy, w = self.boxes[idx]
        z = float(p_cam[2])
        u = self.cam.width / 2 + self.cam.fx * p_cam[0] / z
        v = self.cam.height / 2 + self.cam.fy * p_cam[1] / z
        s = (self.cam.fx * self.WIDTH_M / z) / w
        roll = euler[0]
        c, sn = math.cos(roll) * s, math.sin(roll) * s
        # Source pixel centre (cx, cy) -> destination (u, v), rotated by the leader's roll as seen
        # by the camera (image plane rotation, x right / y down: positive roll turns clockwise).
        m = np.array([[c, -sn, 0.0], [sn, c, 0.0]])
        m[:, 2] = np.array([u, v]) - m[:, :2] @ np.array([cx, cy])
        # Pixel centres at +0.5 on both sides: cv2 samples at integers.
        m[:, 2] += m[:, :2] @ np.array([0.5, 0.5]) - 0.5
        size = (self.cam.width, self.cam.height)
        mask = cv2.warpAffine(self.mask[idx].astype(np.float32), m, size, flags=cv2.INTER_AREA
                              if s < 1 else cv2.INTER_LINEAR, borderValue=0)
        gray = cv2.warpAffine(self.gray[idx].astype(np.float32) / 255.0, m, size, flags=cv2.INTER_LINEAR,
                              borderValue=0)
        mask = np.clip(mask, 0, 1)
        return LeaderImage(gray * mask, mask, mask)


# -- the camera --------------------------------------------------------------------------------

@dataclass
class Truth:
    visible: bool
    leader_cam_m: np.ndarray
    mask_px: float  # target coverage at camera resolution, pixels


@dataclass
class CameraSim:
    sc: Scenario
    rng: np.random.Generator
    cam: Camera = field(init=False)
    work: Camera = field(init=False)

    def __post_init__(self) -> None:
        sc = self.sc
        c = sc.camera
        self.cam = Camera(c.width, c.height, c.hfov_deg, c.vfov_deg)
        ww, wh = work_size(c.width, c.height)
        self.work = Camera(ww, wh, c.hfov_deg, c.vfov_deg)
        self.scale = ww / BASE_W
        self.c_b = camera_from_body(0.0, c.mount_pitch_deg, 0.0)
        self.airframe = resolve_airframe(sc.leader.airframe)
        self.background_kind = resolve_background(sc.background.kind)
        if self.airframe == "greenscreen" and not data_present():
            raise RuntimeError("leader.airframe = \"greenscreen\" needs the authors' data under "
                               f"{fml_paths.data_dir()} (use \"auto\" to fall back to the procedural one)")
        self.leader = (GreenscreenLeader(self.work, self.rng) if self.airframe == "greenscreen"
                       else ProceduralLeader(sc, self.work))
        self.background = self._make_background()
        self.sprites = make_clutter(sc, self.rng)
        self.noise_rng = np.random.default_rng([sc.seed, 7])
        self.flicker_f = float(self.rng.uniform(6.0, 11.0))

    def _make_background(self):
        sc, size = self.sc, (self.work.width, self.work.height)
        kind = self.background_kind
        if kind == "flat":
            return Flat(sc.background.gray, size)
        f0 = np.asarray(self.sc.leader.origin_m) + self._formation_world(0.0)
        if kind == "indoor":
            room = fml_backgrounds.indoor_scene(np.random.default_rng([sc.seed, INDOOR_STREAM]))
            self.photo_name = "indoor"
            return PhotoWall(room, float(f0[0] + sc.background.distance_m), (float(f0[1]), float(f0[2])),
                             sc.background.width_m, self.work)
        if kind == "lab_video":
            from followerml import video

            frames = video.background_frames_gray()
            return LabVideo(frames, int(self.rng.integers(len(frames))), size)
        names = fml_backgrounds.PHOTO_NAMES
        name = sc.background.photo
        if name == "auto":
            # Photos with texture everywhere (not mostly black space or blank page).
            pool = [n for n in names if n not in ("hubble_deep_field", "moon", "page", "text", "coins", "retina")]
            name = pool[int(self.rng.integers(len(pool)))]
        self.photo_name = name
        photo = fml_backgrounds.photos()[names.index(name)]
        return PhotoWall(photo, float(f0[0] + sc.background.distance_m), (float(f0[1]), float(f0[2])),
                         sc.background.width_m, self.work)

    def _formation_world(self, yaw: float) -> np.ndarray:
        from .geometry import rot_z

        return rot_z(yaw) @ np.asarray(self.sc.formation.offset_m, float)

    def view(self, follower_pos: np.ndarray, r_wb: np.ndarray) -> View:
        return View(self.c_b @ r_wb.T, np.asarray(follower_pos, float))

    def truth(self, view: View, leader_pos: np.ndarray, hidden: bool) -> tuple[np.ndarray, bool]:
        p = view.to_camera(leader_pos)
        inside = False
        if p[2] > 0.3:
            u, v = self.cam.project(p)
            inside = 0 <= u < self.cam.width and 0 <= v < self.cam.height
        return p, bool(inside and not hidden)

    def frame(self, k: int, t: float, view: View, leader_pos: np.ndarray, leader_rot: np.ndarray,
              hidden: bool) -> tuple[np.ndarray, Truth]:
        """The camera image (uint8, camera size) of frame ``k`` and its ground truth."""
        img = self.background(k, view)
        s = self.scale
        live = [sp for sp in self.sprites if sp.k0 <= k < sp.k1]
        for sp in live:
            if not sp.front:
                sp.draw(img, k, s)
        p_cam, visible = self.truth(view, leader_pos, hidden)
        mask_px = 0.0
        if not hidden and p_cam[2] > 0.3:
            r_l = fml_render.R_LEVEL.T @ view.r_cw @ leader_rot
            li = self.leader.draw(p_cam, matrix_to_euler(r_l), k)
            if li is not None:
                img = img * (1.0 - li.alpha) + li.gray
                small = cv2.resize(li.mask, (self.cam.width, self.cam.height), interpolation=cv2.INTER_AREA)
                mask_px = float(small.sum())
        for sp in live:
            if sp.front:
                sp.draw(img, k, s)
        gain = self.sc.camera.gain
        if self.sc.clutter.flicker > 0 and t >= self.sc.clutter.start_s:
            gain *= 1.0 + self.sc.clutter.flicker * math.sin(2 * math.pi * self.flicker_f * t)
        img = (img - 0.5) * gain + 0.5 + self.sc.camera.offset
        small = cv2.resize(img.astype(np.float32), (self.cam.width, self.cam.height), interpolation=cv2.INTER_AREA)
        if self.sc.camera.noise_sigma > 0:
            small = small + self.noise_rng.normal(0, self.sc.camera.noise_sigma / 255.0, small.shape).astype(np.float32)
        out = np.clip(np.round(small * 255.0), 0, 255).astype(np.uint8)
        return out, Truth(visible, p_cam, mask_px)
