"""Shared by bench, faults and soak: paths, the binary, configs, Y4M bytes, RSS, provenance."""

from __future__ import annotations

import json
import os
import socket
import subprocess
from pathlib import Path

from followerml import flightbin, y4m

REPO = Path(__file__).resolve().parents[2]
CLIP = REPO / "tests" / "fixtures" / "replay_clip.y4m"
SHIPPED_MODEL = REPO / "models" / "follower_siamese_96x72.onnx"


def find_binary(required: bool = True) -> Path | None:
    """The follower binary: followerml.flightbin's choice (``$FOLLOWER_BIN``, else the newer of
    target/release/follower and target/debug/follower)."""
    return flightbin.find_binary(required)


def standin_model(out: Path, width: int = 96, height: int = 72) -> Path:
    """The Table I network with fixed pseudo-random weights (the shape and cost of the real
    model), written by ``cargo run --example standin_model`` (prebuilt by the wrappers)."""
    if out.is_file():
        return out
    exe = REPO / "target" / "release" / "examples" / "standin_model"
    out.parent.mkdir(parents=True, exist_ok=True)
    if exe.is_file():
        subprocess.run([str(exe), str(out), str(width), str(height)], check=True)
    else:
        subprocess.run(["cargo", "run", "--quiet", "--release", "--example", "standin_model", "--", str(out),
                        str(width), str(height)], check=True, cwd=REPO)
    return out


def default_model(scratch: Path) -> tuple[Path, str]:
    if SHIPPED_MODEL.is_file():
        return SHIPPED_MODEL, "models/follower_siamese_96x72.onnx (shipped)"
    return standin_model(scratch / "standin_96x72.onnx"), "Table I stand-in (random weights; no shipped model yet)"


def closed_udp_port() -> int:
    """A loopback UDP port nobody listens on (bound, then released)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def write_config(path: Path, model: Path, recorder_dir: Path, extra: str = "", recorder_extra: str = "") -> Path:
    """A config with this model and recorder folder (the rest at the defaults), plus ``extra``
    (other sections) and ``recorder_extra`` (more ``[recorder]`` keys)."""
    path.write_text(f"[inference]\nmodel = {_toml_str(model)}\n\n[recorder]\ndir = {_toml_str(recorder_dir)}\n"
                    f"{recorder_extra}\n{extra}\n")
    return path


def _toml_str(p: Path) -> str:
    return json.dumps(str(p))


def read_y4m(path: Path) -> tuple[bytes, float, int, int, list[bytes]]:
    """Header line, frame rate, width, height and luma planes (bytes) of a Y4M file (mono,
    4:2:0 or 4:4:4; followerml.y4m reads it)."""
    fields, planes = y4m.read(path)
    frames = [p.tobytes() for p in planes]
    with open(path, "rb") as fh:
        header = fh.readline()
    return header, y4m.frame_rate(fields), int(fields["W"]), int(fields["H"]), frames


def mono_header(w: int, h: int, fps: float) -> bytes:
    return y4m.header(w, h, fps)


def rss_kib(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM) of a live process, KiB."""
    rss = hwm = 0
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
            elif line.startswith("VmHWM:"):
                hwm = int(line.split()[1])
    except OSError:
        pass
    return rss, hwm


def pct(v: list[float], q: float) -> float:
    if not v:
        return float("nan")
    s = sorted(v)
    return s[round((len(s) - 1) * q)]


# -- provenance of a benchmark's JSON: followerml.provenance's (one copy for every benchmark) --
from followerml.provenance import cpu_model, file_provenance, git_commit, sha256_file, utc_iso  # noqa: E402,F401
