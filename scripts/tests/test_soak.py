"""The soak (``scripts/soak``, hardening.soak), short: about 30 s with the real binary.

- the real-time mode for 20 s writes its JSON with the provenance fields and sane figures (gaps
  measured on the wall clock, about 24 fps, nearly every frame's own setpoint received);
- the real-time mode fails (exit 1, on the gap) when the binary is stopped for 400 ms half-way;
- the accelerated mode writes its JSON with the same provenance;
- the verdict and the gap figures, from made-up numbers (no binary).

The binary tests skip, saying why, without a binary (and so fail under CI=true, see conftest).
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import pytest

from hardening import common, soak

PROVENANCE = ("mode", "command", "commit", "date_utc", "cpu_model", "cores", "loadavg_start", "loadavg_end",
              "binary", "binary_mtime_utc", "binary_sha256", "model", "model_sha256", "passed", "failures", "exit_code")
GAP_KEYS = ("n", "max", "p99", "median", "mean", "over_100", "over_250", "worst")


def _need_binary() -> None:
    if common.find_binary(required=False) is None:
        reason = ("soak skipped: no target/release/follower or target/debug/follower, nor $FOLLOWER_BIN "
                  "(run cargo build)")
        warnings.warn(reason)
        pytest.skip(reason)
    pytest.importorskip("pymavlink", reason="soak skipped: pymavlink is not installed (scripts/setup.sh)")
    builder = common.REPO / "target" / "release" / "examples" / "standin_model"
    if not common.SHIPPED_MODEL.is_file() and not builder.is_file():
        pytest.skip(f"soak skipped: neither {common.SHIPPED_MODEL} nor {builder} (the stand-in model's builder)")


def _check_provenance(d: dict, mode: str) -> None:
    for k in PROVENANCE:
        assert k in d, k
    assert d["mode"] == mode
    assert d["command"].startswith("scripts/soak")
    assert d["commit"] and d["commit"] != "unknown"
    assert d["cores"] >= 1 and len(d["loadavg_start"]) == 3 and len(d["loadavg_end"]) == 3
    assert len(d["binary_sha256"]) == 64 and Path(d["binary"]).is_file()
    assert d["passed"] == (not d["failures"]) == (d["exit_code"] == 0 and not d["failures"])


def test_realtime_soak_writes_sane_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _need_binary()
    out = tmp_path / "rt.json"
    rc = soak.main(["--realtime", "--seconds", "20", "--json", str(out)])
    text = capsys.readouterr().out
    print(text)
    d = json.loads(out.read_text())
    _check_provenance(d, "realtime")
    assert rc == (0 if d["passed"] else 1)
    # The binary runs at the soak's own priority (0 in CI; a suite run under nice shifts both).
    assert d["fps"] == 24 and d["pace"] == "lockstep" and d["follower_nice"] == d["soak_nice"]
    assert d["frames_planned"] == 480 and d["frames_written"] == 480
    assert 19 < d["duration_s"] < 22
    # Setpoints ~ frames: every frame's own setpoint (a few lost at most on a loaded machine).
    assert d["frame_setpoints_received"] >= 0.97 * d["frames_written"]
    assert d["setpoints_received"] >= d["frame_setpoints_received"]
    for key in ("gap_ms", "frame_gap_ms", "gap_kernel_ms"):
        g = d[key]
        assert all(k in g for k in GAP_KEYS), key
        assert g["n"] >= 400, key
        # 24 fps: the median gap is one frame period (41.7 ms).
        assert 35 < g["median"] < 48, (key, g)
        assert g["median"] <= g["p99"] <= g["max"] < 5000, (key, g)
        assert g["over_250"] <= g["over_100"] <= g["n"]
    assert 0 < d["latency_ms"]["median"] <= d["latency_ms"]["max"]
    rss = d["rss_mb"]
    assert 5 < rss["start"] < 500 and 5 < rss["end"] < 500 and rss["peak"] >= rss["end"]
    assert math.isclose(rss["drift"], rss["end"] - rss["start"], abs_tol=0.01)
    assert 0 < d["max_command_mps"] <= 0.2 + 1e-6
    assert d["binary_summary"]["frames"] == 480
    assert d["bounds"]["max_gap_ms"] == 250
    assert ("soak: PASS" if d["passed"] else "soak: FAIL") in text


def test_realtime_soak_fails_on_a_stall(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _need_binary()
    out = tmp_path / "stall.json"
    rc = soak.main(["--realtime", "--seconds", "5", "--inject-stall-ms", "400", "--json", str(out)])
    text = capsys.readouterr().out
    print(text)
    d = json.loads(out.read_text())
    assert rc == 1 and not d["passed"], text[-3000:]
    assert d["gap_ms"]["max"] > 350 and d["frame_gap_ms"]["max"] > 350
    assert d["gap_ms"]["over_250"] >= 1
    assert any("longest gap of the setpoint stream" in w for w in d["failures"]), d["failures"]
    assert "soak: FAIL" in text


def test_accelerated_soak_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _need_binary()
    out = tmp_path / "acc.json"
    rc = soak.main(["--hours", "0.002", "--json", str(out)])
    text = capsys.readouterr().out
    d = json.loads(out.read_text())
    _check_provenance(d, "accelerated")
    assert rc == 0 and d["passed"], text[-3000:]
    assert d["frames_fed"] == d["frames_through_core"] == d["frames_planned"] == round(0.002 * 3600 * 24)
    assert d["frames_without_setpoint"] == 0 and d["max_gap_frame_time_ms"] <= 100


def _figures(**over: object) -> dict:
    gap = {"n": 100, "max": 60.0, "p99": 45.0, "median": 41.7, "mean": 41.7, "over_100": 0, "over_250": 0,
           "worst": [{"gap_ms": 60.0, "at_s": 3.0}]}
    d = {"exit_code": 0, "frames_planned": 100, "frames_written": 100, "gap_ms": dict(gap),
         "frame_gap_ms": dict(gap), "frame_setpoints_received": 100, "setpoint_ratio": 1.0,
         "rss_mb": {"drift": 0.1}, "max_command_mps": 0.2}
    d.update(over)
    return d


def test_realtime_verdict() -> None:
    assert soak.realtime_failures(_figures(), 250) == []
    slow = {"n": 100, "max": 300.0, "p99": 45.0, "median": 41.7, "mean": 44.0, "over_100": 1, "over_250": 1,
            "worst": [{"gap_ms": 300.0, "at_s": 12.0}]}
    (why,) = soak.realtime_failures(_figures(frame_gap_ms=slow), 250)
    assert "frames' own setpoints 300.0 ms > 250 ms" in why
    assert soak.realtime_failures(_figures(frame_gap_ms=slow), 400) == []
    (why,) = soak.realtime_failures(_figures(frame_setpoints_received=98, setpoint_ratio=0.98), 250)
    assert "0.9800 < 0.99" in why
    assert soak.realtime_failures(_figures(frame_setpoints_received=99, setpoint_ratio=0.99), 250) == []
    (why,) = soak.realtime_failures(_figures(rss_mb={"drift": -4.5}), 250)
    assert "RSS drift -4.50 MB" in why
    (why,) = soak.realtime_failures(_figures(max_command_mps=0.25), 250)
    assert "0.2500 m/s" in why
    (why,) = soak.realtime_failures(_figures(binary_summary={"ended_by": "signal"}), 250)
    assert "ended by signal" in why
    why = soak.realtime_failures(_figures(exit_code=1, frames_written=50, frame_setpoints_received=40,
                                          setpoint_ratio=0.8), 250)
    assert len(why) == 3 and "exited with 1" in why[0] and "only 50 of 100" in why[1]


def test_gap_stats() -> None:
    ts = [0.0, 0.04, 0.08, 0.2, 0.24, 0.6]
    g = soak.gap_stats(ts, 0.0)
    assert g["n"] == 5 and math.isclose(g["max"], 360.0) and g["over_100"] == 2 and g["over_250"] == 1
    assert g["worst"][0] == {"gap_ms": 360.0, "at_s": 0.6}
    assert soak.gap_stats([1.0], 0.0)["max"] is None
