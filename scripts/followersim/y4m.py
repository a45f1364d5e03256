"""A minimal YUV4MPEG2 writer and reader for 8-bit monochrome frames (``C mono``).

The binary reads the luma plane of mono or 4:2:0 Y4M (the contract); the simulator writes mono,
which is the smallest. The reader is for tests and for the bundled sample.
"""

from __future__ import annotations

from fractions import Fraction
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


def read(path: str) -> tuple[dict[str, str], Iterator[np.ndarray]]:
    """Header fields and an iterator over luma planes (mono or 4:2:0)."""
    fh = open(path, "rb")
    line = fh.readline().decode().split()
    if not line or line[0] != "YUV4MPEG2":
        raise ValueError(f"{path}: not a Y4M file")
    fields = {t[0]: t[1:] for t in line[1:]}
    w, h = int(fields["W"]), int(fields["H"])
    cs = fields.get("C", "420jpeg")
    extra = 0 if cs.startswith("mono") else 2 * ((w + 1) // 2) * ((h + 1) // 2)

    def frames() -> Iterator[np.ndarray]:
        with fh:
            while True:
                tag = fh.readline()
                if not tag:
                    return
                if not tag.startswith(b"FRAME"):
                    raise ValueError(f"{path}: bad frame tag {tag[:20]!r}")
                buf = fh.read(w * h)
                if len(buf) < w * h:
                    raise ValueError(f"{path}: truncated frame")
                fh.read(extra)
                yield np.frombuffer(buf, np.uint8).reshape(h, w)

    return fields, frames()
