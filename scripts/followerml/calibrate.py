"""Blob area gain of an exported model: how much of the leader's silhouette its blob covers.

Range from area (src/localise.rs) assumes the thresholded blob covers the leader's silhouette.
A network marks more or less than that, and by how much depends on the airframe: on the
authors' real quadcopter the shipped network marks the core and leaves the thin arms out (a
blob about 0.6 of the mask), on the project's procedural airframe about the whole silhouette.
The gain

    g = (pixels of the blob) / (pixels of the true mask)

is the median, over frames where the blob that overlaps the mask most exists and the mask has
at least ``min_mask_px`` pixels, of that ratio, measured on one airframe:

- ``procedural_gain``: the procedural airframe (followerml.render, drawn at its physical size
  as the simulator draws it) over scikit-image photographs with moving-clutter items, at poses
  a follower sees (1-5 m, anywhere in the central 70 % of the image, roll and pitch 0.1 rad,
  yaw 0.2 rad, 1 sigma), from a fixed seed that no fixture or training bank uses. This is the
  airframe the default ``[leader]`` section describes (its silhouette_fill, side and top
  areas), which the simulator and the committed clips fly: the export stores it as
  ``follower.blob_area_gain``, the key the flight binary reads. Needs no outside data.
- ``blob_area_gain`` (greenscreen): the authors' real quadcopter on the greenscreen test banks
  (inject.test_spec; seeds that differ from every training bank), stored as
  ``follower.blob_area_gain_greenscreen``. Fly that quadcopter with this gain and its own
  [leader] measurements.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from . import inject

METADATA_KEY = "follower.blob_area_gain"
GREENSCREEN_KEY = "follower.blob_area_gain_greenscreen"
THRESHOLD = 0.85
PROCEDURAL_SEED = 20261215
PROCEDURAL_FRAMES = 600


def frame_gain(heatmap: np.ndarray, mask: np.ndarray, threshold: float = THRESHOLD) -> float | None:
    """Blob / mask pixels for the 8-connected component above threshold that overlaps the mask
    most; None when no component touches the mask. ``mask`` is boolean, or a coverage in [0, 1]
    (its sum is then the silhouette's area in pixels, and pixels at least half covered count
    for the overlap)."""
    covered = mask if mask.dtype == bool else mask >= 0.5
    above = (np.minimum(heatmap, 1.0) >= threshold).astype(np.uint8)
    n, labels = cv2.connectedComponents(above, connectivity=8)
    if n <= 1:
        return None
    overlap = np.bincount(labels[covered], minlength=n)
    overlap[0] = 0
    best = int(overlap.argmax())
    if overlap[best] == 0:
        return None
    return float((labels == best).sum()) / float(mask.sum())


def procedural_frames(n: int, width: int, height: int, seed: int = PROCEDURAL_SEED):
    """Yields (frame uint8 [H, W], coverage float32 [H, W]) of the procedural airframe at a
    follower's poses over photographs with clutter (see the module notes); deterministic:
    rangefit.render_frames with the bounding-box centre in the central 70 % of the image."""
    from . import rangefit

    fr = rangefit.render_frames(n, width, height, seed, extent=0.7, indoor_frac=0.0)
    yield from zip(fr.frames, fr.cover)


def _heatmap_fn(onnx_path: Path | str):
    """onnxruntime on the exported model: (frame uint8 [H, W] -> heatmap [H, W], (W, H))."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    size = (int(inp.shape[3]), int(inp.shape[2]))
    return (lambda frame: sess.run(None, {inp.name: (frame.astype(np.float32) / 255.0)[None, None]})[0][0, 0]), size


def _frame_gains(heatmap_of, frames_and_masks, min_mask_px: int, threshold: float) -> tuple[list[float], int]:
    """The per-frame gains over the frames whose mask has at least ``min_mask_px`` pixels, and
    how many such frames there were."""
    gains, eligible = [], 0
    for frame, mask in frames_and_masks:
        if mask.sum() < min_mask_px:
            continue
        eligible += 1
        g = frame_gain(heatmap_of(frame), mask, threshold)
        if g is not None:
            gains.append(g)
    return gains, eligible


def _summary(gains: list[float], onnx_path: Path | str, where: str, **extra) -> dict:
    if not gains:
        raise RuntimeError(f"{onnx_path}: the model's blob touches {where} on no frame")
    return {"gain": float(np.median(gains)), "frames": len(gains),
            "p25": float(np.quantile(gains, 0.25)), "p75": float(np.quantile(gains, 0.75)), **extra}


