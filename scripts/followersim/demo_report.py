"""How good a replay was: the report at the end of ``scripts/demo.sh``.

    PYTHONPATH=scripts .venv/bin/python -m followersim.demo_report \\
        --telemetry out/demo/telemetry.jsonl --truth tests/fixtures/sample_flight_truth.jsonl \\
        [--overlay out/demo/overlay.y4m] [--config config/follower.toml] [--out-dir out/demo]

Reads the binary's telemetry (``follower replay --telemetry``: one JSON object per frame) and
the clip's ground truth (one ``{"frame", "t", "visible", "leader_cam_m"}`` object per frame,
camera frame), matches them by frame index (their times must agree to a tenth of a frame), and
prints the detection rate on the frames where the leader is in view, the localisation error of
the raw fixes (``leader_cam_m`` of the frames whose fix reached the filter) and of the filtered
track (``leader_body_m``, against the truth moved into the body frame with the configuration's
camera mounting), in centimetres. It writes, for a person to open:

- ``position.png``: estimated against true leader position over time, body frame (x forward,
  y right, z down): truth as a line, raw fixes as dots, the track as a line;
- from the overlay video, when given: ``overlay.gif`` (every other frame, so about 1-2 MB for
  the bundled clip) and ``overlay_frames.png``, a contact sheet of 12 frames.

Needs numpy, matplotlib and pillow only (``scripts/requirements-replay.txt``): no torch, and
nothing from followerml, so the demo's replay-only venv runs it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from followerml import forward

REPO = Path(__file__).resolve().parents[2]
PAPER_LOCALISATION_MEAN_CM = 18.0  # Dunn and Tron, the mean localisation error they report


# --- frames -----------------------------------------------------------------------------------

# Body-from-camera rotation, as the binary builds it (``config::mount_rotation``).
mount_rotation = forward.mount_rotation


def camera_mount(config: Path | None) -> tuple[np.ndarray, np.ndarray]:
    """(R_body_from_camera, offset_body_m) from the ``[camera]`` table of a follower config;
    the defaults (forward camera at the body origin) without one."""
    cam: dict[str, Any] = {}
    if config is not None and config.is_file():
        with open(config, "rb") as fh:
            cam = tomllib.load(fh).get("camera", {})
    r = mount_rotation(*(math.radians(float(cam.get(f"mount_{k}_deg", 0.0))) for k in ("roll", "pitch", "yaw")))
    return r, np.asarray(cam.get("offset_body_m", [0.0, 0.0, 0.0]), float)


# --- evaluation -------------------------------------------------------------------------------

def read_jsonl(path: Path) -> list[dict[str, Any]]:
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]


@dataclass
class Evaluation:
    frames: int
    duration_s: float
    fps: float
    visible: int                 # frames with the leader in view (truth)
    detected_visible: int        # ... of them, with a fix that reached the filter
    detected_hidden: int         # fixes while the leader was out of view (false fixes)
    raw_err_m: np.ndarray        # per raw fix with the leader in view, metres
    raw_range_ratio: np.ndarray  # ... its camera-z over the true one (range from area)
    raw_lateral_m: np.ndarray    # ... its camera-x, y error at that (bearing), metres
    track_err_m: np.ndarray      # per frame with a track and the leader in view, metres
    track_states: dict[str, int]
    # Per-frame series for the plot, body frame, NaN where undefined.
    t: np.ndarray = field(repr=False)
    truth_body: np.ndarray = field(repr=False)
    raw_body: np.ndarray = field(repr=False)
    track_body: np.ndarray = field(repr=False)

    @property
    def detection_rate(self) -> float:
        return self.detected_visible / self.visible if self.visible else math.nan


def evaluate(telemetry: list[dict[str, Any]], truth: list[dict[str, Any]],
             r_bc: np.ndarray | None = None, t_b: np.ndarray | None = None) -> Evaluation:
    """Matches telemetry to truth by frame index and measures the replay against it."""
    r_bc = mount_rotation(0.0, 0.0, 0.0) if r_bc is None else r_bc
    t_b = np.zeros(3) if t_b is None else t_b
    by_frame = {int(x["frame"]): x for x in truth}
    n = len(telemetry)
    if n == 0:
        raise ValueError("the telemetry has no frames")
    ts = np.array([float(r["t"]) for r in telemetry])
    dt = float(np.median(np.diff(ts))) if n > 1 else 1.0 / 30.0
    t = np.full(n, math.nan)
    truth_body, raw_body, track_body = (np.full((n, 3), math.nan) for _ in range(3))
    raw_err: list[float] = []
    ratio: list[float] = []
    lateral: list[float] = []
    track_err: list[float] = []
    visible = det_vis = det_hid = 0
    states: dict[str, int] = {}
    for i, rec in enumerate(telemetry):
        k = int(rec["frame"])
        tr = by_frame.get(k)
        if tr is None:
            raise ValueError(f"telemetry frame {k} has no line in the truth file")
        if abs(float(tr["t"]) - float(rec["t"])) > 0.1 * dt:
            raise ValueError(f"frame {k}: telemetry t = {rec['t']} s but truth t = {tr['t']} s: not the same clip?")
        t[i] = float(rec["t"])
        state = rec.get("track") or "none"
        states[state] = states.get(state, 0) + 1
        seen = bool(tr["visible"]) and tr.get("leader_cam_m") is not None
        true_cam = np.asarray(tr["leader_cam_m"], float) if seen else None
        if true_cam is not None:
            truth_body[i] = r_bc @ true_cam + t_b
        fix = rec.get("leader_cam_m") if rec.get("detected") else None
        if fix is not None:
            raw_body[i] = r_bc @ np.asarray(fix, float) + t_b
        if seen:
            visible += 1
            if fix is not None:
                det_vis += 1
                e = np.asarray(fix, float) - true_cam
                raw_err.append(float(np.linalg.norm(e)))
                ratio.append(float(fix[2] / true_cam[2]))
                lateral.append(float(np.hypot(e[0], e[1])))
        elif rec.get("detected"):
            det_hid += 1
        if rec.get("leader_body_m") is not None:
            track_body[i] = np.asarray(rec["leader_body_m"], float)
            if seen:
                track_err.append(float(np.linalg.norm(track_body[i] - truth_body[i])))
    return Evaluation(frames=n, duration_s=n * dt, fps=1.0 / dt, visible=visible, detected_visible=det_vis,
                      detected_hidden=det_hid, raw_err_m=np.array(raw_err), raw_range_ratio=np.array(ratio),
                      raw_lateral_m=np.array(lateral), track_err_m=np.array(track_err),
                      track_states=states, t=t, truth_body=truth_body, raw_body=raw_body, track_body=track_body)


def _cm(errs: np.ndarray) -> str:
    if errs.size == 0:
        return "none to measure"
    return f"median {100 * float(np.median(errs)):.1f} cm, mean {100 * float(np.mean(errs)):.1f} cm"


def _median(v: np.ndarray) -> float:
    return float(np.median(v)) if v.size else math.nan


def _ratio(r: np.ndarray) -> str:
    if r.size == 0:
        return "none to measure"
    return f"{_median(r):.2f}x the true one (median; error median {100 * _median(np.abs(r - 1)):.0f} %)"


def report_lines(ev: Evaluation, written: list[Path], video: str = "") -> list[str]:
    states = ", ".join(f"{k} {v}" for k, v in sorted(ev.track_states.items(), key=lambda kv: -kv[1]))
    src = f" of {video}" if video else ""
    lines = [
        f"demo report: {ev.frames} frames, {ev.duration_s:.1f} s{src} at {ev.fps:.0f} fps",
        f"  detection:       {ev.detected_visible} of {ev.visible} frames with the leader in view "
        f"({100 * ev.detection_rate:.1f} %); {ev.detected_hidden} fixes while it was out of view",
        f"  raw fixes:       localisation error {_cm(ev.raw_err_m)} ({ev.raw_err_m.size} fixes)",
        f"                   range {_ratio(ev.raw_range_ratio)}, lateral (camera x, y) median "
        f"{100 * _median(ev.raw_lateral_m):.1f} cm",
        f"  filtered track:  localisation error {_cm(ev.track_err_m)} ({ev.track_err_m.size} frames in view)",
        f"  (the paper: {PAPER_LOCALISATION_MEAN_CM:.0f} cm mean localisation error; track states: {states})",
    ]
    if written:
        lines.append("  wrote:")
        for p in written:
            size = p.stat().st_size
            lines.append(f"    {_rel(p)}  ({size / 1e6:.1f} MB)" if size >= 100_000 else f"    {_rel(p)}  ({size / 1e3:.0f} kB)")
    return lines


def _rel(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


# --- the overlay video ------------------------------------------------------------------------

def read_y4m_rgb(path: Path) -> tuple[dict[str, str], Iterator[np.ndarray]]:
    """Header fields and an iterator over RGB frames (uint8, H x W x 3) of a Y4M file: mono,
    4:2:0 (``C420jpeg`` full range; the other 4:2:0 tags as BT.601 video range) or 4:4:4
    (planes from ``followerml.y4m.read_planes``: the overlay's heatmap tint is in the chroma)."""
    from followerml.y4m import read_planes

    fields, planes = read_planes(path, truncated_ok=True)
    cs = fields.get("C", "420jpeg")
    full_range = cs in ("mono", "420jpeg")

    def frames() -> Iterator[np.ndarray]:
        for y8, u8, v8 in planes:
            h, w = y8.shape
            y = y8.astype(np.float32)
            if u8 is None or v8 is None:
                u = v = np.zeros((h, w), np.float32)
            else:
                u, v = u8.astype(np.float32) - 128, v8.astype(np.float32) - 128
                if u.shape != (h, w):
                    u = np.repeat(np.repeat(u, 2, 0), 2, 1)[:h, :w]
                    v = np.repeat(np.repeat(v, 2, 0), 2, 1)[:h, :w]
            if not full_range:
                y, u, v = (y - 16) * (255 / 219), u * (255 / 224), v * (255 / 224)
            rgb = np.stack([y + 1.402 * v, y - 0.344136 * u - 0.714136 * v, y + 1.772 * u], axis=-1)
            yield np.clip(np.rint(rgb), 0, 255).astype(np.uint8)

    return fields, frames()


def write_gif(frames: list[np.ndarray], path: Path, fps: float, every: int = 2) -> None:
    """An animated GIF of every ``every``-th frame at real-time speed, one shared palette."""
    from PIL import Image

    picked = frames[::every]
    # One palette for the whole clip, from a mosaic of a few frames (no flicker, smaller file).
    sample = np.concatenate(picked[:: max(1, len(picked) // 8)], axis=0)
    pal = Image.fromarray(sample).quantize(colors=128, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    images = [Image.fromarray(f).quantize(palette=pal, dither=Image.Dither.NONE) for f in picked]
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 * every / fps), loop=0)


def write_contact_sheet(frames: list[np.ndarray], telemetry: list[dict[str, Any]], path: Path, n: int = 12,
                        cols: int = 4) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = np.unique(np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int))
    rows = math.ceil(len(idx) / cols)
    h, w = frames[0].shape[:2]
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 2.6, rows * 2.6 * h / w + rows * 0.35), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, i in zip(axes.flat, idx):
        ax.imshow(frames[i], interpolation="nearest")
        rec = telemetry[i] if i < len(telemetry) else {}
        ax.set_title(f"frame {i}, {rec.get('t', i / 30):.2f} s: {rec.get('track', '?')}", fontsize=8)
    fig.suptitle("overlay: red = the network's heatmap, white cross = centroid, green square = track", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_positions(ev: Evaluation, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    hidden = np.isnan(ev.truth_body[:, 0])
    names = ("x forward (range)", "y right", "z down")
    for k, ax in enumerate(axes):
        ax.plot(ev.t, ev.truth_body[:, k], color="black", lw=1.8, label="truth")
        ax.plot(ev.t, ev.track_body[:, k], color="tab:green", lw=1.4, label="filtered track")
        ax.plot(ev.t, ev.raw_body[:, k], ".", color="tab:blue", ms=3.5, alpha=0.7, label="raw fixes")
        # Shade the frames where the leader is out of view.
        start = None
        for i, hid in enumerate(list(hidden) + [False]):
            if hid and start is None:
                start = i
            elif not hid and start is not None:
                t0 = ev.t[start] - 0.5 / ev.fps
                t1 = ev.t[i - 1] + 0.5 / ev.fps
                ax.axvspan(t0, t1, color="0.85", lw=0, label="leader out of view" if start == np.argmax(hidden) else None)
                start = None
        ax.set_ylabel(f"{names[k]}, m")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8, ncol=4)
    axes[-1].set_xlabel("time, s")
    fig.suptitle(f"leader position, body frame: raw fixes {_cm(ev.raw_err_m)}; track {_cm(ev.track_err_m)}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --- command line -----------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="demo_report", description=__doc__.split("\n\n")[0])
    ap.add_argument("--telemetry", type=Path, required=True, help="follower replay --telemetry output")
    ap.add_argument("--truth", type=Path, default=REPO / "tests/fixtures/sample_flight_truth.jsonl")
    ap.add_argument("--overlay", type=Path, help="follower replay --overlay output (for the GIF and contact sheet)")
    ap.add_argument("--config", type=Path, default=REPO / "config/follower.toml",
                    help="the config the replay used (for the camera mounting)")
    ap.add_argument("--out-dir", type=Path, default=None, help="where to write the pictures (default: the telemetry's folder)")
    ap.add_argument("--video", default="", help="the replayed video's name, for the first line")
    a = ap.parse_args(argv)
    out = a.out_dir or a.telemetry.parent
    out.mkdir(parents=True, exist_ok=True)
    try:
        telemetry, truth = read_jsonl(a.telemetry), read_jsonl(a.truth)
        r_bc, t_b = camera_mount(a.config)
        ev = evaluate(telemetry, truth, r_bc, t_b)
    except (OSError, ValueError, KeyError) as e:
        print(f"demo_report: {e}", file=sys.stderr)
        return 1
    written: list[Path] = []
    if a.overlay is not None:
        _, it = read_y4m_rgb(a.overlay)
        frames = list(it)
        if frames:
            write_gif(frames, out / "overlay.gif", ev.fps)
            write_contact_sheet(frames, telemetry, out / "overlay_frames.png")
            written += [out / "overlay.gif", out / "overlay_frames.png"]
    plot_positions(ev, out / "position.png")
    written.append(out / "position.png")
    written += [a.telemetry] + ([a.overlay] if a.overlay is not None else [])
    print("\n".join(report_lines(ev, written, a.video)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
