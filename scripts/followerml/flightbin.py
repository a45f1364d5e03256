"""The flight binary as the Python side sees it, said once: where it is, and how to write the
TOML config it reads. Used by the simulator (followersim.binary), the hardening scripts
(hardening.common) and the range fit (followerml.rangefit); the packages import this and never
each other's copies.

- The binary: ``$FOLLOWER_BIN``, else the newer of ``target/release/follower`` and
  ``target/debug/follower`` (``cargo test`` builds the debug one; a release binary older than
  it is stale, and a note says so once). Nothing here builds it: ``scripts/setup.sh`` does.
- Configs: :func:`merge_config` layers tables, :func:`dump_toml` writes the subset of TOML the
  config uses (tables, numbers, booleans, strings, arrays), :func:`absolutise` resolves the
  config's relative paths against the folder its paths are relative to (the repository for
  ``config/follower.toml``), so a config written elsewhere means the same files.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from .paths import REPO_ROOT

# (section, key) of every config value that is a path relative to the config's base folder.
PATH_KEYS = (("inference", "model"), ("inference", "onnxruntime_library"), ("link", "signing_key_file"),
             ("recorder", "dir"))

_NOTED_STALE = False


def find_binary(required: bool = False) -> Path | None:
    """The follower binary (see the module notes); None, or SystemExit with ``required``, when
    there is none."""
    env = os.environ.get("FOLLOWER_BIN")
    cands = [Path(env)] if env else [REPO_ROOT / "target" / sub / "follower" for sub in ("release", "debug")]
    found = [c for c in cands if c.is_file() and os.access(c, os.X_OK)]
    if not found:
        if required:
            raise SystemExit(f"no follower binary at {', '.join(map(str, cands))}: run scripts/setup.sh "
                             "(or cargo build --release)")
        return None
    newest = max(found, key=lambda p: p.stat().st_mtime)
    global _NOTED_STALE
    if len(found) == 2 and newest != found[0] and not _NOTED_STALE:
        _NOTED_STALE = True
        print(f"note: {found[0]} is older than {newest}; using the newer one (rebuild release with "
              "cargo build --release)", file=sys.stderr)
    return newest


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write non-finite {v} to TOML")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(data: dict[str, Any]) -> str:
    lines: list[str] = []
    for k, v in data.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {toml_value(v)}")

    def table(prefix: str, d: dict[str, Any]) -> None:
        sc = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if sc or not d:
            lines.append("")
            lines.append(f"[{prefix}]")
            for k, v in sc.items():
                lines.append(f"{k} = {toml_value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}", v)

    for k, v in data.items():
        if isinstance(v, dict):
            table(k, v)
    return "\n".join(lines) + "\n"


def merge_config(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """`over` on top of `base`, table by table."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_config(out[k], v)
        else:
            out[k] = v
    return out


def absolutise(cfg: dict[str, Any], base_dir: Path) -> None:
    """Relative paths in a config (:data:`PATH_KEYS`) made absolute against ``base_dir``."""
    for sec, key in PATH_KEYS:
        v = cfg.get(sec, {}).get(key)
        if isinstance(v, str) and v and not Path(v).is_absolute():
            cfg[sec][key] = str((base_dir / v).resolve())


def project_config(over: dict[str, Any] | None = None) -> dict[str, Any]:
    """The repository's config/follower.toml (empty when absent) with absolute paths, and
    ``over`` on top."""
    import tomllib

    cfg: dict[str, Any] = {}
    base = REPO_ROOT / "config" / "follower.toml"
    if base.is_file():
        with open(base, "rb") as fh:
            cfg = tomllib.load(fh)
        absolutise(cfg, REPO_ROOT)
    return merge_config(cfg, over or {})


def parse_set(items: list[str]) -> dict[str, Any]:
    """``--set SECTION.KEY=VALUE`` (VALUE a TOML value: 2, 0.5, "track", true) as a nested
    table of the binary's config; raises ValueError naming a malformed one."""
    import tomllib

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        path = key.strip().split(".")
        if not sep or len(path) < 2 or not all(path):
            raise ValueError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        try:
            v = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"--set {item!r}: {value.strip()!r} is not a TOML value ({e})") from None
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = v
    return out
