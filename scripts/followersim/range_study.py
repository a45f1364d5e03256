"""``scripts/bench_range``: how far the leader stays resolved and tracked, per model resolution.

    scripts/bench_range [--out DIR] [--distances 2 4 5 6 8] [--duration S]
                        [--model WxH=PATH ...] [--estimators fitted area] [--no-plots]

For each model (default: the shipped 96x72 Siamese model and the 192x144 one, when present)
and each distance D, the real binary watches a leader hovering with a slow 0.2 m vertical
circle D metres ahead (procedural airframe over a photograph, light clutter), with the camera
rendered at the model's input size. By default the follower holds its position (the pilot
never hands over to OFFBOARD), so every distance is measured as scripted: a follower that
acts on a biased range would fly itself to another distance. ``--closed-loop`` lets the
binary fly (formation offset D behind the leader) and adds the track error. Printed per
distance: the leader's size in pixels, detection rate, localisation error and false locks.
Bearing (from the centroid) and range (from the area) are shown apart: the median lateral
error and the median ratio of estimated to true range of the raw fixes (with the 90th
percentile of its distance from 1). Each model runs with each range estimator asked for,
side by side: ``WxH`` with range from area and the one blob area gain (the default),
``WxH:fitted`` with its fitted range model. "Resolved" here means
detected on at least half of the frames with a median lateral error under 5 % of the
distance; the script's last line names the farthest such distance for each model.

The binary starts a new track only within ``track.acquire_max_range_m`` (default 5 m); to
measure how far each model can see, this study lifts that limit to ``track.max_range_m``
(``--acquire-max-range-m`` sets another).

Exit code 0, 1 if a run failed or a command exceeded 0.2 m/s, 2 if the binary or a model is
missing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from . import binary as binmod
from . import scenario as scmod
from .__main__ import write_outputs
from .runner import SimError, run

DEFAULT_MODELS = {"96x72": binmod.REPO / "models" / "follower_siamese_96x72.onnx",
                  "192x144": binmod.REPO / "models" / "follower_siamese_192x144.onnx"}


def scenario_at(distance_m: float, width: int, height: int, duration_s: float, seed: int = 21,
                closed_loop: bool = False) -> scmod.Scenario:
    return scmod.from_dict({
        "name": f"range_{distance_m:g}m_{width}x{height}",
        "description": f"hover with a 0.2 m vertical circle, {distance_m:g} m ahead, {width}x{height}",
        "duration_s": duration_s, "fps": 30.0, "seed": seed,
        "camera": {"width": width, "height": height},
        "leader": {"airframe": "procedural", "path": "circle", "plane": "yz", "radius_m": 0.2,
                   "period_s": 30.0, "origin_m": [distance_m, 0.0, -1.5]},
        "formation": {"offset_m": [-distance_m, 0.0, 0.0]},
        "autopilot": {"offboard_at_s": 2.0 if closed_loop else -1.0},
        "metrics": {"settle_s": 3.0},
        "background": {"kind": "photo"},
        "clutter": {"robots": 1},
    }, source=f"bench_range D={distance_m}")


ON_LEADER_FRAC = 0.05  # a fix whose lateral error is under this share of the range is on the leader


def fix_errors(run_dir: Path) -> dict[str, float | None]:
    """From the binary's raw per-frame fixes (telemetry ``leader_cam_m``) against the truth:
    the median lateral (bearing) error in metres, and the median ratio of estimated to true
    range with the 90th percentile of its distance from 1, over the visible frames with a fix.
    Bearing comes from the centroid, range from the blob: the two fail differently, so they are
    shown apart. Beside them, the median of the blob's pixels over the true silhouette's
    (``mask_px``, same resolution) on the fixes whose bearing is on the leader (lateral error
    under ``ON_LEADER_FRAC`` of the range): what the segmentation hands the range estimate,
    whatever the estimator makes of it."""
    tel_path = binmod.find_telemetry(run_dir)
    truth = {f["k"]: f for f in map(json.loads, (run_dir / "frames.jsonl").read_text().splitlines())}
    lat, ratio, blob_sil = [], [], []
    for t in binmod.read_jsonl(tel_path) if tel_path else []:
        f = truth.get(t.get("frame"))
        est = t.get("leader_cam_m")
        if f is None or not f.get("visible") or est is None:
            continue
        true = f["leader_cam_true"]
        lat.append(float(np.hypot(est[0] - true[0], est[1] - true[1])))
        ratio.append(est[2] / true[2])
        blob = (t.get("blob_features") or {}).get("area_px")
        if blob and f.get("mask_px") and lat[-1] < ON_LEADER_FRAC * true[2]:
            blob_sil.append(float(blob) / float(f["mask_px"]))
    return {"lateral_median_m": float(np.median(lat)) if lat else None,
            "range_ratio_median": float(np.median(ratio)) if ratio else None,
            "range_ratio_p90_abs_dev": float(np.quantile(np.abs(np.asarray(ratio) - 1), 0.9)) if ratio else None,
            "blob_silhouette_median": float(np.median(blob_sil)) if blob_sil else None}


def resolved(row: dict[str, Any]) -> bool:
    """Detected on at least half of the visible frames, with a median bearing error under 5 %
    of the distance (the range from area is judged separately, by its ratio)."""
    det, lat = row.get("detection_rate"), row.get("lateral_median_m")
    return det is not None and lat is not None and det >= 0.5 and lat < 0.05 * row["distance_m"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/bench_range", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(binmod.REPO / "out" / "bench_range"))
    ap.add_argument("--distances", nargs="+", type=float, default=[2.0, 3.0, 4.0, 5.0, 6.0, 8.0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--model", action="append", default=[], metavar="WxH=PATH",
                    help="a model and its input size (default: the shipped 96x72 and 192x144)")
    ap.add_argument("--closed-loop", action="store_true", help="let the binary fly (default: hold)")
    ap.add_argument("--acquire-max-range-m", type=float, default=12.0,
                    help="the binary's track.acquire_max_range_m for these runs (default 12, its max_range_m)")
    ap.add_argument("--estimators", nargs="+", choices=tuple(binmod.RANGE_ESTIMATORS),
                    default=list(binmod.RANGE_ESTIMATORS),
                    help="range estimators to run each model with, side by side (default: both; "
                         "SIZE is range from area with the gain, SIZE:fitted the fitted range model)")
    ap.add_argument("--json", default=str(binmod.REPO / "benches" / "range" / "bench_range.json"),
                    help="the figures with their provenance (default benches/range/bench_range.json; '' for none)")
    ap.add_argument("--no-plots", action="store_true")
    a = ap.parse_args(argv)
    if binmod.find_binary() is None:
        print("bench_range: no follower binary (run scripts/setup.sh first)", file=sys.stderr)
        return 2
    models: dict[str, Path] = {}
    for spec in a.model:
        size, _, path = spec.partition("=")
        models[size] = Path(path)
    if not models:
        models = {k: p for k, p in DEFAULT_MODELS.items() if p.is_file()}
    for size, p in models.items():
        if not p.is_file():
            print(f"bench_range: model {p} ({size}) not found", file=sys.stderr)
            return 2
    out = Path(a.out)
    rows: list[dict[str, Any]] = []
    runs = [(model_size + binmod.RANGE_ESTIMATORS[e][0], model_size, path, binmod.RANGE_ESTIMATORS[e][1])
            for model_size, path in models.items() for e in a.estimators]
    for size, model_size, path, extra in runs:
        w, h = (int(v) for v in model_size.lower().split("x"))
        for d in a.distances:
            sc = scenario_at(d, w, h, a.duration, closed_loop=a.closed_loop)
            run_dir = out / size.replace(":", "_") / f"{d:g}m"
            try:
                res = run(sc, run_dir, model=path, controller="binary", progress=False,
                          config_extra=binmod.merge_config({"track": {"acquire_max_range_m": a.acquire_max_range_m}},
                                                           extra or {}))
                doc = write_outputs(res, run_dir, plots=not a.no_plots)
            except SimError as e:
                print(f"bench_range: {size} at {d:g} m: {e}", file=sys.stderr)
                rows.append({"size": size, "distance_m": d, "error": str(e)})
                continue
            frames = [json.loads(line) for line in (run_dir / "frames.jsonl").read_text().splitlines()]
            px = [f["mask_px"] for f in frames if f.get("visible") and f.get("mask_px") is not None]
            row = {"size": size, "distance_m": d, "leader_px": float(np.mean(px)) if px else None,
                   **{k: doc.get(k) for k in ("detection_rate", "localization_error_mean_m",
                                               "track_error_mean_m", "false_lock_frac", "max_cmd_mps",
                                               "cmd_limit_ok")}, **fix_errors(run_dir)}
            rows.append(row)
            fmt = lambda v, s=100.0, f="{:.1f}": "-" if v is None else f.format(v * s)  # noqa: E731
            print(f"{size:8s} {d:4.1f} m  leader {fmt(row['leader_px'], 1, '{:.0f}'):>4s} px  "
                  f"det {fmt(row['detection_rate'], 100, '{:.0f}'):>3s}%  lateral {fmt(row['lateral_median_m']):>5s} cm  "
                  f"range x{fmt(row['range_ratio_median'], 1, '{:.2f}')}  loc {fmt(row['localization_error_mean_m']):>6s} cm  "
                  f"track {fmt(row['track_error_mean_m']):>6s} cm  false lock {fmt(row['false_lock_frac'])}%", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_range.json").write_text(json.dumps(rows, indent=2) + "\n")
    if a.json:
        from followerml import provenance

        doc = {**provenance.record(["scripts/bench_range", *(argv if argv is not None else sys.argv[1:])]),
               "binary": provenance.file_provenance(binmod.find_binary()),
               "models": {s: provenance.file_provenance(p) for s, p in models.items()}, "rows": rows}
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {a.json}")
    sizes = [r[0] for r in runs]
    lines = ["| distance m | " + " | ".join(f"{s}: leader px / det % / lateral cm / range ratio (p90 abs dev) / loc cm"
                                          + (" / track cm" if a.closed_loop else "") for s in sizes) + " |",
             "|---|" + "---|" * len(sizes)]
    for d in a.distances:
        cells = [f"{d:g}"]
        for s in sizes:
            r = next((r for r in rows if r["size"] == s and r["distance_m"] == d), None)
            if r is None or "error" in r:
                cells.append("err")
                continue
            f = lambda v, k=100.0, p="{:.0f}": "-" if v is None else p.format(v * k)  # noqa: E731
            cells.append(f"{f(r['leader_px'], 1)} / {f(r['detection_rate'])} / "
                         f"{f(r['lateral_median_m'], 100, '{:.1f}')} / {f(r['range_ratio_median'], 1, '{:.2f}')} "
                         f"({f(r['range_ratio_p90_abs_dev'], 1, '{:.2f}')}) / "
                         f"{f(r['localization_error_mean_m'], 100, '{:.1f}')}"
                         + (f" / {f(r['track_error_mean_m'], 100, '{:.1f}')}" if a.closed_loop else ""))
        lines.append("| " + " | ".join(cells) + " |")
    md = "\n".join(lines)
    (out / "bench_range.md").write_text(md + "\n")
    print()
    print(md)
    farthest = {}
    for s in sizes:
        ok = [r["distance_m"] for r in rows if r["size"] == s and "error" not in r and resolved(r)]
        farthest[s] = max(ok) if ok else None
    print("farthest resolved (det >= 50 %, median lateral error < 5 % of the distance): "
          + " ".join(f"{s}={'-' if v is None else f'{v:g}m'}" for s, v in farthest.items()))
    bad = [r for r in rows if "error" in r or r.get("cmd_limit_ok") is False]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
