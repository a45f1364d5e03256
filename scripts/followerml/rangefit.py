"""The fitted range model of an exported network (issue 13): blob features -> the pixels of the
leader's true silhouette, with a predicted spread, fitted on frames whose silhouette is known.

Why. Range from area (src/localise.rs) divides the blob's pixels by one median blob area gain.
The blob's share of the silhouette changes from frame to frame (a partial blob, a swollen one,
one cut by the image border), and the range error is half the area error. A few more features
of the same heatmap say how much of the leader the blob holds; a log-linear map from them to
the silhouette's pixels, read by the binary, corrects each fix, and its residual spread is the
honest range uncertainty the filter weighs the fix by.

The model (``follower.range_model`` in the ONNX metadata, JSON, version 1; src/range.rs reads it):

    x = [ln area_px, ln soft_mass, ln hysteresis_px, ln(bbox_w_px * bbox_h_px), touches_border]
    ln n_sil = intercept + coef . x
    sigma_ln = sqrt(base^2 + per_sqrt_px^2 / area_px + border^2 * touches_border)

with the features of the chosen blob as the binary computes them (``BlobFeatures``), n_sil the
silhouette's pixels at the model input, and sigma_ln the predicted standard deviation of
ln n_sil; range Z = sqrt(a(q) fx fy / n_sil) and its relative spread sigma_ln / 2. The gain
model is the special case coef = [1, 0, 0, 0, 0], intercept = -ln g.

The features come from the real binary, never from a Python copy: the frames are written as a
Y4M clip at the model's input size and ``follower replay`` (``measure.blob = "largest"``, so
no tracker state is involved) writes each frame's ``blob_features`` to its telemetry. A frame
enters the fit when the chosen blob's centroid lies in the true mask's bounding box grown by
one pixel (the network found the leader, not clutter) and the mask has at least
``MIN_MASK_PX`` pixels.

Frames, two airframes, each with its own model:
- ``procedural`` (the airframe the default ``[leader]`` section describes, which the simulator
  flies; stored as ``follower.range_model``): renders of followerml.render over photographs and
  indoor scenes with clutter, at a follower's poses (0.9-5 m log-uniform, the box centre in the
  central 80 % of the image, so some blobs are cut by the border; :data:`FIT_EXTENT`), at the working resolution and area-resized as the binary
  does. The pose is exact, so the target is not the rendered silhouette's pixels but the
  pixels that give the exact range through the binary's formulas (:func:`pose_target`): the
  fit then also corrects the forward model's bias, and its spread is the range's. Fitted on the default airframe (seed
  ``FIT_SEED``); scored on a held-out seed of the same airframe (with the range ratio against
  the exact pose through followerml.forward, the binary's formulas) and on a held-out airframe
  variant (render.random_airframe: other arm and propeller sizes and shades).
- ``greenscreen`` (the authors' real quadcopter, ``follower.range_model_greenscreen``): the four
  held-out test banks (inject.test_spec), whose masks are exact; the range is known only
  through the injection scale, so the target is the mask's pixels. Scored by 4-fold cross-
  validation over the banks' fold blocks (fit on three, score on the fourth), then fitted on all.

Fitting: Huber-weighted least squares on ln n_sil (delta 0.25), with the four area-like
coefficients constrained to sum to 1 (:func:`scale_free_fit`: scale-equivariant, so the fit
frames' distances do not bias the near and far ends), then the spread terms by
non-negative least squares on the squared out-of-fold residuals (5 interleaved folds of the fit
frames), so the spread is that of frames the coefficients did not see. Each score is also given
for the gain-only estimator (the median gain of the same fit frames), side by side.

    python -m followerml rangefit MODEL.onnx [--write] [--airframe procedural|greenscreen|both]

prints the coefficients and the scores, writes them to ``--out`` (default
``models/range_fit_<model stem>.json``) and, with ``--write``, into the model's metadata.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from . import flightbin, paths, y4m

RANGE_MODEL_KEY = "follower.range_model"
GREENSCREEN_RANGE_MODEL_KEY = "follower.range_model_greenscreen"
FEATURES = ("ln_area_px", "ln_soft_mass", "ln_hysteresis_px", "ln_bbox_px", "touches_border")
FIT_SEED = 20261218
HELD_OUT_SEED = 20261219
VARIANT_SEED = 20261220
MIN_MASK_PX = 6
HUBER_DELTA = 0.25
RIDGE = 1e-3
MAX_ABS_COEF = 50.0


@dataclasses.dataclass
class Frames:
    """Frames at the model input with their truth: uint8 [N, H, W] frames, float32 [N, H, W]
    silhouette coverage (a pixel's covered fraction; its sum is the silhouette's pixels), and
    for renders the exact camera-frame position of the leader (m, [N, 3]; NaN when unknown)."""

    frames: np.ndarray
    cover: np.ndarray
    cam_m: np.ndarray
    group: np.ndarray  # fold block (greenscreen) or 0

    def __len__(self) -> int:
        return len(self.frames)


# -- frames ----------------------------------------------------------------------------------
# Where the fit's renders put the leader: the bounding-box centre in the central FIT_EXTENT of
# the image (a follower keeps its leader near the middle; a fit dominated by blobs cut at the
# border mis-corrects the central ones), at a depth log-uniform in FIT_DEPTH_M (as many frames
# at 1-2 m as at 2-4 m).
FIT_EXTENT = 0.8
FIT_DEPTH_M = (0.9, 5.0)


def procedural_frames(n: int, width: int, height: int, seed: int, variant: bool = False, ideal: bool = False) -> Frames:
    """:func:`render_frames` at the fit's poses, cached under out/cache/ (rendering is the slow
    part of a fit)."""
    name = (f"rangefit_{seed}_{n}_{width}x{height}{'_variant' if variant else ''}{'_ideal' if ideal else ''}"
            f"_e{FIT_EXTENT:g}_z{FIT_DEPTH_M[0]:g}-{FIT_DEPTH_M[1]:g}log.npz")
    path = paths.CACHE_DIR / name
    if path.is_file():
        z = np.load(path)
        return Frames(z["frames"], z["cover"], z["cam_m"], z["group"])
    fr = render_frames(n, width, height, seed, variant, ideal, extent=FIT_EXTENT, depth_m=FIT_DEPTH_M, log_depth=True)
    paths.ensure_dir(paths.CACHE_DIR)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, frames=fr.frames, cover=fr.cover, cam_m=fr.cam_m, group=fr.group)
    tmp.replace(path)
    return fr


def render_frames(n: int, width: int, height: int, seed: int, variant: bool = False, ideal: bool = False,
                  extent: float = 0.95, indoor_frac: float = 0.5, depth_m: tuple[float, float] = (1.0, 5.0),
                  log_depth: bool = False) -> Frames:
    """Renders of the procedural airframe (a random variant per frame with ``variant``) at a
    follower's poses: ``depth_m`` (uniform, or log-uniform with ``log_depth``), the bounding-box centre anywhere in the central ``extent`` of the
    image, roll and pitch 0.1 rad, yaw 0.2 rad (1 sigma), over an indoor scene (a fraction
    ``indoor_frac``) or a photograph, with moving-clutter items; drawn at 320x240 and
    area-resized to the model input. Deterministic in ``seed``. With ``ideal``, the simulator's
    exact-segmentation look (followersim.ideal: a uniformly dark leader with opaque discs over
    flat gray, no clutter), for the range model of its threshold "model". (calibrate's blob area
    gain uses the same renders, extent 0.7, photographs only.)"""
    from . import backgrounds, clutter, render
    from .camera import Camera

    def exact_look(af: render.Airframe) -> render.Airframe:
        g = render.EXACT_LOOK_LEADER_GRAY
        return dataclasses.replace(af, prop_opacity=1.0, body_gray=g, arm_gray=g, motor_gray=g, prop_gray=g, gear_gray=g)

    rng = np.random.default_rng(seed)
    cam = Camera(320, 240)
    half_w, half_h = math.tan(math.radians(cam.hfov_deg) / 2), math.tan(math.radians(cam.vfov_deg) / 2)
    base = exact_look(render.Airframe()) if ideal else render.Airframe()
    base_parts = render.build_parts(base)
    frames = np.zeros((n, height, width), np.uint8)
    cover = np.zeros((n, height, width), np.float32)
    cam_m = np.zeros((n, 3))
    for k in range(n):
        if ideal:
            img = np.full((cam.height, cam.width), render.EXACT_LOOK_BACKGROUND_GRAY, np.float32)
        else:
            indoor = indoor_frac > 0 and rng.random() < indoor_frac
            bg = backgrounds.random_indoor_pan(rng) if indoor else backgrounds.random_photo_pan(rng)
            img = bg(0).astype(np.float32) / 255.0
            for item in clutter.random_clutter(rng, 0):
                item.draw(img, 0)
        af, parts = (base, base_parts)
        if variant:
            af = exact_look(render.random_airframe(rng)) if ideal else render.random_airframe(rng)
            parts = render.build_parts(af)
        lo, hi = depth_m
        z = float(math.exp(rng.uniform(math.log(lo), math.log(hi))) if log_depth else rng.uniform(lo, hi))
        u, v = rng.uniform(-extent, extent, size=2)
        pose = render.Pose((float(u) * z * half_w, float(v) * z * half_h, z), roll=float(rng.normal(0, 0.1)),
                           pitch=float(rng.normal(0, 0.1)), yaw=float(rng.normal(0, 0.2)))
        r = render.render(pose, cam, af, supersample=2, parts=parts, edge_inset_px=0.5)
        img = r.over(img)
        small = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        frames[k] = np.clip(np.round(small * 255), 0, 255).astype(np.uint8)
        cover[k] = cv2.resize(r.mask.astype(np.float32), (width, height), interpolation=cv2.INTER_AREA)
        cam_m[k] = pose.position
    return Frames(frames, cover, cam_m, np.zeros(n, np.int32))


def greenscreen_frames(width: int, height: int, n_pairs: int) -> Frames:
    """Both frames of each pair of the four greenscreen test banks (the authors' data)."""
    from . import inject

    fr, cv, grp = [], [], []
    for block in range(inject.N_FOLDS):
        spec = inject.test_spec(block, n_pairs)
        if (width, height) != (spec.out_w, spec.out_h):
            spec = dataclasses.replace(spec, out_w=width, out_h=height)
        bank = inject.load_or_build(spec, progress=False)
        fr.append(bank.frames.reshape(-1, height, width))
        cv.append(bank.masks.reshape(-1, height, width).astype(np.float32))
        grp.append(np.full(len(fr[-1]), block, np.int32))
    f = np.concatenate(fr)
    return Frames(f, np.concatenate(cv), np.full((len(f), 3), np.nan), np.concatenate(grp))


# -- the binary's features -------------------------------------------------------------------
def binary_features(frames: np.ndarray, onnx_path: Path, binary: Path | None = None) -> list[dict[str, Any] | None]:
    """Per frame, the telemetry's ``centroid_px`` and ``blob_features`` of ``follower replay``
    on these frames (None where there was no blob), in ``"largest"`` blob mode."""
    exe = binary or flightbin.find_binary(required=True)
    n, h, w = frames.shape
    cfg = flightbin.project_config({"inference": {"model": str(Path(onnx_path).resolve()), "input_width": w,
                                                  "input_height": h},
                                    "measure": {"blob": "largest"}})
    with tempfile.TemporaryDirectory(prefix="rangefit_") as tmp:
        d = Path(tmp)
        (d / "follower.toml").write_text(flightbin.dump_toml(cfg))
        y4m.write_mono(d / "frames.y4m", frames, 30.0)
        res = subprocess.run([str(exe), "replay", str(d / "frames.y4m"), "--config", str(d / "follower.toml"),
                              "--telemetry", str(d / "t.jsonl"), "--no-progress"], capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"follower replay failed ({res.returncode}): {res.stderr[-2000:]}")
        rows = [json.loads(x) for x in (d / "t.jsonl").read_text().splitlines() if x.strip()]
    if len(rows) != n:
        raise RuntimeError(f"follower replay wrote {len(rows)} records for {n} frames")
    out: list[dict[str, Any] | None] = []
    for r in rows:
        f = r.get("blob_features")
        out.append(None if f is None or r.get("centroid_px") is None else {"centroid_px": r["centroid_px"], **f})
    return out


def design_row(f: dict[str, Any]) -> np.ndarray:
    """The model's x for one blob's features (see the module notes)."""
    return np.array([math.log(f["area_px"]), math.log(f["soft_mass"]), math.log(f["hysteresis_px"]),
                     math.log(f["bbox_w_px"] * f["bbox_h_px"]), 1.0 if f["border_px"] == 0 else 0.0])


def usable(frames: Frames, feats: list[dict[str, Any] | None]) -> np.ndarray:
    """Indices of the frames whose blob is the leader's (see the module notes)."""
    keep = []
    for i, f in enumerate(feats):
        m = frames.cover[i] >= 0.5
        if f is None or frames.cover[i].sum() < MIN_MASK_PX or not m.any() or f["area_px"] <= 0 or f["soft_mass"] <= 0:
            continue
        ys, xs = np.nonzero(m)
        cx, cy = f["centroid_px"]
        if xs.min() - 1 <= cx <= xs.max() + 2 and ys.min() - 1 <= cy <= ys.max() + 2:
            keep.append(i)
    return np.asarray(keep, dtype=np.int64)


# -- fitting ---------------------------------------------------------------------------------
def huber_fit(x: np.ndarray, y: np.ndarray, delta: float = HUBER_DELTA, iters: int = 30) -> tuple[float, np.ndarray]:
    """Intercept and coefficients of y ~ b + c.x by iteratively reweighted least squares with
    Huber weights, and a small ridge on c (the features are strongly correlated)."""
    a = np.hstack([np.ones((len(x), 1)), x])
    w = np.ones(len(y))
    reg = RIDGE * len(y) * np.diag([0.0] + [1.0] * x.shape[1])
    beta = np.zeros(a.shape[1])
    for _ in range(iters):
        aw = a * w[:, None]
        beta_new = np.linalg.solve(a.T @ aw + reg, aw.T @ y)
        r = np.abs(y - a @ beta_new)
        w = np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-12))
        if np.allclose(beta_new, beta, atol=1e-10):
            beta = beta_new
            break
        beta = beta_new
    return float(beta[0]), beta[1:]


