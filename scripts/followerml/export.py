"""Export a trained model to one self-contained ONNX file (opset 17) and write its model card.

The file has input ``frame`` float32 [1, 1, 72, 96] (luma/255) and output ``heatmap`` float32
[1, 1, 72, 96]; with ``--dynamic`` H and W are dynamic (multiples of 8). The export is checked
against onnxruntime on random and structured inputs (both judged against a float64 evaluation:
onnxruntime within 1e-5 or twice torch's own float32 error, else it fails and removes the
file). Weights are kept inside the .onnx (no external .onnx.data).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import torch

from . import calibrate, paths, render
from .train import load_final

PARITY_TOL = 1e-5
THRESHOLD = 0.85
OPSET = 17


class ParityError(RuntimeError):
    pass


def put_card_section(text: str, heading: str, section: str, before: tuple[str, ...] = ()) -> str:
    """A model card's ``text`` with its section under ``heading`` (up to the next ``## ``
    heading, the closing "Exported" line or the end) replaced by ``section``: placed before the
    first of the ``before`` headings the card has, else before the "Exported" line, else at the
    end. Run again, it replaces its own section rather than adding a second."""
    import re

    text = re.sub(re.escape(heading) + r"\n.*?(?=\n## |\nExported |\Z)", "", text, flags=re.S)
    text = re.sub(r"\n{3,}", "\n\n", text)
    ats = [text.find("\n" + h) for h in before] + [text.find("\nExported ")]
    at = min((i for i in ats if i >= 0), default=-1)
    return (text.rstrip("\n") + "\n\n" + section) if at < 0 else (text[:at].rstrip("\n") + "\n\n" + section + text[at:])


def sha256(path: Path | str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def export_onnx(model: torch.nn.Module, onnx_path: Path, dynamic: bool = False,
                height: int = 72, width: int = 96) -> None:
    """torch -> ONNX, opset 17, weights inside the file.

    Uses torch 2.15's default (dynamo, torch.export-based) exporter with external_data=False;
    falls back to the TorchScript exporter only if the dynamo export itself fails.
    """
    model = model.eval()
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    dummy = torch.zeros(1, 1, height, width)
    names = dict(input_names=["frame"], output_names=["heatmap"], opset_version=OPSET)
    try:
        kw: dict = {}
        if dynamic:
            kw["dynamic_shapes"] = {"x": {2: torch.export.Dim("height", min=8, max=4096),
                                          3: torch.export.Dim("width", min=8, max=4096)}}
        torch.onnx.export(model, (dummy,), str(onnx_path), dynamo=True, external_data=False,
                          verbose=False, **names, **kw)
    except Exception as e:  # pragma: no cover - only when the dynamo exporter breaks
        print(f"dynamo export failed ({e!r}); using the TorchScript exporter", file=sys.stderr)
        kw = {}
        if dynamic:
            kw["dynamic_axes"] = {"frame": {2: "height", 3: "width"},
                                  "heatmap": {2: "height", 3: "width"}}
        torch.onnx.export(model, (dummy,), str(onnx_path), dynamo=False,
                          do_constant_folding=True, **names, **kw)
    data = onnx_path.with_name(onnx_path.name + ".data")
    if data.exists():
        raise RuntimeError(f"exporter wrote external data {data}; expected a self-contained file")
    import onnx

    m = onnx.load(str(onnx_path), load_external_data=False)
    for init in m.graph.initializer:
        if init.data_location == onnx.TensorProto.EXTERNAL:
            raise RuntimeError(f"initializer {init.name} is stored externally")
    onnx.checker.check_model(m)
    if m.opset_import[0].version != OPSET and not any(
            o.domain in ("", "ai.onnx") and o.version == OPSET for o in m.opset_import):
        raise RuntimeError(f"exported opset {[(o.domain, o.version) for o in m.opset_import]}")


def parity(model: torch.nn.Module, onnx_path: Path, shapes: list[tuple[int, int]],
           seed: int = 0) -> dict:
    """Compare onnxruntime with torch over a few inputs; raises ParityError.

    Both are judged against a float64 evaluation of the same weights. The file passes when
    onnxruntime's error there is within 1e-5 (absolute for heatmap values up to 1, everything
    the flight binary uses: P = min(H, 1); relative above 1, where the raw ReLU output of a
    trained model reaches tens) or within twice torch's own float32 error, whichever is larger.
    A fixed limit on onnxruntime against torch alone failed a sound export: at 2.34 M passes the
    campaign2 baseline's torch float32 output is 1.1e-5 from float64 and onnxruntime's 6.4e-6,
    so the two are 1.3e-5 apart. Returns the max abs difference onnxruntime - torch of H and of
    P, each side's worst relative error against float64, and the worst ratio to the limit.
    """
    import copy

    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    model64 = copy.deepcopy(model).double().eval()
    rng = np.random.default_rng(seed)
    worst = worst_p = ort_rel = torch_rel = ort_p = torch_p = 0.0
    for h, w in shapes:
        inputs = [rng.random((1, 1, h, w), dtype=np.float32),
                  np.zeros((1, 1, h, w), np.float32), np.ones((1, 1, h, w), np.float32)]
        # A rendered quadcopter, so the comparison covers a non-trivial heatmap too.
        from .camera import Camera

        r = render.render(render.Pose((0.0, 0.0, 2.0), yaw=0.3), Camera(w, h), supersample=2)
        inputs.append(r.over(np.full((h, w), 0.55, np.float32))[None, None].astype(np.float32))
        for x in inputs:
            with torch.no_grad():
                ref = model(torch.from_numpy(x)).numpy()
                exact = model64(torch.from_numpy(x).double()).numpy()
            got = sess.run(["heatmap"], {"frame": x})[0]
            if got.shape != ref.shape:
                raise ParityError(f"shape mismatch {got.shape} vs {ref.shape}")
            scale = np.maximum(1.0, np.abs(exact))
            worst = max(worst, float(np.abs(got - ref).max()))
            worst_p = max(worst_p, float(np.abs(np.minimum(got, 1) - np.minimum(ref, 1)).max()))
            ort_rel = max(ort_rel, float((np.abs(got - exact) / scale).max()))
            torch_rel = max(torch_rel, float((np.abs(ref - exact) / scale).max()))
            ort_p = max(ort_p, float(np.abs(np.minimum(got, 1) - np.minimum(exact, 1)).max()))
            torch_p = max(torch_p, float(np.abs(np.minimum(ref, 1) - np.minimum(exact, 1)).max()))
    limit = max(PARITY_TOL, 2.0 * torch_rel)
    limit_p = max(PARITY_TOL, 2.0 * torch_p)
    ratio = max(ort_rel / limit, ort_p / limit_p)
    if ratio > 1.0:
        raise ParityError(f"onnxruntime differs from a float64 evaluation by {ort_rel:.3g} (P: {ort_p:.3g}), "
                          f"torch float32 by {torch_rel:.3g} (P: {torch_p:.3g}); limit {PARITY_TOL:g} or "
                          f"twice torch's, absolute up to 1, relative above (onnxruntime - torch: max |dH| "
                          f"{worst:.3g}, max |dP| {worst_p:.3g})")
    return {"max_abs_H": worst, "max_abs_P": worst_p, "ort_vs_float64": ort_rel,
            "torch_vs_float64": torch_rel, "tolerance_ratio": ratio}


def gain_lines(gain: dict | None, greenscreen_gain: dict | None) -> list[str]:
    """The card's lines on the blob area gains (calibrate.py)."""
    lines = []
    if gain:
        lines.append(f"- blob area gain {gain['gain']:.3f} on the procedural airframe (metadata "
                     f"`{calibrate.METADATA_KEY}`, which the flight binary reads with the default "
                     "`inference.blob_area_gain = \"model\"`): the median, over "
                     f"{gain['frames']} rendered frames (p25 {gain['p25']:.3f}, p75 {gain['p75']:.3f}), "
                     "of the blob's pixels over the true silhouette's; range from area divides the "
                     "blob area by it")
    else:
        lines.append("- blob area gain: not measured (no metadata; the flight binary assumes 1.0)")
    if greenscreen_gain:
        lines.append(f"- on the authors' real quadcopter (greenscreen test frames, 4 fold blocks, "
                     f"{greenscreen_gain['frames']} frames): {greenscreen_gain['gain']:.3f} (p25 "
                     f"{greenscreen_gain['p25']:.3f}, p75 {greenscreen_gain['p75']:.3f}; metadata "
                     f"`{calibrate.GREENSCREEN_KEY}`): set it as `inference.blob_area_gain` to fly "
                     "that quadcopter, with its own `[leader]` areas")
    return lines


