"""Where things live: the repository root, the authors' shared data, and the output folder.

The authors' footage is never copied into the repository; it is read from
``<repo>/../shared/data/quadcopterVision`` (or ``$FOLLOWER_DATA``). Everything generated from it
goes under ``<repo>/out/`` which git ignores.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT: Path = Path(__file__).resolve().parents[2]
OUT_DIR: Path = REPO_ROOT / "out"
CACHE_DIR: Path = OUT_DIR / "cache"
MODELS_DIR: Path = REPO_ROOT / "models"
FIXTURES_DIR: Path = REPO_ROOT / "tests" / "fixtures"

GREENSCREEN_NAME = "defaultGreenscreenVideo.avi"
BACKGROUND_NAME = "defaultBackgroundVideo.avi"
WEBCAM_NAME = "webcam_square.zip"


class DataMissing(RuntimeError):
    """The authors' shared data folder (or one of its files) is not there."""


def data_dir() -> Path:
    """Folder holding the authors' footage (may not exist; see :func:`require_data`)."""
    env = os.environ.get("FOLLOWER_DATA")
    if env:
        return Path(env)
    return REPO_ROOT.parent / "shared" / "data" / "quadcopterVision"


def require_data(name: str) -> Path:
    """Path of one data file, or :class:`DataMissing` saying where it was looked for."""
    p = data_dir() / name
    if not p.is_file():
        raise DataMissing(
            f"authors' data file {name!r} not found at {p} "
            "(expected the shared data folder next to the repository, or $FOLLOWER_DATA)"
        )
    return p


def have_data(*names: str) -> bool:
    """True when every named data file is present."""
    return all((data_dir() / n).is_file() for n in names)


def skip_reason(*names: str) -> str:
    """A clear message for pytest.skip when the data are missing."""
    return (
        f"authors' data {', '.join(names)} not found under {data_dir()} "
        "(the real-data tests need ../shared/data/quadcopterVision next to the repository)"
    )


def ensure_dir(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p
