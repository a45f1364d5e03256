"""Hand labels of the authors' webcam clip: contact sheets to label and check by eye, and the real-domain metrics.

The labels (``labels/webcam_square.json`` next to this module) hold box coordinates only, never
pixels: a box ``[x0, y0, x1, y1]`` in source pixels of the 64x48 frame (x right, y down, x1 and
y1 exclusive), ``"absent"``, or ``{"box": [...], "partial": true}`` for a quadcopter cut by the
image border. The sheets (the authors' pixels) are written under ``out/label/`` only.

Commands (``python -m followerml label ...``):
  sheets  contact sheets of every N-th frame, upscaled, with a pixel grid and source-pixel ticks
  check   the same sheets of the labelled frames with their boxes drawn ("absent" written)
  eval    hit / miss / far-false-positive rates and the static-background share of ONNX models
  flight  the flight binary's own pick on the whole clip (``follower replay``, its track and
          gates, the project's config): on the labelled frames, the fix it used against the box

Metric geometry (:func:`score`): frames are fed exactly as :func:`evaluate.webcam_strip` does
(64x48 -> model input with cv2.INTER_LINEAR, /255), P = min(H, 1) >= h_m is split into
8-connected components, those under ``MIN_AREA_PX`` pixels are dropped, and the chosen blob is
the largest (ties: larger sum of P), as the flight binary picks without a track. Centroids are
P-weighted means of pixel centres (pixel (i, j) covers [i, i+1) x [j, j+1)), boxes are scaled to
model-input pixels, and a pixel is "far" when its centre is more than ``evaluate.FAR_PX`` from
the box rectangle.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from . import evaluate, paths

if TYPE_CHECKING:
    import torch

LABELS_PATH: Path = Path(__file__).resolve().parent / "labels" / "webcam_square.json"
SRC_W, SRC_H = 64, 48
MIN_AREA_PX = 6  # the flight binary's measure.min_area_px default
DEFAULT_SIZE = (96, 72)  # (W, H) the shipped 96x72 models and webcam_strip use

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class Label:
    box: tuple[int, int, int, int] | None  # None: no quadcopter visible
    partial: bool = False


def load_labels(path: Path = LABELS_PATH) -> dict[int, Label]:
    """Frame index -> label, from the JSON file (format in the module docstring)."""
    raw = json.loads(Path(path).read_text())["labels"]
    out = {}
    for k, v in raw.items():
        if v == "absent":
            out[int(k)] = Label(None)
            continue
        partial = False
        if isinstance(v, dict):
            partial = bool(v.get("partial", False))
            v = v["box"]
        if not (isinstance(v, list) and len(v) == 4 and all(isinstance(c, int) for c in v)):
            raise ValueError(f"label of frame {k}: {v!r} is not [x0, y0, x1, y1] or 'absent'")
        out[int(k)] = Label(tuple(v), partial)
    return dict(sorted(out.items()))


# ---------------------------------------------------------------------------------------------
# contact sheets

ML, MT, PAD = 24, 30, 8  # left margin (y ticks), top margin (index + x ticks), right/bottom pad
GRID_BGR = (0, 200, 255)


def tile(frame: np.ndarray, index: int, scale: int = 5, label: Label | None = None,
         checked: bool = False) -> np.ndarray:
    """One frame upscaled (nearest) with a grid every 8 source px, ticks and its index above.

    With ``checked``, the label is drawn: its box in red (orange when partial), or "absent".
    """
    h, w = frame.shape
    img = cv2.cvtColor(cv2.resize(frame, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST),
                       cv2.COLOR_GRAY2BGR)
    out = np.full((MT + h * scale + PAD, ML + w * scale + PAD, 3), 40, np.uint8)
    out[MT:MT + h * scale, ML:ML + w * scale] = img
    grid = out.copy()
    font, fs = cv2.FONT_HERSHEY_PLAIN, 0.8
    for x in range(0, w + 1):  # a line/tick at x marks the left edge of source pixel x
        px = ML + x * scale
        if x % 8 == 0:
            cv2.line(grid, (px, MT), (px, MT + h * scale - 1), GRID_BGR, 1)
            cv2.putText(out, str(x), (px - 4 * len(str(x)), MT - 5), font, fs, (255, 255, 255), 1)
        cv2.line(out, (px, MT - 1), (px, MT - (4 if x % 4 == 0 else 2)), (200, 200, 200), 1)
    for y in range(0, h + 1):
        py = MT + y * scale
        if y % 8 == 0:
            cv2.line(grid, (ML, py), (ML + w * scale - 1, py), GRID_BGR, 1)
            cv2.putText(out, str(y), (1, py + 4), font, fs, (255, 255, 255), 1)
        cv2.line(out, (ML - 1, py), (ML - (4 if y % 4 == 0 else 2), py), (200, 200, 200), 1)
    out = cv2.addWeighted(grid, 0.35, out, 0.65, 0)
    text = f"#{index}"
    if checked and label is not None:
        if label.box is None:
            text += "  absent"
            cv2.putText(out, "absent", (ML + 4, MT + 14), font, 1.0, (0, 0, 255), 1)
        else:
            x0, y0, x1, y1 = label.box
            color = (0, 140, 255) if label.partial else (0, 0, 255)
            # drawn on the pixels just outside the box, so the boxed pixels stay visible
            cv2.rectangle(out, (ML + x0 * scale - 1, MT + y0 * scale - 1), (ML + x1 * scale, MT + y1 * scale),
                          color, 1)
            text += f"  [{x0},{y0},{x1},{y1}]" + (" partial" if label.partial else "")
    elif checked:
        text += "  (unlabelled)"
    cv2.putText(out, text, (ML, 11), font, 1.0, (0, 255, 255), 1)
    return out


def sheet(tiles: list[np.ndarray], cols: int = 4) -> np.ndarray:
    blank = np.zeros_like(tiles[0])
    tiles = tiles + [blank] * (-len(tiles) % cols)
    return np.vstack([np.hstack(tiles[r:r + cols]) for r in range(0, len(tiles), cols)])


def write_sheets(indices: list[int], out_dir: Path, prefix: str, labels: dict[int, Label] | None = None,
                 per_sheet: int = 16, scale: int = 5, cols: int = 4) -> list[Path]:
    """Contact sheets of the given frames under out_dir (labels drawn when given)."""
    from . import video

    cam = video.read_webcam_zip()
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for s in range(0, len(indices), per_sheet):
        chunk = indices[s:s + per_sheet]
        tiles = [tile(cam[i], i, scale, labels.get(i) if labels else None, labels is not None) for i in chunk]
        p = out_dir / f"{prefix}_{chunk[0]:04d}-{chunk[-1]:04d}.png"
        cv2.imwrite(str(p), sheet(tiles, min(cols, len(tiles))))
        written.append(p)
    return written


# ---------------------------------------------------------------------------------------------
# metrics

def blobs(p: np.ndarray, h_m: float = evaluate.H_M, min_area: int = MIN_AREA_PX
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kept 8-connected components of P >= h_m in one heatmap [H, W].

    Returns (label image, kept component ids with the chosen blob first, their P-weighted
    centroids [k, 2] as (x, y) in pixel coordinates).
    """
    n, lab, stats, _ = cv2.connectedComponentsWithStats((p >= h_m).astype(np.uint8), connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA]
    flat, wgt = lab.ravel(), p.ravel().astype(np.float64)
    ys, xs = np.indices(p.shape)
    mass = np.bincount(flat, weights=wgt, minlength=n)
    mx = np.bincount(flat, weights=wgt * (xs.ravel() + 0.5), minlength=n)
    my = np.bincount(flat, weights=wgt * (ys.ravel() + 0.5), minlength=n)
    ids = sorted((j for j in range(1, n) if area[j] >= min_area), key=lambda j: (-area[j], -mass[j], j))
    ids = np.array(ids, np.int64)
    cent = np.stack([mx[ids] / mass[ids], my[ids] / mass[ids]], 1) if len(ids) else np.zeros((0, 2))
    return lab, ids, cent