def spread_fit(resid: np.ndarray, area_px: np.ndarray, touches: np.ndarray) -> dict[str, float]:
    """base, per_sqrt_px, border with resid^2 ~ base^2 + per_sqrt_px^2 / area + border^2 touches,
    by non-negative least squares (on residuals clipped to 1.5 in ln, so that a few blobs on
    the wrong object do not set the spread of every fix)."""
    from scipy.optimize import nnls

    r2 = np.minimum(resid, 1.5) ** 2
    a = np.stack([np.ones_like(r2), 1.0 / area_px, touches], axis=1)
    sol, _ = nnls(a, r2)
    return {"base": float(math.sqrt(sol[0])), "per_sqrt_px": float(math.sqrt(sol[1])), "border": float(math.sqrt(sol[2]))}


def predict(model: dict[str, Any], x: np.ndarray) -> np.ndarray:
    return model["intercept"] + x @ np.asarray(model["coef"])


def predicted_spread(model: dict[str, Any], x: np.ndarray) -> np.ndarray:
    s = model["spread"]
    return np.sqrt(s["base"] ** 2 + s["per_sqrt_px"] ** 2 / np.exp(x[:, 0]) + s["border"] ** 2 * x[:, 4])


def scale_free_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """:func:`huber_fit` with the four area-like coefficients summing to 1: the fit is of
    ln(n_sil / area_px) on the ratios ln(soft_mass / area_px), ln(hysteresis_px / area_px),
    ln(bbox / area_px) and touches_border. So a leader twice as near (every area feature x4)
    gives 4x the pixels, whatever the distances the fit frames were drawn at: an unconstrained
    fit regresses towards the frames' mean distance (its coefficients summed to 0.74 on the
    shipped model), which put the replay clip's 1.1 m leader at 1.6 m and a 4.3 m blob of clutter
    inside the acquisition range. The ridge then shrinks towards the gain model."""
    xr = np.column_stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0], x[:, 4]])
    b, c = huber_fit(xr, y - x[:, 0])
    return b, np.array([1.0 - c[0] - c[1] - c[2], c[0], c[1], c[2], c[3]])


