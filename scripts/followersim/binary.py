"""Finding, configuring and launching the real ``follower fly`` binary, unchanged.

- The binary: followerml.flightbin.find_binary (``$FOLLOWER_BIN``, else the newer of
  ``target/release/follower`` and ``target/debug/follower``). The simulator never builds it:
  ``scripts/setup.sh`` (the README's setup) does.
- The models: ``models/follower_siamese_96x72.onnx`` (w_s = 0.1) and
  ``models/follower_baseline_96x72.onnx`` (w_s = 0); ``--model`` takes any path.
- The configuration: the project's ``config/follower.toml`` (when present) with the scenario's
  settings layered on top — camera field of view and mount, formation offset, model, the link
  address and the recorder folder — written to ``OUT/follower.toml`` with absolute paths, so
  what the binary ran with is kept next to the results.
- The process: ``follower fly --config OUT/follower.toml --source y4m:- --link
  udpout:127.0.0.1:PORT``; Y4M frames go to its stdin (which ``follower fly`` paces
  ``lockstep`` by default: each frame as it is read, so this writer's frame clock is the clock;
  a ``y4m:PATH`` file would play in real time), its log to ``OUT/follower.log``, and its
  per-frame telemetry (the replay schema: ``detected``, ``leader_body_m``, ``track``, ...)
  comes from the flight recorder folder ``OUT/recorder/``.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import tomllib
from pathlib import Path
from typing import Any, BinaryIO

from followerml import flightbin
from followerml import paths as fml_paths

from .scenario import Scenario

REPO = fml_paths.REPO_ROOT
MODELS = {
    "siamese": REPO / "models" / "follower_siamese_96x72.onnx",
    "baseline": REPO / "models" / "follower_baseline_96x72.onnx",
}


find_binary = flightbin.find_binary

# Range estimators the benches compare -> (label suffix, the binary's config for it): range
# from area with the one blob area gain (the default, unlabelled), and the model's fitted range
# model (blob features -> silhouette pixels; range from area with the gain when the file has
# none). With the real quadcopter's cut-outs, "fitted" is the model's greenscreen fit
# (scene.GreenscreenLeader.leader_config).
RANGE_ESTIMATORS: dict[str, tuple[str, dict[str, Any] | None]] = {
    "area": ("", {"inference": {"range_model": "area"}}),
    "fitted": (":fitted", {"inference": {"range_model": "model"}}),
}


def resolve_model(model: str | None) -> Path:
    """A model path from ``--model``: a path, or the names ``siamese`` / ``baseline``."""
    if model is None:
        return MODELS["siamese"]
    if model in MODELS:
        return MODELS[model]
    return Path(model).resolve()


# The config writer is followerml.flightbin's (one copy for the simulator, the hardening scripts
# and the range fit).
dump_toml = flightbin.dump_toml
merge_config = flightbin.merge_config
_absolutise = flightbin.absolutise


def write_config(sc: Scenario, out_dir: Path, model: Path, link: str,
                 base_config: Path | None = None, extra: dict[str, Any] | None = None) -> Path:
    """The binary's config for this run: the project config plus the scenario's settings."""
    base_config = base_config or (REPO / "config" / "follower.toml")
    cfg: dict[str, Any] = {}
    if base_config.is_file():
        with open(base_config, "rb") as fh:
            cfg = tomllib.load(fh)
        _absolutise(cfg, base_config.resolve().parent.parent)
    over: dict[str, Any] = {
        "camera": {"hfov_deg": sc.camera.hfov_deg, "vfov_deg": sc.camera.vfov_deg,
                   "mount_roll_deg": 0.0, "mount_pitch_deg": sc.camera.mount_pitch_deg,
                   "mount_yaw_deg": 0.0, "offset_body_m": [0.0, 0.0, 0.0]},
        "inference": {"model": str(model), "input_width": sc.camera.width,
                      "input_height": sc.camera.height},
        "control": {"formation_offset_m": list(sc.formation.offset_m)},
    }
    if "link" in cfg or _binary_knows("link"):
        over["link"] = {"address": link}
    if "recorder" in cfg or _binary_knows("recorder"):
        over["recorder"] = {"dir": str((out_dir / "recorder").resolve())}
    cfg = merge_config(cfg, over)
    if extra:
        cfg = merge_config(cfg, extra)
    p = out_dir / "follower.toml"
    p.write_text("# Written by the simulator for one run (scripts/followersim/binary.py).\n" + dump_toml(cfg))
    return p


def _binary_knows(section: str) -> bool:
    """Whether the binary's config has this section (read from the sources, not guessed)."""
    cfg_rs = REPO / "src" / "config.rs"
    try:
        text = cfg_rs.read_text()
    except OSError:
        return False
    return f"pub {section}:" in text


class FlyProcess:
    """``follower fly`` with Y4M on stdin and MAVLink over UDP to the emulated autopilot."""

    def __init__(self, binary: Path, config: Path, link: str, out_dir: Path,
                 extra_args: list[str] | None = None) -> None:
        self.log_path = out_dir / "follower.log"
        self.log = open(self.log_path, "wb")
        self.args = [str(binary), "fly", "--config", str(config), "--source", "y4m:-", "--link", link]
        self.args += extra_args or []
        env = dict(os.environ)
        env.setdefault("RUST_LOG", "info,ort=warn")
        env["NO_COLOR"] = "1"
        self.proc = subprocess.Popen(self.args, stdin=subprocess.PIPE, stdout=self.log,
                                     stderr=subprocess.STDOUT, cwd=str(out_dir), env=env)
        assert self.proc.stdin is not None
        self.stdin: BinaryIO = self.proc.stdin

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close_input(self) -> None:
        try:
            self.stdin.close()
        except (BrokenPipeError, OSError):
            pass

    def wait(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self) -> int:
        self.close_input()
        rc = self.wait(10.0)
        if rc is None:
            self.proc.terminate()
            rc = self.wait(5.0)
        if rc is None:
            self.proc.kill()
            rc = self.proc.wait()
        self.log.close()
        return int(rc)

    def log_tail(self, n: int = 30) -> str:
        try:
            self.log.flush()
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


def find_telemetry(out_dir: Path) -> Path | None:
    """The per-frame telemetry the binary wrote (flight recorder folder or --telemetry file)."""
    direct = out_dir / "telemetry.jsonl"
    if direct.is_file():
        return direct
    rec = out_dir / "recorder"
    if rec.is_dir():
        found = sorted(rec.rglob("telemetry*.jsonl"), key=lambda p: p.stat().st_mtime)
        if found:
            return found[-1]
    return None


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    out = []
    with open(path) as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a torn last line after a crash: keep what is whole
    return out