def box_distance(box: Box, shape: tuple[int, int]) -> np.ndarray:
    """Distance of every pixel centre [H, W] to the rectangle box = (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = box
    xc = np.arange(shape[1]) + 0.5
    yc = np.arange(shape[0]) + 0.5
    dx = np.maximum(np.maximum(x0 - xc, xc - x1), 0.0)
    dy = np.maximum(np.maximum(y0 - yc, yc - y1), 0.0)
    return np.hypot(dy[:, None], dx[None, :])


def score(p: np.ndarray, boxes: list[Box | None], h_m: float = evaluate.H_M, min_area: int = MIN_AREA_PX,
          far_px: float = evaluate.FAR_PX) -> list[dict]:
    """Per frame of heatmaps p [N, H, W] with boxes in the same pixel coordinates (None: absent).

    Each record: outcome ("hit", "miss", "wrong", or for absent frames "clear" / "detect"),
    far_fp (some kept component lies wholly more than far_px from the box; on absent frames, any
    kept component), blobs (kept components) and err_px (chosen centroid to box centre, on hits).
    """
    out = []
    for pi, box in zip(p, boxes):
        lab, ids, cent = blobs(pi, h_m, min_area)
        rec: dict = {"blobs": int(len(ids)), "err_px": None}
        if box is None:
            rec.update(outcome="detect" if len(ids) else "clear", far_fp=bool(len(ids)))
            out.append(rec)
            continue
        near = np.unique(lab[box_distance(box, pi.shape) <= far_px])
        rec["far_fp"] = bool(np.isin(ids, near, invert=True).any())
        if not len(ids):
            rec["outcome"] = "miss"
        else:
            cx, cy = cent[0]
            x0, y0, x1, y1 = box
            inside = x0 <= cx <= x1 and y0 <= cy <= y1
            rec["outcome"] = "hit" if inside else "wrong"
            if inside:
                rec["err_px"] = float(np.hypot(cx - (x0 + x1) / 2, cy - (y0 + y1) / 2))
        out.append(rec)
    return out


def static_share(p: np.ndarray, h_m: float = evaluate.H_M) -> dict:
    """Share of all firings (P >= h_m) on pixels that fire in more than half of the frames."""
    f = (p >= h_m).sum(0)
    static = f > len(p) / 2
    total = int(f.sum())
    return {"share": float(f[static].sum() / total) if total else 0.0,
            "pixel_fraction": float(static.mean()), "frames": int(len(p)), "firings": total,
            "max_pixel_fire_frac": float(f.max() / len(p)) if len(p) else 0.0}


def summarise(records: list[dict], labels: list[Label], scale: float) -> dict:
    """Rates over the labelled frames (records and labels in the same order)."""
    pres = [r for r, lb in zip(records, labels) if lb.box is not None]
    full = [r for r, lb in zip(records, labels) if lb.box is not None and not lb.partial]
    absn = [r for r, lb in zip(records, labels) if lb.box is None]

    def frac(n: int, d: int) -> float | None:
        return n / d if d else None

    def count(rs: list[dict], outcome: str) -> int:
        return sum(r["outcome"] == outcome for r in rs)

    errs = [r["err_px"] for r in pres if r["outcome"] == "hit"]
    fp_p, fp_a = sum(r["far_fp"] for r in pres), sum(r["far_fp"] for r in absn)
    med = float(np.median(errs)) if errs else None
    return {
        "frames": len(records), "present": len(pres), "absent": len(absn), "partial": len(pres) - len(full),
        "hits": count(pres, "hit"), "misses": count(pres, "miss"), "wrong": count(pres, "wrong"),
        "hit_rate": frac(count(pres, "hit"), len(pres)),
        "hit_rate_not_partial": frac(count(full, "hit"), len(full)),
        "detection_rate": frac(sum(r["blobs"] > 0 for r in pres), len(pres)),
        "far_fp_frames": {"present": fp_p, "present_frac": frac(fp_p, len(pres)),
                          "absent": fp_a, "absent_frac": frac(fp_a, len(absn)),
                          "all": fp_p + fp_a, "all_frac": frac(fp_p + fp_a, len(records))},
        "false_detection_rate_absent": frac(count(absn, "detect"), len(absn)),
        "median_centroid_err_px": med,
        "median_centroid_err_src_px": med / scale if med is not None else None,
    }


def model_size(model: torch.nn.Module | str | Path) -> tuple[int, int]:
    """(W, H) of an ONNX file's fixed input; DEFAULT_SIZE for torch models or dynamic inputs."""
    if isinstance(model, (str, Path)):
        import onnx

        dims = onnx.load(str(model), load_external_data=False).graph.input[0].type.tensor_type.shape.dim
        if len(dims) == 4 and dims[2].dim_value > 0 and dims[3].dim_value > 0:
            return int(dims[3].dim_value), int(dims[2].dim_value)
    return DEFAULT_SIZE


