"""Fixtures for the Rust side: the replay clip with ground truth, and golden heatmap frames.

Both are made from the procedural renderer and scikit-image photographs only: no pixel of the
authors' footage goes into the repository.

- ``tests/fixtures/replay_clip.y4m``: mono Y4M, 96x72, 24 fps, 6 s. The leader flies a smooth
  path 1-4 m away over a panning photograph with clutter (a ground robot, passing blobs), and is
  absent for 1.5 s in the middle. ``replay_clip_truth.jsonl`` holds, per frame,
  ``{"frame", "t", "visible", "leader_cam_m"}`` (contract format; leader_cam_m is the bbox
  centre in the camera frame, null when absent).
- ``tests/fixtures/golden/``: frames of that clip as P5 PGM plus the shipped model's heatmap
  computed by onnxruntime (raw little-endian f32, 72*96, row-major) and ``index.json``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np

from . import backgrounds, clutter, paths, render, y4m
from .camera import Camera

FPS = 24
DURATION_S = 6.0
ABSENT_S = (2.25, 3.75)  # the leader is absent in this time window
W, H = 96, 72
WORK_W, WORK_H = 320, 240
GOLDEN_FRAMES = (0, 12, 30, 48, 60, 100, 120, 140)


def leader_pose(t: float) -> render.Pose:
    """The smooth flight path: range 1-4 m, lateral and vertical sway, gentle attitude."""
    z = 2.5 + 1.4 * math.sin(2 * math.pi * t / 6.0 + 0.3)
    x = 0.2 * z * math.sin(2 * math.pi * t / 4.0)
    y = 0.15 * z * math.sin(2 * math.pi * t / 3.0 + 1.0)
    return render.Pose((x, y, z), roll=0.12 * math.sin(2 * math.pi * t / 2.5),
                       pitch=0.08 * math.sin(2 * math.pi * t / 3.5), yaw=0.3 * math.sin(2 * math.pi * t / 5))


def in_view(pose: render.Pose, cam: Camera) -> bool:
    u, v = cam.project(np.array(pose.position))
    return 0 <= u < cam.width and 0 <= v < cam.height and pose.position[2] > 0


def make_clip() -> tuple[np.ndarray, list[dict]]:
    """Frames uint8 [N, 72, 96] and the truth records."""
    n = int(round(FPS * DURATION_S))
    photo = backgrounds.photos()[backgrounds.PHOTO_NAMES.index("coffee")]
    h, w = photo.shape
    scale = 0.7 * min(w / WORK_W, h / WORK_H)
    pan = backgrounds.PhotoPan(photo, (w * 0.35, h * 0.5), (w * 0.3 / n, 0.0), scale, 1.0, 0.0, 0.0, False)
    cam = Camera(WORK_W, WORK_H)
    af = render.Airframe()
    parts = render.build_parts(af)
    robot = clutter.Robot(20.0, 200.0, 2.0, 0.0, 50.0, 0.15, 0.05)
    rng = np.random.default_rng(12345)
    blobs = {int(k): clutter.Blob(float(rng.uniform(20, 300)), float(rng.uniform(20, 220)),
                                  float(rng.uniform(5, 20)), float(rng.uniform(4, 12)),
                                  float(rng.uniform(0, 3)), float(rng.choice([0.05, 0.95])), int(k))
             for k in rng.choice(n, size=12, replace=False)}
    frames, truth = [], []
    for i in range(n):
        t = i / FPS
        img = pan(i).astype(np.float32) / 255.0
        robot.draw(img, i)
        if i in blobs:
            blobs[i].draw(img, i)
        present = not (ABSENT_S[0] <= t < ABSENT_S[1])
        pose = leader_pose(t)
        if present:
            # At its physical size (edge inset 0.5, as the simulator draws it), so that the
            # silhouette matches leader.silhouette_fill and the truth ranges.
            img = render.render(pose, cam, af, supersample=2, parts=parts, edge_inset_px=0.5).over(img)
        small = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
        frames.append(np.clip(np.round(small * 255), 0, 255).astype(np.uint8))
        visible = present and in_view(pose, cam)
        truth.append({"frame": i, "t": round(t, 6), "visible": bool(visible),
                      "leader_cam_m": [round(float(c), 6) for c in pose.position] if present else None})
    return np.stack(frames), truth


def write_y4m(path: Path, frames: np.ndarray, fps: int = FPS) -> None:
    y4m.write_mono(path, frames, fps)


def read_y4m(path: Path) -> tuple[np.ndarray, dict]:
    """The clip's luma planes, stacked, and its header fields."""
    fields, it = y4m.read(path)
    return np.stack(list(it)), fields