def procedural_gain(onnx_path: Path | str, n_frames: int = PROCEDURAL_FRAMES, min_mask_px: int = 6,
                    threshold: float = THRESHOLD, seed: int = PROCEDURAL_SEED) -> dict:
    """The median gain on the procedural airframe at the model's input size, with the
    quartiles, the frames it counts and the fraction of frames where the blob touched the mask."""
    heatmap_of, (w, h) = _heatmap_fn(onnx_path)
    gains, eligible = _frame_gains(heatmap_of, procedural_frames(n_frames, w, h, seed), min_mask_px, threshold)
    return _summary(gains, onnx_path, "the procedural airframe", touched=len(gains) / max(eligible, 1),
                    threshold=threshold, seed=seed, airframe="procedural")


#: The seed of the held-out airframe variants: a stream calibration never draws.
VARIANT_SEED = PROCEDURAL_SEED + 11


def variant_gain(onnx_path: Path | str, n_frames: int = 300, min_mask_px: int = 6,
                 threshold: float = THRESHOLD, seed: int = VARIANT_SEED) -> dict:
    """Issue 15.8: the gain on renders the calibration never saw, of airframe variants
    (render.random_airframe: other arm and propeller sizes and shades), over photographs at the
    calibration's poses, and the same on the calibrated airframe from the same seed; each over
    the gain stored in the file (1.0 is a gain that carries over). An evaluation: never stored."""
    from . import rangefit

    heatmap_of, (w, h) = _heatmap_fn(onnx_path)
    stored = read_gain(onnx_path) or 1.0
    out: dict = {"model": str(onnx_path), "stored_gain": stored, "seed": seed, "threshold": threshold}
    for name, variant in (("calibrated_airframe", False), ("airframe_variants", True)):
        fr = rangefit.render_frames(n_frames, w, h, seed, variant=variant, extent=0.7, indoor_frac=0.0)
        gains, eligible = _frame_gains(heatmap_of, zip(fr.frames, fr.cover), min_mask_px, threshold)
        g = np.asarray(gains) / stored
        out[name] = {"frames": len(gains), "eligible": eligible,
                     "over_stored_median": float(np.median(g)) if len(g) else None,
                     "over_stored_p25": float(np.percentile(g, 25)) if len(g) else None,
                     "over_stored_p75": float(np.percentile(g, 75)) if len(g) else None}
    return out


VARIANTS_HEADING = "## Blob area gain on airframes calibration never saw"


def card_section_variants(r: dict, source: str) -> str:
    """The model card's section on :func:`variant_gain`'s figures (``source``: the JSON file)."""
    def line(name: str, what: str) -> str:
        e = r[name]
        if e["over_stored_median"] is None:
            return f"- {what}: no frame with a blob of {r['threshold']:.2f} or more ({e['eligible']} renders)"
        return (f"- {what}: median {e['over_stored_median']:.3f} (p25 {e['over_stored_p25']:.3f}, "
                f"p75 {e['over_stored_p75']:.3f}) over {e['frames']} of {e['eligible']} renders")

    return (f"{VARIANTS_HEADING}\n\n"
            f"Blob pixels at h_m = {r['threshold']:.2f} over the true silhouette's, divided by the stored gain "
            f"{r['stored_gain']:.3f} (1.0: the gain carries over), on renders from seed {r['seed']}, a stream "
            f"calibration never draws (issue 15.8; `followerml calibrate MODEL --variants {source}`, figures "
            f"in `{source}`):\n\n"
            + line("calibrated_airframe", "the calibrated airframe") + "\n"
            + line("airframe_variants", "airframe variants (other arm and propeller sizes and shades)") + "\n\n"
            "Range from area alone is off by the square root of that ratio on an airframe calibration never "
            "saw: calibrate on the airframe you fly.\n")


def update_card_variants(onnx_path: Path | str, r: dict, source: Path | str) -> Path | None:
    """Puts :func:`card_section_variants` into the model's card (``<stem>.md`` next to it),
    replacing an earlier one, before the range fit's section; None when there is no card."""
    from .export import put_card_section
    from .rangefit import CARD_HEADING

    card = Path(onnx_path).with_suffix(".md")
    if not card.is_file():
        return None
    card.write_text(put_card_section(card.read_text(), VARIANTS_HEADING, card_section_variants(r, str(source)),
                                     before=(CARD_HEADING,)))
    return card


