"""The campaign's record of its checkpoints on the labelled webcam frames
(``models/CAMPAIGN/webcam_eval.json``), which ``scripts/campaign eval`` appends to: one entry per
scoring, with the passes each run had done, the date, a note, what ``followerml label eval`` and
``followerml label flight`` wrote, the greenscreen pixel figures of ``followerml evaluate``, and
the closed-loop simulator figures of ``scripts/bench_sim`` (each checkpoint exported with its
blob area gain). Those are the figures issue 12 tunes the campaign on, so the file keeps every
entry and never rewrites an earlier one."""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path
from typing import Any, Sequence

RUNS = ("siamese", "baseline")
#: The paper's bars (track 30 cm, localisation 18 cm) and issue 13's range-ratio band.
TRACK_BAR_M, LOC_BAR_M, RATIO_BAND = 0.30, 0.18, (0.9, 1.1)
#: campaign2 starts from the shipped weights, trained for this many passes before it.
PAST_THE_SHIPPED = {"campaign2": 550016}


def new_record(campaign: str) -> dict[str, Any]:
    """An empty record for ``campaign``."""
    return {"labels": "scripts/followerml/labels/webcam_square.json",
            "what": f"{campaign} checkpoints on the labelled webcam frames: followerml label eval (every blob, "
                    "largest picked) and followerml label flight (the flight binary's own pick, track mode); "
                    "exported with --area-gain none",
            "history": []}


def greenscreen_figures(evaluated: dict) -> dict[str, Any]:
    """The pixel figures of each run in what ``followerml evaluate --json`` wrote (issue 12's
    first done-when: F1 at h_m), with the best F1 along the run's own precision/recall curve
    beside them (how far the operating point is from the curve's best); files written before
    evaluate recorded it per run give the best along the run group's subsampled curve."""
    def best_f1(curve: dict) -> dict[str, float]:
        f1 = [2 * p * r / (p + r) if p + r > 0 else 0.0 for p, r in zip(curve["precision"], curve["recall"])]
        i = max(range(len(f1)), key=f1.__getitem__)
        return {"threshold": curve["threshold"][i], "f1": f1[i], "precision": curve["precision"][i],
                "recall": curve["recall"][i]}

    runs = evaluated.get("runs") or {}
    if not runs:
        raise ValueError("the greenscreen evaluation holds no run")
    groups = evaluated.get("groups") or {}
    out: dict[str, Any] = {"what": f"followerml evaluate, {evaluated.get('test_pairs_per_fold')} test pairs per greenscreen "
                                   f"fold block, h_m {evaluated.get('h_m')}; in-training figures unless held_out",
                           "runs": {}}
    for run, r in runs.items():
        at = {k: r["at_h_m"][k] for k in ("precision", "recall", "f1", "frames_with_far_fp")}
        g = groups.get(f"ws={r.get('ws')}")
        out["runs"][Path(run).name] = {"ws": r.get("ws"), "passes": r.get("passes"), "held_out": r.get("held_out"),
                                       "at_h_m": at}
        best = r.get("best_f1") or (best_f1(g["curve"]) if g else None)
        if best is not None:
            out["runs"][Path(run).name]["best_on_curve"] = best
    return out


