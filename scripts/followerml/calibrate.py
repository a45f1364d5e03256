"""Blob area gain of an exported model: how much of the real quadcopter its blob covers.

Range from area (src/localise.rs) assumes the thresholded blob covers the leader's silhouette.
A network marks more or less than that: this one, trained with the paper's losses, marks the
quadcopter's core and leaves its thin arms out, so its blob is about half the silhouette, and
the range from area comes out ~sqrt(2) too long. The gain

    g = (pixels of the blob) / (pixels of the true mask)

is measured on the greenscreen test banks (the authors' real quadcopter injected with known
masks, inject.test_spec; the seeds differ from every training bank), frame by frame, over the
frames where the blob that overlaps the mask most exists and the mask has at least
``min_mask_px`` pixels; the median over all frames is the model's gain. The export stores it
in the ONNX file's metadata (``follower.blob_area_gain``), where the flight binary reads it.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from . import inject

METADATA_KEY = "follower.blob_area_gain"
THRESHOLD = 0.85


def frame_gain(heatmap: np.ndarray, mask: np.ndarray, threshold: float = THRESHOLD) -> float | None:
    """Blob / mask pixels for the 8-connected component above threshold that overlaps the mask
    most; None when no component touches the mask."""
    above = (np.minimum(heatmap, 1.0) >= threshold).astype(np.uint8)
    n, labels = cv2.connectedComponents(above, connectivity=8)
    if n <= 1:
        return None
    overlap = np.bincount(labels[mask], minlength=n)
    overlap[0] = 0
    best = int(overlap.argmax())
    if overlap[best] == 0:
        return None
    return float((labels == best).sum()) / float(mask.sum())


def blob_area_gain(onnx_path: Path | str, n_pairs: int = 200, min_mask_px: int = 6,
                   threshold: float = THRESHOLD) -> dict:
    """The median gain over the 4 greenscreen test banks at the model's input size, with the
    per-block medians and the frame count. Needs the authors' data (the test banks)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    shape = sess.get_inputs()[0].shape
    h, w = int(shape[2]), int(shape[3])
    gains: list[float] = []
    per_block: dict[str, float | None] = {}
    for block in range(inject.N_FOLDS):
        spec = inject.test_spec(block, n_pairs)
        if (w, h) != (spec.out_w, spec.out_h):
            spec = dataclasses.replace(spec, out_w=w, out_h=h)
        bank = inject.load_or_build(spec, progress=False)
        g_block = []
        for i in range(len(bank)):
            mask = bank.masks[i, 0]
            if mask.sum() < min_mask_px:
                continue
            x = bank.frames[i, 0].astype(np.float32)[None, None] / 255.0
            heat = sess.run(None, {sess.get_inputs()[0].name: x})[0][0, 0]
            g = frame_gain(heat, mask, threshold)
            if g is not None:
                g_block.append(g)
        per_block[str(block)] = float(np.median(g_block)) if g_block else None
        gains += g_block
    if not gains:
        raise RuntimeError(f"{onnx_path}: the model's blob touches the mask on no test frame")
    return {"gain": float(np.median(gains)), "frames": len(gains), "per_block": per_block,
            "p25": float(np.quantile(gains, 0.25)), "p75": float(np.quantile(gains, 0.75)),
            "threshold": threshold, "n_pairs_per_block": n_pairs}


def write_gain(onnx_path: Path | str, gain: float) -> None:
    """Stores the gain in the file's metadata (replacing an earlier one)."""
    import onnx

    m = onnx.load(str(onnx_path))
    keep = [p for p in m.metadata_props if p.key != METADATA_KEY]
    del m.metadata_props[:]
    m.metadata_props.extend(keep)
    entry = m.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, f"{gain:.4f}"
    onnx.save(m, str(onnx_path))


def read_gain(onnx_path: Path | str) -> float | None:
    import onnx

    m = onnx.load(str(onnx_path))
    for p in m.metadata_props:
        if p.key == METADATA_KEY:
            return float(p.value)
    return None


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("onnx", help="exported model")
    p.add_argument("--n-pairs", type=int, default=200, help="test pairs per fold block")
    p.add_argument("--write", action="store_true", help="store the gain in the file's metadata")


def run(args: argparse.Namespace) -> int:
    r = blob_area_gain(args.onnx, args.n_pairs)
    print(f"{args.onnx}: blob area gain {r['gain']:.3f} (p25 {r['p25']:.3f}, p75 {r['p75']:.3f}, "
          f"{r['frames']} frames; per block {r['per_block']})")
    if args.write:
        write_gain(args.onnx, r["gain"])
        print(f"stored as {METADATA_KEY} in {args.onnx}")
    return 0
