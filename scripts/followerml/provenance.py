"""Provenance of a committed benchmark result, said once: the commit (dirty or not), the CPU,
the cores, the load, the date and the command, and a file's path, mtime and SHA-256. Used by
scripts/bench, scripts/soak (hardening), scripts/bench_sim and scripts/bench_range
(followersim), so every figure in the README points to a JSON that says where it came from.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from .paths import REPO_ROOT as REPO


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.TimeoutExpired):
        return ""


def git_commit() -> str:
    """``git rev-parse --short HEAD``, plus ``-dirty`` when ``git status --porcelain`` lists anything."""
    head = _git("rev-parse", "--short", "HEAD").strip() or "unknown"
    return head + ("-dirty" if _git("status", "--porcelain").strip() else "")


def cpu_model() -> str:
    """``/proc/cpuinfo``'s "model name", else ``lscpu``'s, else "unknown"."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return "unknown"


def utc_iso(t: float) -> str:
    """A Unix time as ISO 8601 UTC, to the second."""
    return dt.datetime.fromtimestamp(t, dt.timezone.utc).isoformat(timespec="seconds")


def sha256_file(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def file_provenance(p: Path | None) -> dict:
    """Path, mtime (UTC) and SHA-256 of a file (nulls when it is missing)."""
    if p is None or not Path(p).is_file():
        return {"path": str(p) if p is not None else None, "mtime_utc": None, "sha256": None}
    return {"path": str(p), "mtime_utc": utc_iso(Path(p).stat().st_mtime), "sha256": sha256_file(Path(p))}


def record(command: list[str] | None = None) -> dict[str, Any]:
    """Where and when a result was measured: ``command`` (default: this process's argv),
    ``commit``, ``cpu_model``, ``cores``, ``loadavg`` (1, 5, 15 min) and ``date_utc``."""
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"command": " ".join(command if command is not None else sys.argv), "commit": git_commit(),
            "cpu_model": cpu_model(), "cores": os.cpu_count(), "loadavg": load, "date_utc": utc_iso(time.time())}
