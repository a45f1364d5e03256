"""Closed-loop CI test (issue 5): the real ``follower fly`` binary flies the short CI scenario
(``scripts/scenarios/ci_short.toml``, 25 simulated seconds) in the simulator.

- With exact segmentation (``followersim.ideal``: the procedural leader uniformly dark over a
  flat background, and a threshold ONNX "model" through the real ONNX Runtime path), the run
  fails CI if the mean track error exceeds 0.30 m or the mean localisation error 0.18 m (the
  paper's figures): this holds the geometry, the filter, the controller, the MAVLink link and
  the lockstep to the paper's bar.
- With the shipped Siamese model over the scenario's real clutter, it fails CI if any velocity
  command the autopilot received exceeded 0.2 m/s, or any non-zero command went out before the
  pilot's OFFBOARD switch, or if its track or localisation error regresses past bounds about 25 %
  above what it measured (so a model or chain change that makes flight worse fails the test
  command; a change that makes it better should lower them). The committed model does not reach
  the paper's figures yet (models/*.md, README); ``FOLLOWER_STRICT_SIM=1`` asserts those for it too.
- The exact-segmentation run has the same kind of regression bounds, tighter than the paper's.

Measured (track / localisation mean): exact segmentation 17.1 / 11.4 cm on two machines; shipped
Siamese model 30.3 / 43.0 cm (bench of 2026-12-17) and 33.6 / 41.1 cm (this 2-core AMD EPYC,
2026-12-18, same binary behaviour and Python code: the closed loop amplifies the float
differences of another CPU), and 27.4 / 43.9 cm since fixes whose range disagrees with the
track update it by their bearing (2026-12-18), so the bounds are 25 % above the larger of each.
Since groups near the chosen blob join it (``measure.track_join_gap_px = 2``, 2026-12-21,
benches/sim/track_join/): exact segmentation 16.0 / 9.7 cm, whose bounds follow (1.25x); the
shipped model 27.1 / 40.4 cm, inside its bounds. With the area model's top, bottom and elevation
gain (benches/sim/area_model_variants.txt): 15.9 / 9.5 cm and 27.3 / 32.1 cm, inside them.

It also checks the lockstep itself: every frame got its setpoint stamped with the frame time,
and the same run twice gives the same numbers.

It skips, printing the reason (as a warning, which pytest's summary shows), when neither
target/release/follower nor target/debug/follower exists (``scripts/test.sh`` runs ``cargo test``
first, which builds the debug binary; release is preferred when present) or when the shipped
model is missing.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path

import pytest

from followersim import binary as binmod
from followersim import ideal
from followersim import metrics
from followersim import scenario as scmod
from followersim.__main__ import summary_line, write_outputs
from followersim.runner import run

SCEN = Path(__file__).resolve().parents[1] / "scenarios" / "ci_short.toml"
# Regression bounds, metres (module docstring: 1.25 x the larger measured value).
EXACT_TRACK_MAX_M, EXACT_LOC_MAX_M = 0.200, 0.122
SHIPPED_TRACK_MAX_M, SHIPPED_LOC_MAX_M = 0.42, 0.54


def _need_binary_and_model() -> tuple[Path, Path]:
    exe = binmod.find_binary()
    model = binmod.MODELS["siamese"]
    reason = None
    if exe is None:
        reason = ("closed-loop simulator test skipped: no target/release/follower or target/debug/follower "
                  "(run cargo build, or scripts/setup.sh)")
    elif not model.is_file():
        reason = f"closed-loop simulator test skipped: shipped model {model} is missing"
    if reason:
        warnings.warn(reason)
        print(reason)
        pytest.skip(reason)
    return exe, model  # type: ignore[return-value]


def _fly_ci_scenario(tmp_path: Path, model: Path, ideal_segmentation: bool, strict: bool,
                     bounds: tuple[float, float]) -> None:
    exe, _ = _need_binary_and_model()
    sc = scmod.load(SCEN)
    assert 20.0 <= sc.duration_s <= 30.0
    if ideal_segmentation:
        sc = ideal.ideal_scenario(sc)
    res = run(sc, tmp_path, model=model, controller="binary", progress=False)
    doc = write_outputs(res, tmp_path, plots=False)
    print(f"{exe.name} ({exe.parent.name}), {model.name}: {summary_line(doc)}")
    assert res.info["exit_code"] == 0, (tmp_path / "follower.log").read_text()[-3000:]
    assert not res.info["companion_bad_heartbeat"]
    # Lockstep: one setpoint stamped with each frame's time, and all of them obeyed PX4's rules.
    assert res.missed_frames == 0, f"{res.missed_frames} frames got no frame-stamped setpoint"
    assert doc["refused_setpoints"] == 0, res.info["refused_setpoints"]
    assert doc["offboard_frac"] == 1.0 and doc["offboard_losses"] == 0
    assert doc["nonzero_cmds_outside_offboard"] == 0, "commands before the pilot's OFFBOARD switch"
    assert res.info["telemetry_frames"] >= sc.n_frames - 1, "the binary's telemetry is missing frames"
    # The speed limit always; the paper's figures where the segmentation is exact (or strict).
    assert doc["max_cmd_mps"] <= metrics.CMD_LIMIT_MPS + 1e-6 and doc["cmd_limit_ok"]
    track_max, loc_max = bounds
    assert doc["track_error_mean_m"] is not None and doc["track_error_mean_m"] <= track_max, (
        f"track error {doc['track_error_mean_m']:.3f} m regressed past {track_max} m")
    assert doc["localization_error_mean_m"] is not None and doc["localization_error_mean_m"] <= loc_max, (
        f"localisation error {doc['localization_error_mean_m']:.3f} m regressed past {loc_max} m")
    if not strict:
        return
    assert doc["track_error_mean_m"] is not None and doc["track_error_mean_m"] <= 0.30
    assert doc["localization_error_mean_m"] is not None and doc["localization_error_mean_m"] <= 0.18
    assert doc["detection_rate"] is not None and doc["detection_rate"] > 0.5


def test_ci_scenario_meets_the_papers_figures_with_exact_segmentation(tmp_path: Path) -> None:
    model = ideal.write_threshold_model(tmp_path / "threshold.onnx")
    _fly_ci_scenario(tmp_path / "run", model, ideal_segmentation=True, strict=True,
                     bounds=(EXACT_TRACK_MAX_M, EXACT_LOC_MAX_M))


def test_ci_scenario_with_the_shipped_model_stays_safe_and_does_not_regress(tmp_path: Path) -> None:
    _, model = _need_binary_and_model()
    _fly_ci_scenario(tmp_path, model, ideal_segmentation=False,
                     strict=os.environ.get("FOLLOWER_STRICT_SIM") == "1",
                     bounds=(SHIPPED_TRACK_MAX_M, SHIPPED_LOC_MAX_M))


def test_lockstep_run_is_repeatable(tmp_path: Path) -> None:
    _, model = _need_binary_and_model()
    sc = dataclasses.replace(scmod.load(SCEN), duration_s=6.0)
    docs, recs = [], []
    for name in ("a", "b"):
        res = run(sc, tmp_path / name, model=model, controller="binary", progress=False)
        docs.append(metrics.compute(res))
        recs.append([(r.k, r.mode, r.follower_world, r.cmd_body) for r in res.records])
    assert recs[0] == recs[1], "two runs of the same scenario differ: lockstep is broken"
    for k in ("track_error_mean_m", "localization_error_mean_m", "detection_rate", "max_cmd_mps"):
        assert docs[0][k] == docs[1][k], k
