"""Standard normal triples from a Generator, drawn in blocks (one numpy call per 1024)."""

from __future__ import annotations

import numpy as np

__all__ = ["Normals"]


class Normals:
    """Standard normal triples from ``rng``, drawn ``block`` at a time."""

    def __init__(self, rng: np.random.Generator, block: int = 1024) -> None:
        self._rng = rng
        self._block = block
        self._buf: list[list[float]] = []
        self._i = 0

    def next3(self) -> tuple[float, float, float]:
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal((self._block, 3)).tolist()
            self._i = 0
        a = self._buf[self._i]
        self._i += 1
        return (a[0], a[1], a[2])