def closed_loop_figures(bench: dict) -> dict[str, Any]:
    """Per model, what ``scripts/bench_sim --json`` wrote, by scenario (track and localisation
    means, the raw fixes' median range ratio and blob / silhouette), and how many scenarios are
    under the paper's 30 cm track and 18 cm localisation, and within the 0.9-1.1 range ratio."""
    rows = bench.get("rows") or []
    if not rows:
        raise ValueError("the simulator bench holds no row")
    out: dict[str, Any] = {"what": "scripts/bench_sim, range from area with the exported blob area gain",
                           "models": {}}
    for r in rows:
        m = out["models"].setdefault(r["model"], {"scenarios": {}})
        m["scenarios"][r["scenario"]] = {k: r.get(k) for k in (
            "track_error_mean_m", "localization_error_mean_m", "range_ratio_median", "blob_silhouette_median",
            "detection_rate", "false_lock_frac")}
    for m in out["models"].values():
        sc = m["scenarios"].values()

        def count(key: str, ok: Any) -> int:
            return sum(1 for s in sc if s.get(key) is not None and ok(s[key]))

        m["scenarios_n"] = len(sc)
        m["track_under_30cm"] = count("track_error_mean_m", lambda v: v < TRACK_BAR_M)
        m["loc_under_18cm"] = count("localization_error_mean_m", lambda v: v < LOC_BAR_M)
        m["range_ratio_in_band"] = count("range_ratio_median", lambda v: RATIO_BAND[0] <= v <= RATIO_BAND[1])
        m["track_sum_m"] = sum(s["track_error_mean_m"] for s in sc if s.get("track_error_mean_m") is not None)
        m["loc_sum_m"] = sum(s["localization_error_mean_m"] for s in sc if s.get("localization_error_mean_m") is not None)
    return out


def entry(campaign: str, passes: dict[str, int], label_eval: dict, label_flight: Sequence[dict], note: str,
          date: str | None = None, greenscreen: dict | None = None, sim: dict | None = None,
          shipped_flight: Sequence[dict] | None = None) -> dict[str, Any]:
    """One scoring: ``label_eval`` is what ``label eval --json`` wrote (both models),
    ``label_flight`` what each ``label flight --json`` wrote, ``greenscreen`` (optional) what
    ``followerml evaluate --json`` wrote, ``sim`` (optional) what ``scripts/bench_sim`` wrote,
    ``shipped_flight`` (optional) what ``label flight --json`` wrote for the shipped models in the
    same scoring (the binary stamps its build time, so a flight pick is compared with one flown
    by the same build). Raises ValueError when a run's passes are missing or a file holds no model."""
    missing = [n for n in RUNS if not isinstance(passes.get(n), int)]
    if missing:
        raise ValueError(f"no passes for {', '.join(missing)}")
    evals = label_eval.get("models") or []
    flights = [m for doc in label_flight for m in (doc.get("models") or [])]
    if len(evals) != len(RUNS) or len(flights) != len(RUNS):
        raise ValueError(f"expected {len(RUNS)} models in label eval and label flight, got {len(evals)} and {len(flights)}")
    out: dict[str, Any] = {"campaign_passes": {n: passes[n] for n in RUNS},
                           "date": date or datetime.date.today().isoformat(),
                           "command": "scripts/campaign eval", "note": note,
                           "label_eval": evals, "label_flight": flights}
    if campaign in PAST_THE_SHIPPED:
        out["past_the_shipped"] = PAST_THE_SHIPPED[campaign]
    if greenscreen is not None:
        out["greenscreen_test_banks"] = greenscreen_figures(greenscreen)
    if sim is not None:
        out["closed_loop"] = closed_loop_figures(sim)
    if shipped_flight is not None:
        shipped = [m for doc in shipped_flight for m in (doc.get("models") or [])]
        if len(shipped) != len(RUNS):
            raise ValueError(f"expected {len(RUNS)} shipped models in label flight, got {len(shipped)}")
        out["shipped_label_flight"] = shipped
    return out


def shipped_figures(models_dir: Path, sim_bench: Path) -> dict[str, dict[str, Any]]:
    """The shipped models' figures that a checkpoint must beat, per run name: the labelled webcam
    frames (``webcam_eval_shipped.json``), the flight pick (``webcam_flight.json``) and the
    simulator bench (the ``siamese`` / ``baseline`` rows of ``benches/sim/bench.json``)."""
    out: dict[str, dict[str, Any]] = {}
    webcam = {Path(m["model"]).name: m for m in json.loads((models_dir / "webcam_eval_shipped.json").read_text())["models"]}
    flight = {Path(m["model"]).name: m for m in json.loads((models_dir / "webcam_flight.json").read_text())["models"]}
    sim = closed_loop_figures(json.loads(sim_bench.read_text()))["models"] if sim_bench.is_file() else {}
    for run in RUNS:
        name = f"follower_{run}_96x72.onnx"
        if name in webcam and name in flight:
            out[run] = {"label_eval": webcam[name], "label_flight": flight[name], "closed_loop": sim.get(run)}
    return out


