"""``scripts/bench_sim``: every scenario with the Siamese model and the w_s = 0 baseline.

    scripts/bench_sim [--out DIR] [--scenarios PATH ...] [--models NAME_OR_PATH ...]
                      [--estimators fitted area] [--no-ideal] [--no-floor] [--quick] [--no-plots]

For each scenario (default: every ``scripts/scenarios/*.toml``) it runs the real binary with
each model (default ``siamese`` and ``baseline``), the real binary with exact segmentation
("ideal", see ``followersim.ideal``: what range from area, the filter and the control law cost),
and the ground-truth stand-in controller ("floor": what the airframe dynamics and the control
law alone cost, with perfect perception),
each with every range estimator asked for (``--estimators``, default both: ``area``, range
from blob area with the one blob area gain, ``inference.range_model = "area"``, the default,
labelled by the model's name; ``fitted``, the model's fitted range model from blob features,
``inference.range_model = "model"``, labelled ``NAME:fitted``), in the same run,
then prints the table side by side and writes ``DIR/bench.json`` and ``DIR/bench.md`` (the
table for the README), with each run's results and plots under ``DIR/<scenario>/<model>/``.
``--quick`` caps every scenario at 20 simulated seconds (a smoke run; not for reporting);
``--models`` with no names runs the floor alone. Exit code 0, or 1 if any run failed or any
command exceeded 0.2 m/s, or 2 if the binary or a model is missing.

This is the closed-loop version of the paper's claim that the temporal Siamese loss removes
clutter detections; the paper's figures (30 cm track, 18 cm localisation) and the project's
goal (15 cm, 9 cm) are printed with it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from . import binary as binmod
from . import ideal
from . import scenario as scmod
from .__main__ import write_outputs
from .metrics import GOAL, PAPER
from .range_study import fix_errors
from .runner import SimError, run

from followerml.flightbin import parse_set

SCEN_DIR = Path(__file__).resolve().parents[1] / "scenarios"
ESTIMATORS = binmod.RANGE_ESTIMATORS

COLUMNS = [  # key, header, scale, format
    ("track_error_mean_m", "track mean cm", 100, "{:.1f}"),
    ("track_error_p95_m", "track p95 cm", 100, "{:.1f}"),
    ("localization_error_mean_m", "loc mean cm", 100, "{:.1f}"),
    ("detection_rate", "det %", 100, "{:.0f}"),
    ("false_lock_frac", "false lock %", 100, "{:.1f}"),
    ("max_cmd_mps", "max cmd m/s", 1, "{:.3f}"),
    ("chatter_mps", "chatter mm/s", 1000, "{:.1f}"),
    ("reacquire_mean_s", "reacq s", 1, "{:.2f}"),
    # The binary's raw per-frame fixes against the truth (range_study.fix_errors): bearing from
    # the centroid and range from the area, shown apart.
    ("lateral_median_m", "raw fix lateral median cm", 100, "{:.1f}"),
    ("range_ratio_median", "raw fix range ratio median", 1, "{:.2f}"),
    ("range_ratio_p90_abs_dev", "raw fix range ratio p90 |r-1|", 1, "{:.2f}"),
    # What the segmentation hands the range estimate: blob pixels over the true silhouette's.
    ("blob_silhouette_median", "blob / silhouette median", 1, "{:.2f}"),
]


# Figures that need the binary's estimate: the ground-truth controller has none.
PERCEPTION = ("localization_error_mean_m", "detection_rate", "false_lock_frac", "reacquire_mean_s",
              "lateral_median_m", "range_ratio_median", "range_ratio_p90_abs_dev", "blob_silhouette_median")


def _fmt(v: Any, scale: float, fmt: str) -> str:
    if v is None:
        return "-"
    return fmt.format(v * scale)


def scenario_files(paths: list[str]) -> list[Path]:
    out: list[Path] = []
    for p in paths or [str(SCEN_DIR)]:
        q = Path(p)
        out += sorted(q.glob("*.toml")) if q.is_dir() else [q]
    return out


def table(rows: list[dict[str, Any]], models: list[str], floor: bool, ideal: bool = False) -> str:
    """Markdown table: one line per scenario, each figure as model1 / model2 (/ ideal / floor)."""
    models = models + (["ideal"] if ideal else [])
    labels = models + (["floor"] if floor else [])

    def col_labels(key: str) -> list[str]:
        return models if key in PERCEPTION else labels

    cols = [c for c in COLUMNS if col_labels(c[0])]
    head = ["scenario", "range m"] + [f"{h} ({' / '.join(col_labels(k))})" for k, h, _, _ in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    by = {}
    for r in rows:
        by.setdefault(r["scenario"], {})[r["model"]] = r
    for name, runs in by.items():
        # The geometry as scripted: from the ground-truth run when there is one.
        ok_runs = [r for lab, r in sorted(runs.items(), key=lambda x: x[0] != "floor") if "error" not in r]
        rng = (ok_runs[0].get("range_m") if ok_runs else None) or [None, None]
        cells = [name, "-" if rng[0] is None else f"{rng[0]:.1f}-{rng[1]:.1f}"]
        for key, _, scale, fmt in cols:
            vals = []
            for lab in col_labels(key):
                r = runs.get(lab)
                if r is None or "error" in r:
                    vals.append("err" if r is not None else "-")
                else:
                    vals.append(_fmt(r.get(key), scale, fmt))
            cells.append(" / ".join(vals))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def rescore(out: Path) -> int:
    """Recompute the raw-fix columns (range_study.fix_errors) of an earlier bench from its run
    folders under ``out`` and rewrite its bench.json and bench.md (the table; the note under it
    stays): for a column added after the runs, without running them again."""
    try:
        doc = json.loads((out / "bench.json").read_text())
        old_md = (out / "bench.md").read_text()
    except (OSError, ValueError) as e:
        print(f"bench_sim: --rescore needs the bench.json and bench.md of a bench in {out}: {e}", file=sys.stderr)
        return 2
    rows, meta = doc["rows"], doc["meta"]
    for r in rows:
        if "error" in r or r["model"] == "floor":
            continue
        d = out / r["scenario"] / r["model"].replace(":", "_")
        if not (d / "frames.jsonl").is_file():
            print(f"bench_sim: --rescore: {d} holds no run", file=sys.stderr)
            return 2
        r.update(fix_errors(d))
    suffixes = [ESTIMATORS[e][0] for e in meta["estimators"]]
    labels = [m + x for m in meta["models"] for x in suffixes]
    if any(r["model"].startswith("ideal") for r in rows):
        labels += ["ideal" + x for x in suffixes]
    md = table(rows, labels, any(r["model"] == "floor" for r in rows))
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=binmod.REPO, capture_output=True,
                                text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        commit = ""
    meta["rescored"] = {"commit": commit, "what": "raw-fix columns recomputed from the run folders (scripts/bench_sim --rescore)"}
    (out / "bench.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    note = old_md.split("\n\n", 1)[1] if "\n\n" in old_md else ""
    (out / "bench.md").write_text(md + "\n\n" + note)
    print(f"rescored {len(rows)} runs: wrote {out / 'bench.json'} and {out / 'bench.md'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/bench_sim", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(binmod.REPO / "out" / "bench_sim"))
    ap.add_argument("--scenarios", nargs="*", default=[], help="scenario files or folders (default: all)")
    ap.add_argument("--models", nargs="*", default=["siamese", "baseline"])
    ap.add_argument("--estimators", nargs="+", choices=tuple(ESTIMATORS), default=list(ESTIMATORS),
                    help="range estimators to run each model with (default: both)")
    ap.add_argument("--no-floor", action="store_true", help="skip the ground-truth controller runs")
    ap.add_argument("--no-ideal", action="store_true", help="skip the ideal-perception runs")
    ap.add_argument("--quick", action="store_true", help="cap each scenario at 20 s (smoke run)")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a config value for every run of the binary, over config/follower.toml "
                         "(repeatable; e.g. measure.track_join_gap_px=2)")
    ap.add_argument("--rescore", action="store_true",
                    help="run nothing: recompute the raw-fix columns of the bench already in --out from its "
                         "run folders and rewrite its bench.json and bench.md")
    a = ap.parse_args(argv)
    if a.rescore:
        return rescore(Path(a.out))
    try:
        overrides = parse_set(a.set)
    except ValueError as e:
        print(f"bench_sim: {e}", file=sys.stderr)
        return 2
    out = Path(a.out)
    exe = binmod.find_binary()
    if exe is None:
        print("bench_sim: no follower binary (run scripts/setup.sh first)", file=sys.stderr)
        return 2
    models = []
    for m in a.models:
        p = binmod.resolve_model(m)
        if not p.is_file():
            print(f"bench_sim: model {m} ({p}) not found", file=sys.stderr)
            return 2
        models.append((m if m in binmod.MODELS else p.stem, p))
    files = scenario_files(a.scenarios)
    ideal_model = ideal.write_threshold_model(out / "ideal_threshold.onnx")
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    for f in files:
        try:
            sc = scmod.load(f)
        except scmod.ScenarioError as e:
            print(f"bench_sim: {e}", file=sys.stderr)
            return 2
        if a.quick and sc.duration_s > 20:
            sc = dataclasses.replace(sc, duration_s=20.0)
        runs = [(label, "binary", path, sc) for label, path in models]
        if not a.no_ideal:
            runs.append(("ideal", "binary", ideal_model, ideal.ideal_scenario(sc)))
        runs = [(label + ESTIMATORS[e][0], ctl, path, run_sc, binmod.merge_config(ESTIMATORS[e][1] or {}, overrides))
                for label, ctl, path, run_sc in runs for e in a.estimators]
        if not a.no_floor:
            runs.append(("floor", "oracle", None, sc, None))
        for label, ctl, path, run_sc, extra in runs:
            d = out / sc.name / label.replace(":", "_")
            try:
                res = run(run_sc, d, model=path, controller=ctl, progress=sys.stderr.isatty(), config_extra=extra)
                doc = write_outputs(res, d, plots=not a.no_plots)
            except SimError as e:
                print(f"bench_sim: {sc.name} / {label}: {e}", file=sys.stderr)
                rows.append({"scenario": sc.name, "model": label, "error": str(e)})
                continue
            doc = {**doc, **(fix_errors(d) if ctl == "binary" else {})}
            row = {"scenario": sc.name, "model": label, **{k: doc.get(k) for k, *_ in COLUMNS},
                   "range_m": doc.get("range_m"), "cmd_limit_ok": doc.get("cmd_limit_ok"),
                   "airframe": doc["info"].get("airframe"), "background": doc["info"].get("background"),
                   "missed_frames": doc.get("missed_frames"), "reacquire_failures": doc.get("reacquire_failures"),
                   "wall_s": doc["info"].get("wall_s")}
            rows.append(row)
            print(f"{sc.name:20s} {label:9s} track {_fmt(row['track_error_mean_m'], 100, '{:5.1f}')} cm  "
                  f"loc {_fmt(row['localization_error_mean_m'], 100, '{:5.1f}')} cm  "
                  f"det {_fmt(row['detection_rate'], 100, '{:3.0f}')}%  "
                  f"false-lock {_fmt(row['false_lock_frac'], 100, '{:4.1f}')}%  "
                  f"max cmd {row['max_cmd_mps']:.3f}  ({row['wall_s']:.0f} s)", flush=True)
    labels = [m + ESTIMATORS[e][0] for m, _ in models for e in a.estimators]
    if not a.no_ideal:
        labels += ["ideal" + ESTIMATORS[e][0] for e in a.estimators]
    md = table(rows, labels, not a.no_floor)
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=binmod.REPO, capture_output=True,
                                text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        commit = ""
    from followerml import provenance

    meta = {**provenance.record(["scripts/bench_sim", *(argv if argv is not None else sys.argv[1:])]),
            "binary": provenance.file_provenance(exe), "models": {m: provenance.file_provenance(p) for m, p in models},
            "estimators": a.estimators, "config_overrides": overrides, "commit": commit,
            "host": platform.node(), "quick": a.quick, "wall_s": round(time.monotonic() - t0, 1),
            "paper": PAPER, "goal": GOAL}
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    shown = labels + ([] if a.no_floor else ["floor"])
    note = (f"Each cell: {' / '.join(shown)}. NAME = the model with range from area and one blob area "
            "gain (the default), NAME:fitted = the same model with its fitted range model (blob features -> "
            "silhouette pixels, followerml rangefit); ideal = the real binary with exact segmentation (flat "
            "background, uniformly dark leader, a threshold 'model': what localisation, the filter "
            "and the control law cost); floor = ground-truth controller (what the airframe and the "
            "control law alone cost). "
            f"Paper: track {PAPER['track_error_mean_m'] * 100:.0f} cm, localisation "
            f"{PAPER['localization_error_mean_m'] * 100:.0f} cm; goal: {GOAL['track_error_mean_m'] * 100:.0f} cm, "
            f"{GOAL['localization_error_mean_m'] * 100:.0f} cm."
            + (f" Config over config/follower.toml for every run: {', '.join(a.set)}." if a.set else ""))
    (out / "bench.md").write_text(md + "\n\n" + note + "\n")
    print()
    print(md)
    print()
    print(note)
    print(f"wrote {out / 'bench.json'} and {out / 'bench.md'}")
    bad = [r for r in rows if "error" in r or r.get("cmd_limit_ok") is False]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
