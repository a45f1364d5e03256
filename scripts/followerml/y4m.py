"""The one Python YUV4MPEG2 writer and reader (8-bit; the simulator, the fixtures, the range
fit, the demo report and the hardening scripts all use this module).

The binary reads the luma plane of mono or 4:2:0 Y4M (the contract); everything here writes
mono, which is the smallest. The readers take mono, 4:2:0 and 4:4:4.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import BinaryIO, Iterator

import numpy as np


def header(width: int, height: int, fps: float) -> bytes:
    f = Fraction(fps).limit_denominator(1001)
    return f"YUV4MPEG2 W{width} H{height} F{f.numerator}:{f.denominator} Ip A1:1 Cmono\n".encode()


class Y4mWriter:
    def __init__(self, stream: BinaryIO, width: int, height: int, fps: float) -> None:
        self.stream = stream
        self.width, self.height = width, height
        self.fps = fps
        self.frames = 0
        stream.write(header(width, height, fps))

    def write(self, frame: np.ndarray, flush: bool = True) -> None:
        if frame.shape != (self.height, self.width) or frame.dtype != np.uint8:
            raise ValueError(f"frame must be uint8 {self.height}x{self.width}, got {frame.dtype} {frame.shape}")
        self.stream.write(b"FRAME\n" + np.ascontiguousarray(frame).tobytes())
        if flush:
            self.stream.flush()
        self.frames += 1


def read_planes(path: str | Path, truncated_ok: bool = False
                ) -> tuple[dict[str, str], Iterator[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]]:
    """Header fields and an iterator over the (Y, Cb, Cr) planes of each frame, uint8: mono
    (chroma None), 4:2:0 (chroma at half size, rounded up) or 4:4:4. A truncated last frame
    raises, or, with ``truncated_ok`` (a replay stopped mid-write), ends the iteration."""
    fh: BinaryIO = open(path, "rb")
    words = fh.readline().decode("ascii", "replace").split()
    if not words or words[0] != "YUV4MPEG2":
        fh.close()
        raise ValueError(f"{path}: not a Y4M file")
    fields = {t[0]: t[1:] for t in words[1:]}
    w, h = int(fields["W"]), int(fields["H"])
    cs = fields.get("C", "420jpeg")
    if cs.startswith("mono"):
        cw = ch = 0
    elif cs.startswith("420"):
        cw, ch = (w + 1) // 2, (h + 1) // 2
    elif cs.startswith("444") and cs != "444alpha":
        cw, ch = w, h
    else:
        fh.close()
        raise ValueError(f"{path}: colour space C{cs} is not supported (mono, 420*, 444)")
    size = w * h + 2 * cw * ch

    def frames() -> Iterator[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]:
        with fh:
            while True:
                tag = fh.readline()
                if not tag:
                    return
                if not tag.startswith(b"FRAME"):
                    raise ValueError(f"{path}: bad frame tag {tag[:20]!r}")
                buf = fh.read(size)
                if len(buf) < size:
                    if truncated_ok:
                        return
                    raise ValueError(f"{path}: truncated frame")
                y = np.frombuffer(buf, np.uint8, w * h).reshape(h, w)
                if not cw:
                    yield y, None, None
                    continue
                u = np.frombuffer(buf, np.uint8, cw * ch, w * h).reshape(ch, cw)
                v = np.frombuffer(buf, np.uint8, cw * ch, w * h + cw * ch).reshape(ch, cw)
                yield y, u, v

    return fields, frames()


def read(path: str | Path) -> tuple[dict[str, str], Iterator[np.ndarray]]:
    """Header fields and an iterator over luma planes (mono, 4:2:0 or 4:4:4)."""
    fields, planes = read_planes(path)
    return fields, (y for y, _, _ in planes)


def frame_rate(fields: dict[str, str]) -> float:
    """Frames per second of a header's ``F`` field (``num:den``)."""
    num, den = fields["F"].split(":")
    return int(num) / int(den)


def write_mono(path: str | Path, frames: np.ndarray, fps: float) -> None:
    """A whole mono clip (uint8 [N, H, W]) to a file."""
    n, h, w = frames.shape
    with open(path, "wb") as fh:
        wr = Y4mWriter(fh, w, h, fps)
        for f in frames:
            wr.write(np.ascontiguousarray(f, dtype=np.uint8), flush=False)