def scaled_box(label: Label, sx: float, sy: float) -> Box | None:
    """A label's box in model-input pixels (x scaled by sx, y by sy); None for "absent"."""
    if label.box is None:
        return None
    x0, y0, x1, y1 = label.box
    return x0 * sx, y0 * sy, x1 * sx, y1 * sy


def webcam_metrics(model: torch.nn.Module | str | Path, h_m: float = evaluate.H_M,
                   size: tuple[int, int] | None = None, labels_path: Path = LABELS_PATH,
                   threads: int | None = None, min_area: int = MIN_AREA_PX,
                   far_px: float = evaluate.FAR_PX) -> dict:
    """Metrics of a model (ONNX path or torch module) on the hand-labelled webcam frames.

    size (W, H): model input; default the ONNX file's input shape, else 96x72. threads: limit
    onnxruntime / torch to that many threads.
    """
    from . import video

    w, h = size or model_size(model)
    if threads and not isinstance(model, (str, Path)):
        import torch

        torch.set_num_threads(threads)
    cam = video.read_webcam_zip()
    frames = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_LINEAR) for f in cam])
    p = evaluate.heatmaps(model, frames, threads=threads)
    labels = load_labels(labels_path)
    sx, sy = w / SRC_W, h / SRC_H
    idx = list(labels)
    boxes = [scaled_box(labels[i], sx, sy) for i in idx]
    records = score(p[idx], boxes, h_m, min_area, far_px)
    return {"model": str(model) if isinstance(model, (str, Path)) else type(model).__name__,
            "input_size": [w, h], "h_m": h_m, "min_area_px": min_area, "far_px": far_px,
            **summarise(records, [labels[i] for i in idx], sx),
            "static": static_share(p, h_m),
            "per_frame": {str(i): r for i, r in zip(idx, records)}}