def write_pgm(path: Path, img: np.ndarray) -> None:
    h, w = img.shape
    with open(path, "wb") as f:
        f.write(f"P5\n{w} {h}\n255\n".encode())
        f.write(np.ascontiguousarray(img, np.uint8).tobytes())


def read_pgm(path: Path) -> np.ndarray:
    data = Path(path).read_bytes()
    parts = data.split(maxsplit=4)
    if parts[0] != b"P5":
        raise ValueError("not a binary PGM")
    w, h = int(parts[1]), int(parts[2])
    return np.frombuffer(parts[4][:w * h], np.uint8).reshape(h, w)


def write_clip(out_dir: Path) -> tuple[Path, Path]:
    frames, truth = make_clip()
    out_dir.mkdir(parents=True, exist_ok=True)
    y4m = out_dir / "replay_clip.y4m"
    write_y4m(y4m, frames)
    tj = out_dir / "replay_clip_truth.jsonl"
    tj.write_text("".join(json.dumps(r) + "\n" for r in truth))
    return y4m, tj


RESIZED_GOLDEN = "frame_320x240"
GOLDEN_RESIZE_SEED = 77


def write_golden(model: Path, clip: Path, out_dir: Path) -> Path:
    import onnxruntime as ort

    from .export import sha256

    frames, _ = read_y4m(clip)
    out_dir.mkdir(parents=True, exist_ok=True)
    sess = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    names = []
    for k, fi in enumerate(GOLDEN_FRAMES):
        name = f"frame_{k:02d}"
        write_pgm(out_dir / f"{name}.pgm", frames[fi])
        x = (frames[fi].astype(np.float32) / 255.0)[None, None]
        hm = sess.run(["heatmap"], {"frame": x})[0].astype("<f4").reshape(H, W)
        (out_dir / f"{name}.heatmap.f32").write_bytes(hm.tobytes())
        names.append(name)
    # One full-size camera frame (320x240, the simulator's working size), so the parity test
    # also covers the binary's area resize: Python resizes with cv2's INTER_AREA, Rust with its
    # own AreaResizer, then both run the model.
    from .calibrate import procedural_frames

    big, _ = next(procedural_frames(1, 320, 240, seed=GOLDEN_RESIZE_SEED))
    write_pgm(out_dir / f"{RESIZED_GOLDEN}.pgm", big)
    x = cv2.resize(big.astype(np.float32) / 255.0, (W, H), interpolation=cv2.INTER_AREA)[None, None]
    hm = sess.run(["heatmap"], {"frame": x})[0].astype("<f4").reshape(H, W)
    (out_dir / f"{RESIZED_GOLDEN}.heatmap.f32").write_bytes(hm.tobytes())
    names.append(RESIZED_GOLDEN)
    try:
        rel = str(Path(model).resolve().relative_to(paths.REPO_ROOT))
    except ValueError:
        rel = str(model)
    idx = {"model": rel, "model_sha256": sha256(model), "frames": names,
           "source_clip": "tests/fixtures/replay_clip.y4m", "source_frames": list(GOLDEN_FRAMES)}
    p = out_dir / "index.json"
    p.write_text(json.dumps(idx, indent=2) + "\n")
    return p


def run(args: argparse.Namespace) -> int:
    clip = paths.FIXTURES_DIR / "replay_clip.y4m"
    if not args.no_clip:
        y4m, tj = write_clip(paths.FIXTURES_DIR)
        print(f"wrote {y4m} ({y4m.stat().st_size} bytes) and {tj}")
    if args.golden_model:
        p = write_golden(Path(args.golden_model), clip, paths.FIXTURES_DIR / "golden")
        print(f"wrote {p}")
    return 0