def blob_area_gain(onnx_path: Path | str, n_pairs: int = 200, min_mask_px: int = 6,
                   threshold: float = THRESHOLD) -> dict:
    """The median gain over the 4 greenscreen test banks at the model's input size, with the
    per-block medians and the frame count. Needs the authors' data (the test banks)."""
    heatmap_of, (w, h) = _heatmap_fn(onnx_path)
    gains: list[float] = []
    per_block: dict[str, float | None] = {}
    for block in range(inject.N_FOLDS):
        spec = inject.test_spec(block, n_pairs)
        if (w, h) != (spec.out_w, spec.out_h):
            spec = dataclasses.replace(spec, out_w=w, out_h=h)
        bank = inject.load_or_build(spec, progress=False)
        pairs = ((bank.frames[i, 0], bank.masks[i, 0]) for i in range(len(bank)))
        g_block, _ = _frame_gains(heatmap_of, pairs, min_mask_px, threshold)
        per_block[str(block)] = float(np.median(g_block)) if g_block else None
        gains += g_block
    return _summary(gains, onnx_path, "the mask", per_block=per_block, threshold=threshold,
                    n_pairs_per_block=n_pairs, airframe="greenscreen")


def write_gain(onnx_path: Path | str, gain: float, key: str = METADATA_KEY) -> None:
    """Stores the gain in the file's metadata under ``key`` (replacing an earlier one)."""
    import onnx

    m = onnx.load(str(onnx_path))
    keep = [p for p in m.metadata_props if p.key != key]
    del m.metadata_props[:]
    m.metadata_props.extend(keep)
    entry = m.metadata_props.add()
    entry.key, entry.value = key, f"{gain:.4f}"
    onnx.save(m, str(onnx_path))


def read_gain(onnx_path: Path | str, key: str = METADATA_KEY) -> float | None:
    import onnx

    m = onnx.load(str(onnx_path))
    for p in m.metadata_props:
        if p.key == key:
            return float(p.value)
    return None


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("onnx", help="exported model")
    p.add_argument("--airframe", choices=("procedural", "greenscreen", "both"), default="both",
                   help="which leader to measure on (greenscreen needs the authors' data)")
    p.add_argument("--n-pairs", type=int, default=200, help="greenscreen test pairs per fold block")
    p.add_argument("--n-frames", type=int, default=PROCEDURAL_FRAMES, help="procedural frames")
    p.add_argument("--write", action="store_true", help="store the gains in the file's metadata")
    p.add_argument("--variants", type=Path, metavar="JSON",
                   help="instead: the stored gain on airframe variants calibration never saw, into JSON")


def run(args: argparse.Namespace) -> int:
    if args.variants:
        import json

        r = variant_gain(args.onnx)
        for k in ("calibrated_airframe", "airframe_variants"):
            print(f"{args.onnx}: {k}: blob area over the stored gain, median {r[k]['over_stored_median']:.3f} "
                  f"(p25 {r[k]['over_stored_p25']:.3f}, p75 {r[k]['over_stored_p75']:.3f}, {r[k]['frames']} frames)")
        doc = json.loads(args.variants.read_text()) if args.variants.is_file() else {}
        doc[Path(args.onnx).name] = r
        args.variants.write_text(json.dumps(doc, indent=1) + "\n")
        if card := update_card_variants(args.onnx, r, args.variants):
            print(f"model card: {card}")
        return 0
    todo = []
    if args.airframe in ("procedural", "both"):
        todo.append(("procedural airframe", METADATA_KEY, lambda: procedural_gain(args.onnx, args.n_frames)))
    if args.airframe in ("greenscreen", "both"):
        todo.append(("greenscreen (real quadcopter)", GREENSCREEN_KEY, lambda: blob_area_gain(args.onnx, args.n_pairs)))
    for what, key, measure in todo:
        r = measure()
        print(f"{args.onnx}: {what} blob area gain {r['gain']:.3f} (p25 {r['p25']:.3f}, p75 {r['p75']:.3f}, "
              f"{r['frames']} frames)")
        if args.write:
            write_gain(args.onnx, r["gain"], key)
            print(f"stored as {key} in {args.onnx}")
    return 0
