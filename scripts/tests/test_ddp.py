"""DistributedDataParallel under torchrun: 2 CPU processes (gloo), 2 optimizer steps."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

SCRIPTS = Path(__file__).resolve().parents[1]


def test_torchrun_two_processes(tmp_path: Path) -> None:
    run = tmp_path / "ddp"
    env = dict(os.environ, PYTHONPATH=str(SCRIPTS), OMP_NUM_THREADS="1")
    # 2 steps x 2 ranks x 4 pairs x 2 images = 32 passes
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "followerml", "train", "--ws", "0.1", "--passes", "32",
           "--out", str(run), "--bank-pairs", "24", "--procedural-only", "--batch", "4",
           "--threads", "1", "--ramp", "50", "--no-progress", "--seed", "1"]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=170)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 2 and ck["world"] == 2 and len(ck["pos"]) == 2
    meta = json.loads((run / "final.json").read_text())
    assert meta["world"] == 2 and meta["passes"] == 32
    # Rank 0 alone writes the log: one line per logged step, no duplicates.
    steps = [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()
             if "L_H" in x]
    assert steps == [2]
