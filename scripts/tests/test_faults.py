"""Fault injection in CI (issue 7): the short version of ``scripts/faults`` (about 45 s).

``follower fly`` (the newer of target/release and target/debug: ``scripts/test.sh`` runs
``cargo test`` first, which builds the debug binary) flies against the pymavlink PX4 stand-in
while frames stall, noise and NaN-producing frames arrive, random bytes hit the link, the link
drops, the autopilot reboots, a frame is truncated, a frame header is corrupt, the recorder's
disk fills and SIGTERM ends the flight. Every check is made from the autopilot's side: zero
within 2 frame periods of the moment the fault can be known, nothing above 0.2 m/s, recovery
where possible, recorder files readable. It skips, saying why, without a binary.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from hardening import common, faults


def test_faults_quick(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if common.find_binary(required=False) is None:
        reason = "fault injection skipped: no target/release/follower or target/debug/follower (run cargo build)"
        warnings.warn(reason)
        pytest.skip(reason)
    rc = faults.main(["--quick", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    print(out)
    assert rc == 0, out[-6000:]
    assert "faults: 11 passed, 0 failed" in out, out[-3000:]