def fit(x: np.ndarray, y: np.ndarray, n_folds: int = 5) -> dict[str, Any]:
    """The range model on these frames (x: design rows, y: ln silhouette pixels)."""
    b, c = scale_free_fit(x, y)
    oof = np.zeros(len(y))
    for k in range(n_folds):
        test = np.arange(len(y)) % n_folds == k
        bk, ck = scale_free_fit(x[~test], y[~test])
        oof[test] = y[test] - (bk + x[test] @ ck)
    if np.abs(c).max() > MAX_ABS_COEF or abs(b) > MAX_ABS_COEF:
        raise RuntimeError(f"range fit diverged: intercept {b}, coef {c}")
    return {"version": 1, "features": list(FEATURES), "intercept": round(b, 6), "coef": [round(float(v), 6) for v in c],
            "spread": {k: round(v, 6) for k, v in spread_fit(np.abs(oof), np.exp(x[:, 0]), x[:, 4]).items()}}


def gain_model(x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """Today's estimator as a range model: n_sil = area_px / g, g the median blob/silhouette."""
    g = float(np.exp(np.median(x[:, 0] - y)))
    return {"version": 1, "features": list(FEATURES), "intercept": -math.log(g), "coef": [1.0, 0, 0, 0, 0],
            "spread": {"base": 0.0, "per_sqrt_px": 0.0, "border": 0.0}, "gain": g}


def score(model: dict[str, Any], x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """How a model does on frames: the range ratio (estimated / true) that its silhouette error
    implies, sqrt(n_true / n_pred), median, quartiles and p90 of |ln ratio|; and for a model with
    a spread, the fraction of frames whose ln error is within 1 and 2 predicted sigma."""
    err = y - predict(model, x)  # ln n_true - ln n_pred
    ratio = np.exp(err / 2)
    out = {"frames": int(len(y)), "range_ratio_median": float(np.median(ratio)),
           "range_ratio_p25": float(np.quantile(ratio, 0.25)), "range_ratio_p75": float(np.quantile(ratio, 0.75)),
           "abs_ln_ratio_p90": float(np.quantile(np.abs(err / 2), 0.9)),
           "range_error_frac_mean": float(np.mean(np.abs(ratio - 1)))}
    s = predicted_spread(model, x)
    if np.all(s > 0):
        out["within_1_sigma"] = float(np.mean(np.abs(err) <= s))
        out["within_2_sigma"] = float(np.mean(np.abs(err) <= 2 * s))
    return out


def pose_score(model: dict[str, Any], frames: Frames, feats: list[dict[str, Any] | None], idx: np.ndarray,
               x: np.ndarray) -> dict[str, Any]:
    """The range ratio against the exact pose, through the binary's formulas (followerml.forward
    with the default [camera] and [leader]): Z = sqrt(a(q) fx fy / n_pred), q the centroid's ray."""
    from . import forward

    h, w = frames.frames.shape[1:]
    cam = forward.CameraModel.from_config(w, h)
    n_pred = np.exp(predict(model, x))
    ratios, true_z = [], []
    for j, i in enumerate(idx):
        z = cam.range_m(feats[i]["centroid_px"], n_pred[j] / (w * h))
        if z is not None:
            ratios.append(z / frames.cam_m[i, 2])
            true_z.append(frames.cam_m[i, 2])
    r, z = np.asarray(ratios), np.asarray(true_z)
    by = {}
    for lo, hi in ((0.0, 1.5), (1.5, 3.0), (3.0, 99.0)):
        sel = (z >= lo) & (z < hi)
        if sel.any():
            by[f"{lo:g}-{hi:g}m"] = {"frames": int(sel.sum()), "range_ratio_median": float(np.median(r[sel]))}
    return {"frames": int(len(r)), "range_ratio_median": float(np.median(r)),
            "range_ratio_p90_abs_dev": float(np.quantile(np.abs(r - 1), 0.9)), "range_error_frac_mean": float(np.mean(np.abs(r - 1))),
            "by_true_range": by}


def _xy(frames: Frames, feats: list[dict[str, Any] | None]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The usable frames, their design rows and their targets: ln of the pixels that give the
    exact range through the binary's formulas where the pose is known (see :func:`pose_target`),
    else ln of the mask's pixels."""
    idx = usable(frames, feats)
    x = np.stack([design_row(feats[i]) for i in idx]) if len(idx) else np.zeros((0, len(FEATURES)))
    if len(idx) and np.isfinite(frames.cam_m[idx]).all():
        y = np.log(pose_target(frames, feats, idx))
    else:
        y = np.log(frames.cover[idx].reshape(len(idx), -1).sum(1))
    return idx, x, y


def pose_target(frames: Frames, feats: list[dict[str, Any] | None], idx: np.ndarray) -> np.ndarray:
    """n such that the binary's range from n pixels at the blob's centroid is the exact range:
    a(q) fx fy / Z^2 (followerml.forward with the default [camera] and [leader], q the
    centroid's ray, Z the true depth). Fitting to it folds the forward model's own error (the
    apparent area of a leader seen at an angle, rolled or yawed) into the fit and its spread, so
    the spread is that of the range the filter gets, not only of the blob's pixels."""
    from . import forward

    h, w = frames.frames.shape[1:]
    cam = forward.CameraModel.from_config(w, h)
    out = np.empty(len(idx))
    for j, i in enumerate(idx):
        z = float(frames.cam_m[i, 2])
        out[j] = cam.shown_area_m2(cam.ray(feats[i]["centroid_px"])) * cam.fx * cam.fy / (z * z)
    return out


def fit_procedural(onnx_path: Path, n_fit: int, n_test: int, ideal: bool = False) -> dict[str, Any]:
    w, h = model_size(onnx_path)
    sets = {"fit": procedural_frames(n_fit, w, h, FIT_SEED, ideal=ideal),
            "held_out_seed": procedural_frames(n_test, w, h, HELD_OUT_SEED, ideal=ideal),
            "held_out_airframe": procedural_frames(n_test, w, h, VARIANT_SEED, variant=True, ideal=ideal)}
    data = {k: (fr, binary_features(fr.frames, onnx_path)) for k, fr in sets.items()}
    xy = {k: _xy(fr, ft) for k, (fr, ft) in data.items()}
    _, x, y = xy["fit"]
    model, gain = fit(x, y), gain_model(x, y)
    scores: dict[str, Any] = {}
    for k in ("held_out_seed", "held_out_airframe"):
        idx, xt, yt = xy[k]
        fr, ft = data[k]
        scores[k] = {"fitted": score(model, xt, yt), "gain": score(gain, xt, yt),
                     "usable_frac": len(idx) / len(fr)}
        if k == "held_out_seed":
            scores[k]["pose"] = {"fitted": pose_score(model, fr, ft, idx, xt), "gain": pose_score(gain, fr, ft, idx, xt)}
    model["airframe"] = "procedural_ideal_look" if ideal else "procedural"
    model["fit"] = {"frames": int(len(y)), "seed": FIT_SEED, "gain_estimator_g": round(gain["gain"], 4)}
    return {"model": model, "scores": scores}


def fit_greenscreen(onnx_path: Path, n_pairs: int) -> dict[str, Any]:
    w, h = model_size(onnx_path)
    fr = greenscreen_frames(w, h, n_pairs)
    ft = binary_features(fr.frames, onnx_path)
    idx, x, y = _xy(fr, ft)
    groups = fr.group[idx]
    folds = {}
    for k in np.unique(groups):
        tr, te = groups != k, groups == k
        m, g = fit(x[tr], y[tr]), gain_model(x[tr], y[tr])
        folds[str(int(k))] = {"fitted": score(m, x[te], y[te]), "gain": score(g, x[te], y[te])}
    model, gain = fit(x, y), gain_model(x, y)
    model["airframe"] = "greenscreen"
    model["fit"] = {"frames": int(len(y)), "n_pairs_per_block": n_pairs, "gain_estimator_g": round(gain["gain"], 4)}
    return {"model": model, "scores": {"held_out_block": folds, "usable_frac": len(idx) / len(fr)}}


def model_size(onnx_path: Path) -> tuple[int, int]:
    import onnx

    m = onnx.load(str(onnx_path), load_external_data=False)
    dims = m.graph.input[0].type.tensor_type.shape.dim
    return int(dims[3].dim_value), int(dims[2].dim_value)


def write_model(onnx_path: Path, model: dict[str, Any], key: str) -> None:
    """Stores the model (without its fit notes) as JSON under ``key`` in the file's metadata."""
    import onnx

    keep = {k: model[k] for k in ("version", "features", "intercept", "coef", "spread", "airframe")}
    m = onnx.load(str(onnx_path))
    props = [p for p in m.metadata_props if p.key != key]
    del m.metadata_props[:]
    m.metadata_props.extend(props)
    e = m.metadata_props.add()
    e.key, e.value = key, json.dumps(keep, separators=(",", ":"))
    onnx.save(m, str(onnx_path))


def read_model(onnx_path: Path, key: str = RANGE_MODEL_KEY) -> dict[str, Any] | None:
    import onnx

    for p in onnx.load(str(onnx_path)).metadata_props:
        if p.key == key:
            return json.loads(p.value)
    return None


CARD_HEADING = "## Fitted range model"


def card_section(report: dict[str, Any]) -> str:
    """The model card's "Fitted range model" section: each airframe's formula, where the
    binary reads it, and its scores on held-out frames beside the gain estimator's."""
    lines = [CARD_HEADING, "",
             "Range from the blob's features (`followerml rangefit`, issue 13): ln n_sil, the leader's silhouette "
             "pixels, is linear in the features of the chosen blob, and sigma_ln its predicted spread; range "
             "Z = sqrt(a(q) fx fy / n_sil), relative spread sigma_ln / 2 (the binary's depth noise for that fix). "
             f"Rerun: `{report['command']} --write`.", ""]
    for air, key in (("procedural", RANGE_MODEL_KEY), ("greenscreen", GREENSCREEN_RANGE_MODEL_KEY)):
        r = report.get(air)
        if not r:
            continue
        m, sc = r["model"], r["scores"]
        lines.append(f"- {air} airframe (metadata `{key}`, {m['fit']['frames']} fit frames): `{describe(m)}`")
        if air == "procedural":
            for k, what in (("held_out_seed", "held-out renders"), ("held_out_airframe", "held-out airframe variants")):
                f, g = sc[k]["fitted"], sc[k]["gain"]
                lines.append(f"  - {what} ({f['frames']} frames): mean |range ratio - 1| {f['range_error_frac_mean']:.3f} "
                             f"(gain only {g['range_error_frac_mean']:.3f}), p90 |ln ratio| {f['abs_ln_ratio_p90']:.3f} "
                             f"({g['abs_ln_ratio_p90']:.3f}), median ratio {f['range_ratio_median']:.3f} "
                             f"({g['range_ratio_median']:.3f}); within 1 sigma {f.get('within_1_sigma', float('nan')):.2f}")
            p = sc["held_out_seed"]["pose"]
            lines.append(f"  - against the exact pose (held-out renders, the binary's formulas): mean |range ratio - 1| "
                         f"{p['fitted']['range_error_frac_mean']:.3f} (gain only {p['gain']['range_error_frac_mean']:.3f})")
        else:
            for b, v in sc["held_out_block"].items():
                f, g = v["fitted"], v["gain"]
                lines.append(f"  - held-out fold block {b} (fitted on the other three, {f['frames']} frames; held out from the "
                             "fit, not from the network, which trained on every block's cut-outs: in-training for it): mean |range "
                             f"ratio - 1| {f['range_error_frac_mean']:.3f} (gain only {g['range_error_frac_mean']:.3f}), "
                             f"p90 |ln ratio| {f['abs_ln_ratio_p90']:.3f} ({g['abs_ln_ratio_p90']:.3f})")
    return "\n".join(lines) + "\n"


def update_card(onnx_path: Path, report: dict[str, Any]) -> Path | None:
    """Puts :func:`card_section` into the model's card (``<stem>.md`` next to it), replacing an
    earlier one, and its sha256 line to the file's new hash; None when there is no card."""
    import re

    from .export import put_card_section, sha256

    card = Path(onnx_path).with_suffix(".md")
    if not card.is_file():
        return None
    text = card.read_text()
    text = re.sub(r"(- sha256: `)[0-9a-f]{64}(`)", lambda mt: mt.group(1) + sha256(Path(onnx_path)) + mt.group(2), text)
    card.write_text(put_card_section(text, CARD_HEADING, card_section(report)))
    return card


def describe(model: dict[str, Any]) -> str:
    """One readable line: the formula with its numbers."""
    terms = " ".join(f"{c:+.3f} {n}" for c, n in zip(model["coef"], model["features"]))
    s = model["spread"]
    return (f"ln n_sil = {model['intercept']:+.3f} {terms}; sigma_ln = sqrt({s['base']:.3f}^2 + "
            f"{s['per_sqrt_px']:.3f}^2/area_px + {s['border']:.3f}^2 touches_border)")


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("onnx", help="exported model")
    p.add_argument("--airframe", choices=("procedural", "greenscreen", "both"), default="both")
    p.add_argument("--ideal", action="store_true",
                   help="procedural frames in the exact-segmentation look (for followersim.ideal's threshold model)")
    p.add_argument("--n-fit", type=int, default=1500, help="procedural frames to fit on")
    p.add_argument("--n-test", type=int, default=500, help="procedural frames per held-out set")
    p.add_argument("--n-pairs", type=int, default=200, help="greenscreen test pairs per fold block")
    p.add_argument("--out", default=None, help="JSON report (default models/range_fit_<stem>.json)")
    p.add_argument("--write", action="store_true", help="store the models in the file's metadata and its card")
    p.add_argument("--from-report", default=None, metavar="JSON",
                   help="with --write: store the models of an earlier report of this file instead of fitting again")


def run(args: argparse.Namespace) -> int:
    onnx_path = Path(args.onnx)
    if args.from_report:
        report = json.loads(Path(args.from_report).read_text())
        if not args.write:
            raise SystemExit("rangefit: --from-report only makes sense with --write")
        for name, key in (("procedural", RANGE_MODEL_KEY), ("greenscreen", GREENSCREEN_RANGE_MODEL_KEY)):
            if name in report:
                write_model(onnx_path, report[name]["model"], key)
                print(f"{onnx_path.name} [{name}] {describe(report[name]['model'])}\nstored as {key}")
        if card := update_card(onnx_path, report):
            print(f"model card: {card}")
        return 0
    report: dict[str, Any] = {"onnx": str(onnx_path), "command": "python -m followerml rangefit " + " ".join(
        [args.onnx, "--airframe", args.airframe, "--n-fit", str(args.n_fit), "--n-test", str(args.n_test),
         "--n-pairs", str(args.n_pairs)] + (["--ideal"] if args.ideal else []))}
    todo = []
    if args.airframe in ("procedural", "both"):
        todo.append(("procedural", RANGE_MODEL_KEY, lambda: fit_procedural(onnx_path, args.n_fit, args.n_test, args.ideal)))
    if args.airframe in ("greenscreen", "both"):
        todo.append(("greenscreen", GREENSCREEN_RANGE_MODEL_KEY, lambda: fit_greenscreen(onnx_path, args.n_pairs)))
    for name, key, go in todo:
        r = go()
        report[name] = r
        print(f"{onnx_path.name} [{name}] {describe(r['model'])}")
        print(json.dumps(r["scores"], indent=1))
        if args.write:
            write_model(onnx_path, r["model"], key)
            print(f"stored as {key} in {onnx_path}")
    out = Path(args.out) if args.out else paths.REPO_ROOT / "models" / f"range_fit_{onnx_path.stem}.json"
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"report: {out}")
    if args.write and (card := update_card(onnx_path, report)):
        print(f"model card: {card}")
    return 0
