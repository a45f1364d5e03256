"""Evaluation: pixel precision/recall on held-out test banks, and the webcam strip.

Entry points (all small so the phase-2 sweep can be scripted around them):
- :func:`heatmaps` runs a torch model or an ONNX file over frames;
- :func:`pixel_histograms` accumulates P = min(H, 1) histograms of target, background and
  "far" background pixels (more than ``FAR_PX`` px from the target mask: the detections that
  break the flight), plus per-frame far-false-positive counts at h_m;
- :func:`pr_curve` turns summed histograms into precision/recall over thresholds;
- :func:`evaluate_runs` evaluates run folders (each on the test bank of the fold it held out),
  sums the histograms of runs with the same w_s, and writes JSON and a Fig. 6-like plot;
- :func:`webcam_strip` writes frames of the real webcam clip with each model's heatmap.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import torch

from . import inject, paths

N_BINS = 1000
H_M = 0.85
FAR_PX = 10.0
RECALL_LEVELS = (0.1, 0.2, 0.3, 0.5, 0.7, 0.8, 0.9)


def heatmaps(model: torch.nn.Module | str | Path, frames: np.ndarray, batch: int = 256,
             threads: int | None = None) -> np.ndarray:
    """P = min(H, 1) for uint8 frames [N, H, W] -> float32 [N, H, W].

    threads: onnxruntime intra-op threads for an ONNX file (None: its default; torch models use
    torch's global setting).
    """
    out = []
    if isinstance(model, (str, Path)):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
        sess = ort.InferenceSession(str(model), sess_options=opts, providers=["CPUExecutionProvider"])
        for f in frames:
            x = (f.astype(np.float32) / 255.0)[None, None]
            out.append(sess.run(["heatmap"], {"frame": x})[0][0, 0])
        return np.minimum(np.stack(out), 1.0)
    model.eval()
    with torch.no_grad():
        for i in range(0, len(frames), batch):
            x = torch.from_numpy(frames[i:i + batch]).float().div_(255.0)[:, None]
            out.append(torch.clamp(model(x), max=1.0)[:, 0].numpy())
    return np.concatenate(out)


def far_masks(masks: np.ndarray, far_px: float = FAR_PX) -> np.ndarray:
    """Background pixels more than far_px from any target pixel (all background if no target)."""
    out = np.empty_like(masks)
    for i, m in enumerate(masks):
        if not m.any():
            out[i] = True
            continue
        d = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 5)
        out[i] = d > far_px
    return out


def pixel_histograms(p: np.ndarray, masks: np.ndarray) -> dict:
    """Histograms (N_BINS over [0, 1]) of P over target / background / far background pixels."""
    edges = np.linspace(0.0, 1.0, N_BINS + 1)
    far = far_masks(masks)
    k = int(round(H_M * N_BINS))
    q = np.minimum((p * N_BINS).astype(np.int64), N_BINS - 1)  # bin k holds [k, k+1)/N_BINS
    far_fp_per_frame = ((q >= k) & far).reshape(len(p), -1).sum(1)
    # A frame has a far false positive at threshold edges[j] when its highest far bin is >= j.
    far_top = np.where(far, q, -1).reshape(len(p), -1).max(1)
    return {
        "frames_far_top_bin": np.bincount(far_top[far_top >= 0], minlength=N_BINS),
        "target": np.bincount(q[masks], minlength=N_BINS),
        "background": np.bincount(q[~masks], minlength=N_BINS),
        "far": np.bincount(q[far], minlength=N_BINS),
        "frames": int(len(p)),
        "frames_with_far_fp_at_hm": int((far_fp_per_frame > 0).sum()),
        "edges": edges,
    }


def pr_curve(h: dict) -> dict:
    """Precision, recall and FP counts at every threshold edges[k], k = 0..N_BINS-1."""
    tp = np.cumsum(h["target"][::-1])[::-1].astype(np.float64)
    fp = np.cumsum(h["background"][::-1])[::-1].astype(np.float64)
    far = np.cumsum(h["far"][::-1])[::-1].astype(np.float64)
    n_t = max(1.0, float(h["target"].sum()))
    recall = tp / n_t
    precision = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)
    frames_far = np.cumsum(h["frames_far_top_bin"][::-1])[::-1].astype(np.float64)
    return {"threshold": h["edges"][:-1], "recall": recall, "precision": precision, "fp": fp,
            "far_fp": far, "frames_with_far_fp": frames_far}


def at_equal_recall(c: dict, r: float) -> dict | None:
    """Precision, far false positives (pixels and frames) and threshold at recall exactly ``r``,
    interpolated linearly between the two thresholds whose recalls bracket it; None when the
    curve never reaches ``r`` (a model whose recall saturates below it cannot be compared there).
    Threshold 0 is left out: there every pixel fires, P = 0 included, so its recall of 1 is no
    operating point, and interpolating towards it would compare a curve where it has ended."""
    c = {k: v[1:] for k, v in c.items()}
    rec = c["recall"]  # non-increasing in the threshold
    if not (rec.min() <= r <= rec.max()):
        return None
    j = int(np.nonzero(rec >= r)[0].max())  # last threshold still at or above r
    if j + 1 >= len(rec) or rec[j] == r or rec[j] == rec[j + 1]:
        a = 0.0
    else:
        a = (rec[j] - r) / (rec[j] - rec[j + 1])
    def lerp(key: str) -> float:
        v = c[key]
        return float(v[j] + a * (v[min(j + 1, len(v) - 1)] - v[j]))
    return {"recall": r, "threshold": lerp("threshold"), "precision": lerp("precision"),
            "far_fp_pixels": lerp("far_fp"), "frames_with_far_fp": lerp("frames_with_far_fp")}


def summarise(h: dict) -> dict:
    c = pr_curve(h)
    k = int(round(H_M * N_BINS))
    at_recall = {}
    for r in RECALL_LEVELS:
        ok = np.nonzero(c["recall"] >= r)[0]
        if len(ok) == 0:
            at_recall[str(r)] = None
            continue
        j = int(ok.max())  # highest threshold that still reaches recall r
        at_recall[str(r)] = {"threshold": float(c["threshold"][j]), "precision": float(c["precision"][j]),
                             "fp_pixels": int(c["fp"][j]), "far_fp_pixels": int(c["far_fp"][j])}
    step = max(1, N_BINS // 100)
    prec, rec = float(c["precision"][k]), float(c["recall"][k])
    f1 = 2 * c["precision"] * c["recall"] / np.maximum(c["precision"] + c["recall"], 1e-12)
    best = 1 + int(np.argmax(f1[1:]))  # threshold 0 is no operating point (see "curve")
    return {
        # The curve's highest F1 and where: how far h_m = 0.85 is from the model's own best.
        "best_f1": {"threshold": float(c["threshold"][best]), "f1": float(f1[best]),
                    "precision": float(c["precision"][best]), "recall": float(c["recall"][best])},
        "equal_recall": {str(r): at_equal_recall(c, r) for r in RECALL_LEVELS},
        "pixels": {"target": int(h["target"].sum()), "background": int(h["background"].sum()),
                   "far_background": int(h["far"].sum())},
        "frames": h["frames"],
        "at_h_m": {"threshold": H_M, "precision": prec, "recall": rec,
                   "f1": 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0,
                   "fp_pixels": int(c["fp"][k]), "far_fp_pixels": int(c["far_fp"][k]),
                   "frames_with_far_fp": h["frames_with_far_fp_at_hm"]},
        "at_recall": at_recall,
        # From the first positive threshold: at 0 every pixel fires (P = 0 included), which is
        # no operating point and would draw the curve on to recall 1.
        "curve": {"threshold": c["threshold"][1::step].round(4).tolist(),
                  "precision": c["precision"][1::step].round(6).tolist(),
                  "recall": c["recall"][1::step].round(6).tolist(),
                  "far_fp_per_frame": (c["far_fp"][1::step] / max(1, h["frames"])).round(4).tolist()},
    }


def add_hist(a: dict | None, b: dict) -> dict:
    if a is None:
        return dict(b)
    out = dict(a)
    for key in ("target", "background", "far", "frames_far_top_bin"):
        out[key] = a[key] + b[key]
    out["frames"] = a["frames"] + b["frames"]
    out["frames_with_far_fp_at_hm"] = a["frames_with_far_fp_at_hm"] + b["frames_with_far_fp_at_hm"]
    return out


def evaluate_runs(runs: list[Path], out_json: Path, plot: Path | None = None,
                  test_pairs: int = 2000, webcam: bool = False, note: str | None = None) -> dict:
    """Evaluate run folders (final.pt, else the checkpoint.pt of a run still training) on the
    test bank of their held-out fold (all four blocks for a run that held none out: in-training
    figures, marked ``held_out: false``); group by w_s. ``webcam``: also the labelled webcam set
    (``labels.webcam_metrics``) for every run."""
    from .train import load_final

    groups: dict[str, dict | None] = defaultdict(lambda: None)
    per_run = {}
    for run in runs:
        weights = Path(run) / "final.pt"
        if not weights.is_file() and (Path(run) / "checkpoint.pt").is_file():
            weights = Path(run) / "checkpoint.pt"  # a run still training: its latest checkpoint
        model, meta = load_final(weights)
        fold = int(meta.get("fold", -1))
        blocks = [fold] if fold >= 0 else list(range(inject.N_FOLDS))
        h = None
        for b in blocks:
            bank = inject.load_or_build(inject.test_spec(b, test_pairs), progress=False)
            frames = bank.frames.reshape(-1, *bank.frames.shape[2:])
            masks = bank.masks.reshape(-1, *bank.masks.shape[2:])
            h = add_hist(h, pixel_histograms(heatmaps(model, frames), masks))
        key = f"ws={meta.get('ws')}"
        groups[key] = add_hist(groups[key], h)
        passes = meta.get("passes")  # a checkpoint's: the passes done so far (load_final)
        per_run[str(run)] = {"ws": meta.get("ws"), "fold": fold, "held_out": fold >= 0,
                             "passes": passes, "seed": meta.get("seed"), "weights": weights.name,
                             **{k: v for k, v in summarise(h).items() if k != "curve"}}
        if webcam:
            from . import labels

            per_run[str(run)]["webcam"] = labels.webcam_metrics(model)
    summaries = {k: summarise(v) for k, v in groups.items()}
    result = {**({"note": note} if note else {}), "h_m": H_M, "far_px": FAR_PX, "test_pairs_per_fold": test_pairs,
              "common_recall": common_recall(summaries), "groups": summaries, "runs": per_run}
    if webcam:
        result["webcam_groups"] = webcam_groups(per_run)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(result, indent=1) + "\n")
    if plot is not None:
        plot_pr(result, plot)
    return result


def common_recall(groups: dict) -> float | None:
    """The highest of RECALL_LEVELS that every group's curve reaches: where they can all be
    compared at equal recall (None when some group never reaches the lowest)."""
    ok = [r for r in RECALL_LEVELS if groups and all(g["equal_recall"].get(str(r)) for g in groups.values())]
    return max(ok) if ok else None


def webcam_groups(per_run: dict) -> dict:
    """The labelled webcam figures of each w_s group: summed over its runs (one per fold), so a
    group's rates weigh every fold's frames alike."""
    out: dict[str, dict] = {}
    for r in per_run.values():
        w = r.get("webcam")
        if not w:
            continue
        g = out.setdefault(f"ws={r.get('ws')}", {"runs": 0, "present": 0, "hits": 0, "wrong": 0, "misses": 0,
                                                  "far_fp_frames": 0, "frames": 0, "static_share": []})
        g["runs"] += 1
        for k in ("present", "hits", "wrong", "misses", "frames"):
            g[k] += int(w[k])
        g["far_fp_frames"] += int(w["far_fp_frames"]["all"])
        g["static_share"].append(w["static"]["share"])
    for g in out.values():
        g["hit_rate"] = g["hits"] / g["present"] if g["present"] else None
        g["far_fp_frame_rate"] = g["far_fp_frames"] / g["frames"] if g["frames"] else None
        shares = g.pop("static_share")
        g["static_share_mean"] = float(np.mean(shares)) if shares else None
    return out


def write_card_section(card: Path, result: dict) -> None:
    """Rewrite a model card's evaluation section from ``result`` (the rest of the card stays)."""
    from .calibrate import VARIANTS_HEADING
    from .export import EVAL_HEADING, card_section_eval, put_card_section
    from .rangefit import CARD_HEADING

    card.write_text(put_card_section(card.read_text(), EVAL_HEADING, card_section_eval(result),
                                     before=(VARIANTS_HEADING, CARD_HEADING)))


def plot_pr(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.6))
    for name, g in sorted(result["groups"].items()):
        c = g["curve"]
        ax.plot(c["recall"], c["precision"], label=name)
        colour = ax.lines[-1].get_color()
        ax.plot([g["at_h_m"]["recall"]], [g["at_h_m"]["precision"]], "o", color=colour)
        if "far_fp_per_frame" in c:
            bx.plot(c["recall"], c["far_fp_per_frame"], label=name, color=colour)
    level = result.get("common_recall")
    if level:
        for a in (ax, bx):
            a.axvline(level, color="grey", linestyle=":", linewidth=1)
    ax.set_xlabel("pixel recall" + (f" (dotted: recall {level}, where every group is compared)" if level else ""))
    ax.set_ylabel("pixel precision")
    ax.set_title(f"held-out pixels, dots: h_m = {result['h_m']}")
    ax.grid(True, alpha=0.3)
    ax.legend()
    bx.set_xlabel("pixel recall")
    bx.set_ylabel(f"far false-positive pixels per frame (> {result.get('far_px')} px from the target)")
    bx.set_yscale("log")
    bx.set_title("far false positives at equal recall")
    bx.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def webcam_strip(models: list[Path], out: Path, frames_idx: list[int] | None = None) -> Path:
    """Real webcam frames (64x48, resized to 96x72) next to each model's heatmap."""
    from . import video

    cam = video.read_webcam_zip()
    idx = frames_idx or list(np.linspace(0, len(cam) - 1, 8).astype(int))
    frames = np.stack([cv2.resize(cam[i], (96, 72), interpolation=cv2.INTER_LINEAR) for i in idx])
    cols = [frames]
    for m in models:
        cols.append(np.clip(heatmaps(m, frames) * 255, 0, 255).astype(np.uint8))
    rows = [np.hstack([c[r] for c in cols]) for r in range(len(idx))]
    img = cv2.resize(np.vstack(rows), None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img)
    return out


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", type=Path, help="run folders with final.pt")
    p.add_argument("--json", type=Path, default=paths.OUT_DIR / "eval" / "eval.json")
    p.add_argument("--plot", type=Path, default=None)
    p.add_argument("--test-pairs", type=int, default=2000)
    p.add_argument("--webcam", action="store_true", help="also score every run on the labelled webcam set")
    p.add_argument("--note", default=None, help="what the runs are: stored in the JSON, heads the cards' section")
    p.add_argument("--card", type=Path, action="append", default=[],
                   help="a model card (.md) whose evaluation section to rewrite from this evaluation (repeatable)")


def run(args: argparse.Namespace) -> int:
    no_weights = [str(r) for r in args.runs if not ((r / "final.pt").is_file() or (r / "checkpoint.pt").is_file())]
    if no_weights:
        print(f"evaluate: no final.pt or checkpoint.pt in {', '.join(no_weights)}", file=sys.stderr)
        return 2
    missing = [str(c) for c in args.card if not c.is_file()]
    if missing:  # before the evaluation, not after its minutes
        print(f"evaluate: no model card {', '.join(missing)}", file=sys.stderr)
        return 2
    res = evaluate_runs(args.runs, args.json, args.plot, args.test_pairs, args.webcam, args.note)
    for card in args.card:
        write_card_section(card, res)
        print(f"rewrote the evaluation section of {card}")
    for k, g in res["groups"].items():
        print(k, json.dumps(g["at_h_m"]))
    if args.webcam:
        from . import labels

        for run, r in res["runs"].items():
            print(run, labels.one_line(r["webcam"]))
    print(f"wrote {args.json}")
    return 0
