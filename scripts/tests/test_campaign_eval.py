"""The campaign's webcam record (followerml.campaign_eval): entries append, earlier ones stay,
and a scoring with a model missing is refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from followerml import campaign_eval


def _eval(*names: str) -> dict:
    return {"labels": "x", "models": [{"model": n, "hit_rate": 0.9} for n in names]}


def _flight(name: str) -> dict:
    return {"labels": "x", "models": [{"model": name, "hit": 150}]}


def test_entries_append_and_earlier_ones_stay(tmp_path: Path) -> None:
    rec = tmp_path / "webcam_eval.json"
    passes = {"siamese": 100, "baseline": 120}
    first = campaign_eval.entry("campaign2", passes, _eval("s.onnx", "b.onnx"), [_flight("s.onnx"), _flight("b.onnx")],
                                "one", date="2026-12-21")
    campaign_eval.append(rec, "campaign2", first)
    second = campaign_eval.entry("campaign2", {"siamese": 200, "baseline": 220}, _eval("s.onnx", "b.onnx"),
                                 [_flight("s.onnx"), _flight("b.onnx")], "two", date="2026-12-22")
    doc = campaign_eval.append(rec, "campaign2", second)
    assert json.loads(rec.read_text()) == doc
    assert [h["note"] for h in doc["history"]] == ["one", "two"]
    assert doc["history"][0]["campaign_passes"] == passes
    assert doc["history"][1]["label_flight"] == [{"model": "s.onnx", "hit": 150}, {"model": "b.onnx", "hit": 150}]
    assert doc["history"][1]["past_the_shipped"] == 550016
    other = campaign_eval.entry("campaign", passes, _eval("s", "b"), [_flight("s"), _flight("b")], "")
    assert "past_the_shipped" not in other


def test_a_scoring_with_a_model_or_passes_missing_is_refused() -> None:
    with pytest.raises(ValueError, match="2 models"):
        campaign_eval.entry("campaign2", {"siamese": 1, "baseline": 2}, _eval("s"), [_flight("s"), _flight("b")], "")
    with pytest.raises(ValueError, match="baseline"):
        campaign_eval.entry("campaign2", {"siamese": 1}, _eval("s", "b"), [_flight("s"), _flight("b")], "")


def test_the_cli_reads_progress_and_eval_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for n, p in (("siamese", 10), ("baseline", 20)):
        (tmp_path / "models" / "c9" / n).mkdir(parents=True)
        (tmp_path / "models" / "c9" / n / "progress.json").write_text(json.dumps({"passes_done": p}))
    ev = tmp_path / "ev"
    ev.mkdir()
    (ev / "label_eval.json").write_text(json.dumps(_eval("s", "b")))
    assert campaign_eval.main(["--campaign", "c9", "--eval-dir", str(ev)]) == 1  # no flight files yet
    assert not (tmp_path / "models" / "c9" / "webcam_eval.json").exists()
    for n in ("siamese", "baseline"):
        (ev / f"label_flight_{n}.json").write_text(json.dumps(_flight(n)))
    assert campaign_eval.main(["--campaign", "c9", "--eval-dir", str(ev), "--note", "n"]) == 0
    doc = json.loads((tmp_path / "models" / "c9" / "webcam_eval.json").read_text())
    assert doc["history"][0]["campaign_passes"] == {"siamese": 10, "baseline": 20}


def test_greenscreen_figures_take_each_run_and_its_groups_best_f1() -> None:
    curve = {"threshold": [0.0, 0.5, 0.85], "precision": [0.1, 0.5, 0.6], "recall": [1.0, 0.5, 0.3]}
    at = {"precision": 0.6, "recall": 0.3, "f1": 0.4, "frames_with_far_fp": 7, "fp_pixels": 1}
    evaluated = {"h_m": 0.85, "test_pairs_per_fold": 500, "groups": {"ws=0.1": {"curve": curve}},
                 "runs": {"out/x/campaign2_siamese": {"ws": 0.1, "passes": 10, "held_out": False, "at_h_m": at},
                          "out/x/campaign2_baseline": {"ws": 0.0, "passes": 12, "held_out": False, "at_h_m": at}}}
    g = campaign_eval.greenscreen_figures(evaluated)
    s = g["runs"]["campaign2_siamese"]
    assert s["at_h_m"] == {"precision": 0.6, "recall": 0.3, "f1": 0.4, "frames_with_far_fp": 7}
    # F1 along the curve: 0.18, 0.5, 0.4: the best is at 0.5.
    assert s["best_on_curve"]["threshold"] == 0.5 and s["best_on_curve"]["f1"] == pytest.approx(0.5)
    assert "best_on_curve" not in g["runs"]["campaign2_baseline"], "no ws=0.0 group to read"
    e = campaign_eval.entry("campaign2", {"siamese": 1, "baseline": 2}, _eval("s", "b"), [_flight("s"), _flight("b")],
                            "", greenscreen=evaluated)
    assert e["greenscreen_test_banks"] == g
    with pytest.raises(ValueError, match="no run"):
        campaign_eval.greenscreen_figures({"runs": {}})


def _bench_row(model: str, scenario: str, track: float, loc: float, ratio: float | None) -> dict:
    return {"scenario": scenario, "model": model, "track_error_mean_m": track, "localization_error_mean_m": loc,
            "range_ratio_median": ratio, "blob_silhouette_median": 1.0, "detection_rate": 1.0,
            "false_lock_frac": 0.0, "wall_s": 3.0}


def test_closed_loop_figures_count_each_models_scenarios_against_the_bars() -> None:
    rows = [_bench_row("s", "a", 0.29, 0.17, 0.95), _bench_row("s", "b", 0.31, 0.19, 1.12),
            _bench_row("s", "c", 0.10, 0.20, None), _bench_row("b", "a", 0.50, 0.50, 0.89)]
    c = campaign_eval.closed_loop_figures({"rows": rows})
    s, b = c["models"]["s"], c["models"]["b"]
    assert (s["scenarios_n"], s["track_under_30cm"], s["loc_under_18cm"], s["range_ratio_in_band"]) == (3, 2, 1, 1)
    assert s["track_sum_m"] == pytest.approx(0.70) and s["loc_sum_m"] == pytest.approx(0.56)
    assert (b["track_under_30cm"], b["loc_under_18cm"], b["range_ratio_in_band"]) == (0, 0, 0)
    assert "wall_s" not in s["scenarios"]["a"], "timings are machine noise, not a figure of the checkpoint"
    e = campaign_eval.entry("campaign2", {"siamese": 1, "baseline": 2}, _eval("s", "b"), [_flight("s"), _flight("b")],
                            "", sim={"rows": rows})
    assert e["closed_loop"] == c
    with pytest.raises(ValueError, match="no row"):
        campaign_eval.closed_loop_figures({"rows": []})


def _figures(hit: float, far: int, flight: int, flight_far: int, sim: tuple[int, float] | None = None) -> dict:
    f = {"label_eval": {"model": "x", "hit_rate": hit, "far_fp_frames": {"all": far}, "static": {"share": 0.0}},
         "label_flight": {"model": "x", "hit": flight, "far": flight_far, "binary_sha256": "b1",
                          "config_sha256": "c1"}, "closed_loop": None}
    if sim is not None:
        f["closed_loop"] = {"track_under_30cm": sim[0], "track_sum_m": sim[1], "scenarios_n": 10,
                            "loc_under_18cm": 0, "range_ratio_in_band": 1}
    return f


def test_a_checkpoint_beats_the_shipped_model_only_when_no_figure_is_worse() -> None:
    shipped = _figures(0.994, 3, 167, 0, (3, 4.67))
    assert campaign_eval.verdict(_figures(0.994, 3, 167, 0, (3, 4.67)), shipped) == (False, []), "equal is not better"
    assert campaign_eval.verdict(_figures(1.0, 2, 167, 0, (6, 3.36)), shipped) == (True, [])
    # The 2.85 M Siamese checkpoint: better in the simulator, worse on the webcam frames.
    beats, worse = campaign_eval.verdict(_figures(0.958, 1, 117, 29, (6, 3.36)), shipped)
    assert not beats and worse == ["hit rate", "flight hits", "flight far"]
    # Without the candidate's simulator figures only the webcam ones count.
    assert campaign_eval.verdict(_figures(1.0, 3, 167, 0), shipped) == (True, [])
    # A flight pick by another binary (another resize, tracker or gates) is not comparable.
    other = _figures(1.0, 2, 167, 0, (6, 3.36))
    other["label_flight"]["binary_sha256"] = "b2"
    assert campaign_eval.verdict(other, shipped) == (False, ["flight pick by the same binary and config"])
    del other["label_flight"]["binary_sha256"]
    assert campaign_eval.verdict(other, shipped)[0] is False, "a result without the binary's hash"
    # ... nor one by the same binary with another config (track.centroid_std_px, say).
    other["label_flight"].update(binary_sha256="b1", config_sha256="c2")
    assert campaign_eval.verdict(other, shipped) == (False, ["flight pick by the same binary and config"])
    del other["label_flight"]["config_sha256"]
    assert campaign_eval.verdict(other, shipped)[0] is False, "a result without the config's hash"


def test_the_summary_reads_each_entry_and_the_shipped_figures(tmp_path: Path) -> None:
    rows = [_bench_row("campaign2_siamese", "a", 0.2, 0.3, 1.0), _bench_row("campaign2_baseline", "a", 0.4, 0.3, 1.0)]
    ev = {"models": [{"model": f"out/campaign2_{n}.onnx", "hit_rate": 1.0, "far_fp_frames": {"all": 0},
                      "static": {"share": 0.0}} for n in ("siamese", "baseline")]}
    fl = [{"models": [{"model": f"out/campaign2_{n}.onnx", "hit": 167, "far": 0, "binary_sha256": "b1",
                       "config_sha256": "c1"}]} for n in ("siamese", "baseline")]
    e = campaign_eval.entry("campaign2", {"siamese": 2_950_000, "baseline": 2_440_000}, ev, fl, "", date="2026-12-22",
                            sim={"rows": rows})
    (tmp_path / "webcam_eval_shipped.json").write_text(json.dumps({"models": [
        {"model": f"models/follower_{n}_96x72.onnx", "hit_rate": 0.994, "far_fp_frames": {"all": 3},
         "static": {"share": 0.0}} for n in ("siamese", "baseline")]}))
    (tmp_path / "webcam_flight.json").write_text(json.dumps({"models": [
        {"model": f"models/follower_{n}_96x72.onnx", "hit": 167, "far": 0, "binary_sha256": "b1",
         "config_sha256": "c1"} for n in ("siamese", "baseline")]}))
    bench = tmp_path / "bench.json"
    bench.write_text(json.dumps({"rows": [_bench_row("siamese", "a", 0.35, 0.4, 1.2),
                                          _bench_row("baseline", "a", 0.3, 0.4, 1.2)]}))
    shipped = campaign_eval.shipped_figures(tmp_path, bench)
    lines = campaign_eval.summary_lines({"history": [e]}, shipped)
    assert lines[0].startswith("shipped siamese: hit 99.4 %, far 3") and "sim track < 30 cm 0/1" in lines[0]
    assert lines[2].startswith("2026-12-22 siamese 2.95 M: hit 100.0 %") and lines[2].endswith("beats the shipped model")
    # The baseline checkpoint's summed track (40 cm) is worse than the shipped baseline's (30 cm).
    assert lines[3].startswith("2026-12-22 baseline 2.44 M") and lines[3].endswith("not better (sim summed track)")


def test_a_flight_pick_is_compared_with_the_shipped_models_flown_in_the_same_scoring(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The binary stamps its build time: a scoring flies the shipped models with its own build,
    and the verdict takes that pick instead of the committed one of another build."""
    ev = {"models": [{"model": f"out/campaign2_{n}.onnx", "hit_rate": 1.0, "far_fp_frames": {"all": 0},
                      "static": {"share": 0.0}} for n in ("siamese", "baseline")]}
    fl = lambda stem, hit: [{"models": [{"model": f"{stem}_{n}.onnx", "hit": hit, "far": 0,  # noqa: E731
                                         "binary_sha256": "new", "config_sha256": "c1"}]} for n in ("siamese", "baseline")]
    e = campaign_eval.entry("campaign2", {"siamese": 5, "baseline": 6}, ev, fl("out/campaign2", 166), "",
                            shipped_flight=fl("models/follower", 165))
    assert [m["model"] for m in e["shipped_label_flight"]] == ["models/follower_siamese.onnx", "models/follower_baseline.onnx"]
    shipped = {n: {"label_eval": {"hit_rate": 0.994, "far_fp_frames": {"all": 3}, "static": {"share": 0.0}},
                   "label_flight": {"hit": 166, "far": 0, "binary_sha256": "old", "config_sha256": "c1"},
                   "closed_loop": None} for n in ("siamese", "baseline")}
    lines = campaign_eval.summary_lines({"history": [e]}, shipped)
    assert lines[2].endswith("[shipped flight 165 in the same scoring] -> beats the shipped model"), lines[2]
    del e["shipped_label_flight"]  # an entry from before: the committed pick is of another build
    assert campaign_eval.summary_lines({"history": [e]}, shipped)[2].endswith(
        "not better (flight pick by the same binary and config)")
    with pytest.raises(ValueError, match="shipped models"):
        campaign_eval.entry("campaign2", {"siamese": 5, "baseline": 6}, ev, fl("out/campaign2", 166), "",
                            shipped_flight=fl("models/follower", 165)[:1])
    # The CLI picks the shipped flights up from the eval folder when both are there.
    monkeypatch.chdir(tmp_path)
    runs = tmp_path / "models" / "campaign2"
    for n, p in (("siamese", 5), ("baseline", 6)):
        (runs / n).mkdir(parents=True)
        (runs / n / "progress.json").write_text(json.dumps({"passes_done": p}))
    d = tmp_path / "ev"
    d.mkdir()
    (d / "label_eval.json").write_text(json.dumps(ev))
    for n, cand, ship in zip(("siamese", "baseline"), fl("out/campaign2", 166), fl("models/follower", 165)):
        (d / f"label_flight_{n}.json").write_text(json.dumps(cand))
        (d / f"label_flight_shipped_{n}.json").write_text(json.dumps(ship))
    assert campaign_eval.main(["--campaign", "campaign2", "--eval-dir", str(d)]) == 0
    doc = json.loads((runs / "webcam_eval.json").read_text())
    assert doc["history"][0]["shipped_label_flight"][0]["hit"] == 165