class FlightError(RuntimeError):
    """The flight binary refused the run (a config it rejects, a model it cannot load) or failed."""


def flight_metrics(model: Path, labels_path: Path = LABELS_PATH, binary: Path | None = None,
                   fps: float = 30.0, overrides: dict | None = None) -> dict:
    """The flight chain on the real clip: all 665 frames in order (64x48, the binary's own resize
    to the model input) through ``follower replay`` with the project's config and ``model``, so
    with its track mode, track join and gates. On each labelled frame the telemetry's fix is
    scored: "hit" when the filter took a fix whose centroid lies in the box, "wrong" when it took
    one outside, "miss" when it took none; "far" counts the frames whose taken fix lies more than
    ``evaluate.FAR_PX`` from the box. Unlike :func:`webcam_metrics` (every blob, largest wins),
    this is what the follower would steer by, the track included. ``overrides`` ({section: {key:
    value}}) are set over the project's config, the model's keys last."""
    import subprocess
    import tempfile

    from . import flightbin, video, y4m

    exe = binary or flightbin.find_binary(required=True)
    w, h = model_size(model)
    over = {k: dict(v) for k, v in (overrides or {}).items()}
    over.setdefault("inference", {}).update({"model": str(Path(model).resolve()), "input_width": w, "input_height": h})
    cfg = flightbin.project_config(over)
    cam = video.read_webcam_zip()
    with tempfile.TemporaryDirectory(prefix="label_flight_") as tmp:
        d = Path(tmp)
        (d / "follower.toml").write_text(flightbin.dump_toml(cfg))
        y4m.write_mono(d / "clip.y4m", np.ascontiguousarray(cam), fps)
        res = subprocess.run([str(exe), "replay", str(d / "clip.y4m"), "--config", str(d / "follower.toml"),
                              "--telemetry", str(d / "t.jsonl"), "--no-progress"], capture_output=True, text=True)
        if res.returncode != 0:
            raise FlightError(f"follower replay failed ({res.returncode}): {res.stderr.strip()[-2000:]}")
        rows = {int(r["frame"]): r for r in map(json.loads, (d / "t.jsonl").read_text().splitlines()) if r}
    labels = load_labels(labels_path)
    sx, sy = w / SRC_W, h / SRC_H
    counts = {"hit": 0, "wrong": 0, "miss": 0, "far": 0, "present": 0, "partial_hits": 0}
    per_frame = {}
    for i, lab in labels.items():
        r = rows.get(i, {})
        c = r.get("centroid_px")
        used = bool(r.get("detected")) and r.get("rejected") is None and c is not None
        if lab.box is None:
            per_frame[str(i)] = {"outcome": "detect" if used else "clear"}
            continue
        counts["present"] += 1
        x0, y0, x1, y1 = scaled_box(lab, sx, sy)
        if not used:
            outcome = "miss"
        else:
            cx, cy = c
            outcome = "hit" if x0 <= cx <= x1 and y0 <= cy <= y1 else "wrong"
            dist = float(np.hypot(max(x0 - cx, 0.0, cx - x1), max(y0 - cy, 0.0, cy - y1)))
            counts["far"] += dist > evaluate.FAR_PX
        counts[outcome] += 1
        counts["partial_hits"] += outcome == "hit" and lab.partial
        per_frame[str(i)] = {"outcome": outcome, "track": r.get("track")}
    n = max(counts["present"], 1)
    from .provenance import sha256_file

    # Which binary picked and with which config: its resize, tracker and gates are part of the
    # figure, so figures of two binaries or two configs are not comparable (followerml.campaign_eval
    # --summary checks both). The config's hash leaves out the model's own path.
    chain = {k: dict(v) if isinstance(v, dict) else v for k, v in cfg.items()}
    chain.get("inference", {}).pop("model", None)
    config_sha256 = hashlib.sha256(flightbin.dump_toml(chain).encode()).hexdigest()
    return {"model": str(model), "input_size": [w, h], "frames_replayed": len(rows), "labelled": len(labels),
            "binary_sha256": sha256_file(Path(exe)), "config_sha256": config_sha256, **counts, "hit_rate": counts["hit"] / n, "wrong_rate": counts["wrong"] / n,
            "miss_rate": counts["miss"] / n, "far_rate": counts["far"] / n,
            "config": {"measure.blob": cfg.get("measure", {}).get("blob"), "fps": fps,
                       **{f"{k}.{kk}": vv for k, v in (overrides or {}).items() for kk, vv in v.items()}},
            "per_frame": per_frame}