EVAL_HEADING = "## Evaluation"


def card_section_eval(eval_json: dict | None) -> str:
    """The model card's evaluation section from what ``followerml evaluate --json`` wrote: the
    fold runs' pixel figures at h_m and at the groups' common recall, and their labelled-webcam
    figures when it has them, under the file's ``note`` (what the runs are). ``followerml evaluate
    --card`` rewrites it in a card."""
    lines = [EVAL_HEADING]
    if eval_json and eval_json.get("note"):
        lines += [eval_json["note"], ""]
    if eval_json:
        lines.append(f"Pixel figures on the fold test banks, held out for runs trained with --fold "
                     f"(h_m = {eval_json.get('h_m')}, far = more than {eval_json.get('far_px')} px "
                     "from the target mask):")
        lines.append("")
        # Equal recall: the highest level every group's curve reaches (files from before
        # evaluate recorded it: 0.5 at the threshold that reaches it).
        level = eval_json.get("common_recall")
        lines.append("| model | precision @h_m | recall @h_m | FP px @h_m | far FP px @h_m "
                     f"| frames with far FP | precision @recall {level or 0.5} | far FP px @recall {level or 0.5} |")
        lines.append("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for gname, g in sorted(eval_json.get("groups", {}).items()):
            a = g["at_h_m"]
            eq = ((g.get("equal_recall") or {}).get(str(level)) if level else
                  (g.get("at_recall") or {}).get("0.5")) or {}
            far = eq.get("far_fp_pixels")
            prec = eq.get("precision")
            lines.append(f"| {gname} | {a['precision']:.4f} | {a['recall']:.4f} | {a['fp_pixels']} | "
                         f"{a['far_fp_pixels']} | {a['frames_with_far_fp']} / {g['frames']} | "
                         f"{'n/a' if prec is None else f'{prec:.4f}'} | {'n/a' if far is None else round(far)} |")
        wg = eval_json.get("webcam_groups") or {}
        if wg:
            lines.append("")
            lines.append("The same runs on the labelled webcam frames (`followerml label eval`: the largest blob, "
                         "summed over each group's runs):")
            lines.append("")
            lines.append("| model | runs | hit rate | wrong | frames with far FP | static-background share (mean) |")
            lines.append("| --- | --- | --- | --- | --- | --- |")
            for gname, g in sorted(wg.items()):
                hr, st = g.get("hit_rate"), g.get("static_share_mean")
                lines.append(f"| {gname} | {g['runs']} | {'n/a' if hr is None else f'{hr:.3f}'} | {g['wrong']} | "
                             f"{g['far_fp_frames']} / {g['frames']} | {'n/a' if st is None else f'{st:.3f}'} |")
        runs = eval_json.get("runs", {})
        if runs:
            lines.append("")
            lines.append("Runs: " + ", ".join(f"{k} (w_s {v.get('ws')}, fold {v.get('fold')}, "
                                             f"{v.get('passes')} passes)" for k, v in runs.items()))
    else:
        lines.append("No evaluation JSON was given to the export (see `python -m followerml evaluate`).")
    return "\n".join(lines) + "\n"


def bank_recipe(spec: dict) -> str:
    """What a version-3 bank spec (inject.BankSpec as a dict) puts in the pairs, in words."""
    parts = ["camera looks (resolution round trip, JPEG, blur, noise, tone curve, exposure, white "
             "clipping, vignetting)" if spec.get("camera_looks", True) else
             f"no camera looks (contrast, brightness and {spec.get('noise_sigma')} gray levels of sensor noise)"]
    if spec.get("frac_capture"):
        parts.append(f"{spec['frac_capture']} of those pairs through the webcam's capture size (2/3) and back up")
    if spec.get("frac_indoor"):
        parts.append(f"{spec['frac_indoor']} of the backgrounds procedural indoor scenes")
    if spec.get("frac_hand"):
        parts.append(f"the holding hand kept as labelled background in {spec['frac_hand']} of the injections")
    if spec.get("hard_negatives", True):
        parts.append("people and dark static objects")
    if spec.get("exact_masks", True):
        parts.append("exact procedural masks")
    return ", ".join(parts)


def model_card(name: str, onnx_path: Path, meta: dict, parity_err: dict, dynamic: bool,
               eval_json: dict | None, size: tuple[int, int] = (96, 72),
               gain: dict | None = None, greenscreen_gain: dict | None = None) -> str:
    bank = meta.get("bank", {})
    spec = bank.get("spec", {})
    lines = [
        f"# {name}",
        "",
        "Segmentation network of Dunn & Tron, \"Temporal Siamese Networks for Clutter Mitigation",
        "Applied to Vision-Based Quadcopter Formation Control\" (Table I), trained by",
        "`scripts/followerml` in this repository.",
        "",
        "## Interface",
        f"- file: `{onnx_path.name}`, ONNX opset {OPSET}, one self-contained file",
        f"- sha256: `{sha256(onnx_path)}`",
        f"- input `frame`: float32 [1, 1, {size[1]}, {size[0]}] (N, C, H, W)"
        + (", H and W dynamic (multiples of 8)" if dynamic else "")
        + "; monochrome luma, pixel = luma / 255 in [0, 1], full frame",
        "- output `heatmap`: float32, same shape; ReLU output H >= 0. P = min(H, 1) is the",
        "  per-pixel confidence that the pixel belongs to the leader quadcopter.",
        f"- operating threshold h_m = {THRESHOLD}: target pixels are those with P >= {THRESHOLD}",
        *gain_lines(gain, greenscreen_gain),
        f"- onnxruntime vs torch: max abs difference of P = min(H, 1) {parity_err['max_abs_P']:.2e}, "
        f"of raw H {parity_err['max_abs_H']:.2e}"
        + (f"; against a float64 evaluation onnxruntime {parity_err['ort_vs_float64']:.2e}, torch "
           f"{parity_err['torch_vs_float64']:.2e}" if "ort_vs_float64" in parity_err else "")
        + f" (limit {PARITY_TOL:g} or twice torch's error, absolute for values up to 1, relative above 1)",
        "",
        "## Training",
        f"- losses: eqs. 1-5, w = {meta.get('w')} (ramped linearly from "
        f"{float(meta.get('w_start', 0.0)):.4f} over {meta.get('ramp_steps')} steps), "
        f"w_s = {meta.get('ws')}",
        *([f"- warm-up: the first {meta['warmup_passes']} image passes used the logistic loss of "
           "`losses.warmup_logistic_loss` (not the paper's: a weighted logistic loss on the last "
           "layer's pre-ReLU output, target 1, background w) plus w_s * eq. 4, then eqs. 1-5"]
          if meta.get("warmup_passes") else []),
        f"- Adam, lr {meta.get('lr')}"
        + (f" decaying as a cosine to {meta['lr_final']} over the run" if meta.get("lr_final") else "")
        + f", batch {meta.get('batch')} pairs x accum {meta.get('accum')} x world {meta.get('world')}",
        f"- image passes (both Siamese branches): {meta.get('passes')} "
        f"({meta.get('steps')} optimizer steps)"
        + (f", fine-tuned from `{meta['init']['path']}` ({meta['init']['passes']} passes at "
           f"w = {meta['init']['w']}, w_s = {meta['init']['ws']}): {meta.get('total_passes')} "
           "passes in all" if meta.get("init") else ""),
        *([f"- weights: {1 - meta['interpolated']['alpha']:g} x `{meta['interpolated']['a']}` "
           f"({meta['interpolated']['a_passes']} passes) + {meta['interpolated']['alpha']:g} x "
           f"`{meta['interpolated']['b']}` ({meta['interpolated']['b_passes']} passes), parameter by "
           "parameter (followerml interpolate; no training after it); the lines above and below are B's"]
          if meta.get("interpolated") else []),
        f"- seed: {meta.get('seed')}; held-out fold block: {meta.get('fold')}",
        f"- data: {bank.get('n_pairs')} consecutive pairs (seed {spec.get('seed')}): "
        f"{bank.get('n_greenscreen')} greenscreen injections of the authors' real quadcopter "
        "(green key + skin removal) over the laboratory video and pan/zoom paths over "
        f"scikit-image photographs, {bank.get('n_procedural')} from the procedural renderer; "
        "moving clutter (ground robots, passing hands, one-frame bright/dark blobs)"
        + (f"; bank version {spec.get('version')}: {bank_recipe(spec)}" if int(spec.get("version", 2)) >= 3 else "")
        + "".join(f"; from bank {k} on, {field} = {value}" for k, field, value in meta.get("bank_change", []))
        + (f"; a fresh bank every {meta['bank_every']} passes (seeds {spec.get('seed')}, "
           f"{int(spec.get('seed', 0)) + 1}, ...)" if meta.get("bank_every") else "")
        + (f"; near people (head and shoulders, clutter.Portrait) as hard negatives in "
           f"{meta['portrait_frac']} of the scenes of bank {meta.get('portraits_from_bank', 0)} and later"
           if meta.get("portrait_frac") else ""),
        f"- trained on {meta.get('train_pairs')} pairs; device {meta.get('device')}, "
        f"torch {meta.get('torch')}",
        "",
    ]
    lines += card_section_eval(eval_json).rstrip("\n").split("\n")
    lines += ["", f"Exported {datetime.date.today().isoformat()}.", ""]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    model, meta = load_final(args.checkpoint)
    onnx_path = Path(args.onnx)
    # The network is fully convolutional: the file's fixed input size is the one it was
    # trained at unless --size says otherwise.
    w, h = args.size or tuple(meta.get("input_size", (96, 72)))
    export_onnx(model, onnx_path, dynamic=args.dynamic, height=h, width=w)
    gain = greenscreen_gain = None
    if args.area_gain == "auto":
        gain = calibrate.procedural_gain(onnx_path)
        if paths.have_data(paths.GREENSCREEN_NAME):
            greenscreen_gain = calibrate.blob_area_gain(onnx_path)
        else:
            print("export: the authors' greenscreen video is missing: the real quadcopter's blob area "
                  "gain is not measured", file=sys.stderr)
    elif args.area_gain != "none":
        gain = {"gain": float(args.area_gain), "frames": 0, "p25": float("nan"), "p75": float("nan")}
    if gain:
        calibrate.write_gain(onnx_path, gain["gain"])
    if greenscreen_gain:
        calibrate.write_gain(onnx_path, greenscreen_gain["gain"], calibrate.GREENSCREEN_KEY)
    shapes = [(h, w)] + ([(48, 64), (144, 192)] if args.dynamic else [])
    try:
        err = parity(model, onnx_path, shapes)
    except ParityError as e:
        onnx_path.unlink(missing_ok=True)
        print(f"ERROR: {e}; removed {onnx_path}", file=sys.stderr)
        return 4
    ev = json.loads(Path(args.eval).read_text()) if args.eval else None
    name = args.name or onnx_path.stem
    card = onnx_path.with_suffix(".md")
    card.write_text(model_card(name, onnx_path, meta, err, args.dynamic, ev, (w, h), gain, greenscreen_gain))
    print(f"wrote {onnx_path} (parity {err}) and {card}")
    return 0