def figures_of(entry: dict[str, Any], run: str) -> dict[str, Any] | None:
    """One run's figures in a record entry (its label eval, flight pick and, when scored, its
    simulator bench), or None when the entry does not hold that run."""
    pick = lambda models: next((m for m in models if f"_{run}" in Path(m["model"]).stem), None)  # noqa: E731
    ev, fl = pick(entry.get("label_eval") or []), pick(entry.get("label_flight") or [])
    if ev is None or fl is None:
        return None
    sim = (entry.get("closed_loop") or {}).get("models") or {}
    return {"label_eval": ev, "label_flight": fl,
            "closed_loop": next((v for k, v in sim.items() if k.endswith(f"_{run}")), None),
            "shipped_label_flight": pick(entry.get("shipped_label_flight") or [])}


def same_chain(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two ``label flight`` results come from the same flight binary and config (their
    SHA-256s; results written before ``label flight`` recorded one count as another chain)."""
    return all(a.get(k) is not None and a.get(k) == b.get(k) for k in ("binary_sha256", "config_sha256"))


def verdict(cand: dict[str, Any], shipped: dict[str, Any]) -> tuple[bool, list[str]]:
    """Whether ``cand`` beats ``shipped`` (issue 12's second done-when, with the flight pick and,
    when both have one, the simulator bench beside it): no figure worse and at least one better.
    Flight picks by two binaries or two configs are not compared (the resize, tracker and gates
    are in them): the candidate then cannot beat the shipped model until both are picked by one.
    Returns the verdict and the figures where the candidate is worse."""
    ce, se, cf, sf = cand["label_eval"], shipped["label_eval"], cand["label_flight"], shipped["label_flight"]
    checks = [  # (name, candidate better-or-equal, strictly better), higher hit / lower far is better
        ("hit rate", ce["hit_rate"] >= se["hit_rate"], ce["hit_rate"] > se["hit_rate"]),
        ("far false positives", ce["far_fp_frames"]["all"] <= se["far_fp_frames"]["all"],
         ce["far_fp_frames"]["all"] < se["far_fp_frames"]["all"]),
        ("static share", ce["static"]["share"] <= se["static"]["share"], ce["static"]["share"] < se["static"]["share"]),
    ]
    if same_chain(cf, sf):
        checks += [("flight hits", cf["hit"] >= sf["hit"], cf["hit"] > sf["hit"]),
                   ("flight far", cf["far"] <= sf["far"], cf["far"] < sf["far"])]
    else:
        checks.append(("flight pick by the same binary and config", False, False))
    cs, ss = cand.get("closed_loop"), shipped.get("closed_loop")
    if cs and ss:
        checks += [("sim track under 30 cm", cs["track_under_30cm"] >= ss["track_under_30cm"],
                    cs["track_under_30cm"] > ss["track_under_30cm"]),
                   ("sim summed track", cs["track_sum_m"] <= ss["track_sum_m"], cs["track_sum_m"] < ss["track_sum_m"])]
    worse = [name for name, ok, _ in checks if not ok]
    return not worse and any(better for _, _, better in checks), worse


def summary_lines(record: dict[str, Any], shipped: dict[str, dict[str, Any]]) -> list[str]:
    """One line per entry and run of a campaign record: the figures and whether they beat the
    shipped model's."""
    def one(f: dict[str, Any]) -> str:
        e, fl, c = f["label_eval"], f["label_flight"], f.get("closed_loop")
        text = (f"hit {100 * e['hit_rate']:.1f} %, far {e['far_fp_frames']['all']}, static {e['static']['share']:.3f}; "
                f"flight {fl['hit']} ({fl['far']} far)")
        if c:
            text += (f"; sim track < 30 cm {c['track_under_30cm']}/{c['scenarios_n']}, loc < 18 cm "
                     f"{c['loc_under_18cm']}, ratio in band {c['range_ratio_in_band']}, summed track "
                     f"{100 * c['track_sum_m']:.1f} cm")
        return text

    lines = []
    for run, s in shipped.items():
        lines.append(f"shipped {run}: {one(s)}")
    for h in record.get("history") or []:
        for run in RUNS:
            f = figures_of(h, run)
            if f is None:
                continue
            line = f"{h.get('date')} {run} {h['campaign_passes'][run] / 1e6:.2f} M: {one(f)}"
            if f.get("shipped_label_flight"):
                line += f" [shipped flight {f['shipped_label_flight']['hit']} in the same scoring]"
            if run in shipped:
                # The shipped model's flight pick from the same scoring, when it has one: the same build.
                ship = dict(shipped[run], **({"label_flight": f["shipped_label_flight"]}
                                             if f.get("shipped_label_flight") else {}))
                beats, worse = verdict(f, ship)
                line += " -> beats the shipped model" if beats else f" -> not better ({', '.join(worse) or 'equal'})"
            lines.append(line)
    return lines


def append(record_path: Path, campaign: str, new: dict[str, Any]) -> dict[str, Any]:
    """Appends ``new`` to the record at ``record_path`` (made when absent) and returns it."""
    doc = json.loads(record_path.read_text()) if record_path.exists() else new_record(campaign)
    doc.setdefault("history", []).append(new)
    record_path.write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m followerml.campaign_eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--campaign", required=True)
    ap.add_argument("--eval-dir", type=Path,
                    help="where label_eval.json and label_flight_NAME.json were written")
    ap.add_argument("--summary", action="store_true",
                    help="append nothing: print each entry of the record with whether it beats the shipped models")
    ap.add_argument("--note", default="")
    ap.add_argument("--greenscreen", type=Path, default=None,
                    help="what followerml evaluate --json wrote for the same checkpoints (optional)")
    ap.add_argument("--sim", type=Path, default=None,
                    help="the bench.json scripts/bench_sim wrote for the same checkpoints (optional)")
    a = ap.parse_args(argv)
    models = Path("models") / a.campaign
    if a.summary:
        try:
            record = json.loads((models / "webcam_eval.json").read_text())
            shipped = shipped_figures(Path("models"), Path("benches") / "sim" / "bench.json")
        except (OSError, KeyError, ValueError) as e:
            print(f"campaign summary: {e}", file=sys.stderr)
            return 1
        print("\n".join(summary_lines(record, shipped)))
        return 0
    if a.eval_dir is None:
        ap.error("--eval-dir is required (or --summary)")
    try:
        passes = {n: json.loads((models / n / "progress.json").read_text())["passes_done"] for n in RUNS}
        shipped = [a.eval_dir / f"label_flight_shipped_{n}.json" for n in RUNS]  # flown by the same build
        new = entry(a.campaign, passes, json.loads((a.eval_dir / "label_eval.json").read_text()),
                    [json.loads((a.eval_dir / f"label_flight_{n}.json").read_text()) for n in RUNS], a.note,
                    greenscreen=json.loads(a.greenscreen.read_text()) if a.greenscreen else None,
                    sim=json.loads(a.sim.read_text()) if a.sim else None,
                    shipped_flight=[json.loads(f.read_text()) for f in shipped] if all(f.is_file() for f in shipped) else None)
    except (OSError, KeyError, ValueError) as e:
        print(f"campaign eval: {e}", file=sys.stderr)
        return 1
    append(models / "webcam_eval.json", a.campaign, new)
    print(f"campaign: appended the figures at {passes} passes to {models / 'webcam_eval.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