def one_line(r: dict) -> str:
    def pct(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.1f}%"

    fp = r["far_fp_frames"]
    err = r["median_centroid_err_px"]
    return (f"{Path(r['model']).name}: hit {pct(r['hit_rate'])} ({r['hits']}/{r['present']}), "
            f"detect {pct(r['detection_rate'])}, miss {r['misses']}, wrong {r['wrong']}, "
            f"far-FP frames present {fp['present']} ({pct(fp['present_frac'])}) absent {fp['absent']} "
            f"({pct(fp['absent_frac'])}), false det. on absent {pct(r['false_detection_rate_absent'])}, "
            f"median err {'n/a' if err is None else f'{err:.2f}'} px, "
            f"static share {r['static']['share']:.3f} (pixels {pct(r['static']['pixel_fraction'])})")


def compare_sheet(models: list[Path], frames: np.ndarray, h_m: float = evaluate.H_M, scale: int = 3,
                  threads: int | None = 1) -> np.ndarray:
    """One row per frame (uint8 gray [N, H, W] at the models' input size): the frame, then for
    each model the frame with its pixels at P >= h_m in red and its heatmap P = min(H, 1) in
    gray, each upscaled ``scale`` times (nearest). BGR uint8: where each model fires, side by
    side."""
    heat = [np.clip(evaluate.heatmaps(m, frames, threads=threads), 0.0, 1.0) for m in models]
    h, w = frames.shape[1:]
    up = lambda img: cv2.resize(img, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    rows = []
    for k, f in enumerate(frames):
        bgr = cv2.cvtColor(f, cv2.COLOR_GRAY2BGR)
        tiles = [up(bgr)]
        for p in heat:
            over = bgr.copy()
            over[p[k] >= h_m] = (0, 0, 255)
            tiles += [up(over), up(cv2.cvtColor((p[k] * 255).astype(np.uint8), cv2.COLOR_GRAY2BGR))]
        rows.append(np.hstack(tiles))
    return np.vstack(rows)


# ---------------------------------------------------------------------------------------------
# command line

def add_args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="label_cmd", required=True)
    ps = sub.add_parser("sheets", help="contact sheets of every N-th frame, under out/label/")
    ps.add_argument("--every", type=int, default=4)
    ps.add_argument("--start", type=int, default=0)
    ps.add_argument("--frames", type=int, nargs="+", default=None, help="these frames instead")
    pc = sub.add_parser("check", help="sheets of the labelled frames with their boxes")
    pc.add_argument("--labels", type=Path, default=LABELS_PATH, help="label file (default: the committed one)")
    for q in (ps, pc):
        q.add_argument("--per-sheet", type=int, default=16)
        q.add_argument("--scale", type=int, default=5)
        q.add_argument("--cols", type=int, default=4)
        q.add_argument("--out", type=Path, default=None)
    pe = sub.add_parser("eval", help="metrics of ONNX models on the labelled frames")
    pe.add_argument("models", nargs="+", type=Path)
    pe.add_argument("--json", type=Path, default=None)
    pe.add_argument("--h-m", type=float, default=evaluate.H_M)
    pe.add_argument("--threads", type=int, default=1, help="onnxruntime threads (0: its default)")
    pf = sub.add_parser("flight", help="the flight binary's pick (track, gates) on the whole clip, scored on "
                                       "the labelled frames")
    pf.add_argument("models", nargs="+", type=Path)
    pf.add_argument("--json", type=Path, default=None)
    pf.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a config value over config/follower.toml (repeatable; VALUE in TOML, e.g. "
                         "measure.reacquire_after_s=0.0)")
    pm = sub.add_parser("compare", help="where models fire on labelled frames, side by side, as one PNG "
                                        "(default: frames where the first model has a far false positive)")
    pm.add_argument("models", nargs="+", type=Path)
    pm.add_argument("--frames", type=int, nargs="+", default=None, help="these frames instead")
    pm.add_argument("--n", type=int, default=8, help="how many far-FP frames, evenly spread (default 8)")
    pm.add_argument("--h-m", type=float, default=evaluate.H_M)
    pm.add_argument("--out", type=Path, default=None, help="PNG (default out/label/compare.png)")


def run(args: argparse.Namespace) -> int:
    if args.label_cmd in ("sheets", "check"):
        from . import video

        if args.label_cmd == "sheets":
            n = len(video.read_webcam_zip())
            idx, labels, prefix = args.frames or list(range(args.start, n, args.every)), None, "sheet"
        else:
            labels = load_labels(args.labels)
            idx, prefix = list(labels), "check"
        out = args.out or paths.OUT_DIR / "label" / (prefix if args.label_cmd == "check" else "")
        for p in write_sheets(idx, out, prefix, labels, args.per_sheet, args.scale, args.cols):
            print(f"wrote {p}")
        return 0
    if args.label_cmd == "compare":
        from . import video

        w, h = model_size(args.models[0])
        cam = video.read_webcam_zip()
        if args.frames:
            idx = args.frames
        else:
            per = webcam_metrics(args.models[0], args.h_m)["per_frame"]
            far = [int(i) for i, r in per.items() if r.get("far_fp")]
            idx = far[:: max(1, len(far) // max(args.n, 1))][: args.n]
            if not idx:
                print(f"label compare: {args.models[0]} has no far false positive on the labelled frames")
                return 0
        frames = np.stack([cv2.resize(cam[i], (w, h), interpolation=cv2.INTER_LINEAR) for i in idx])
        out = args.out or paths.OUT_DIR / "label" / "compare.png"
        out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), compare_sheet(args.models, frames, args.h_m))
        print(f"wrote {out}: frames {idx}; columns: frame, then per model (" + ", ".join(str(m) for m in args.models)
              + f"): pixels at P >= {args.h_m} in red, P")
        return 0
    if args.label_cmd == "flight":
        flights = []
        from .flightbin import parse_set

        try:
            overrides = parse_set(args.set)
        except ValueError as e:
            print(f"label flight: {e}", file=sys.stderr)
            return 2
        for m in args.models:
            try:
                r = flight_metrics(m, overrides=overrides)
            except FlightError as e:
                print(f"label flight: {m}: {e}", file=sys.stderr)
                return 1
            print(f"{Path(m).name}: flight pick on {r['present']} labelled frames: hit {100 * r['hit_rate']:.1f}% "
                  f"({r['hit']}), wrong {r['wrong']} ({r['far']} far), no fix {r['miss']} "
                  f"[{r['frames_replayed']} frames replayed, blob mode {r['config']['measure.blob']}]")
            flights.append(r)
        _write_results(args.json, flights)
        return 0
    results = []
    for m in args.models:
        r = webcam_metrics(m, args.h_m, threads=args.threads or None)
        print(one_line(r))
        results.append(r)
    _write_results(args.json, results)
    return 0


def _write_results(path: Path | None, models: list[dict]) -> None:
    """The per-model results of `label eval` or `label flight` as one JSON file, if asked for."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"labels": str(LABELS_PATH.relative_to(paths.REPO_ROOT)), "models": models},
                               indent=1) + "\n")
    print(f"wrote {path}")
