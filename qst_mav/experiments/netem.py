"""A lossy, late link for the in-process transport, at the level of whole messages.

What a UDP relay that drops, delays and jitters datagrams (``qst_mav.testing.udp_relay``) does to
the loop, without sockets: every message sent at vehicle time ``t`` in either direction is
dropped with probability ``loss``, else delivered at ``t + delay_s + U(0, jitter_s)`` (so
jittered messages can overtake each other, as datagrams do). Deliveries happen on the plant's
step grid (1 ms on the rig): a message is delivered at the first step at or after its time.

Both directions share one :class:`numpy.random.Generator` stream per direction, spawned from
the run's generator, so a run is reproducible from its seed.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class LinkModel:
    """Impairments applied to every message, in both directions."""

    loss: float = 0.0  # probability that a message is dropped
    delay_s: float = 0.0  # fixed latency
    jitter_s: float = 0.0  # extra latency, uniform in [0, jitter_s]

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss {self.loss} is not a probability in [0, 1)")
        if self.delay_s < 0.0 or self.jitter_s < 0.0:
            raise ValueError("delay and jitter must not be negative")


class _Direction:
    """One direction of the link: a queue ordered by delivery time."""

    def __init__(self, model: LinkModel, rng: np.random.Generator) -> None:
        self._m = model
        self._rng = rng
        self._queue: list[tuple[float, int, Any]] = []
        self._seq = 0
        self.sent = 0
        self.dropped = 0

    def send(self, t_s: float, item: Any) -> None:
        m = self._m
        self.sent += 1
        if m.loss > 0.0 and self._rng.random() < m.loss:
            self.dropped += 1
            return
        late = m.delay_s + (self._rng.random() * m.jitter_s if m.jitter_s > 0.0 else 0.0)
        heapq.heappush(self._queue, (t_s + late, self._seq, item))
        self._seq += 1

    def receive(self, t_s: float, eps_s: float) -> list[Any]:
        """Every message due by ``t_s`` (within ``eps_s``), in order of delivery time."""
        q = self._queue
        out = []
        while q and q[0][0] <= t_s + eps_s:
            out.append(heapq.heappop(q)[2])
        return out


class Link:
    """The two directions: ``down`` vehicle -> companion, ``up`` companion -> vehicle."""

    def __init__(self, model: LinkModel, rng: np.random.Generator) -> None:
        rng_down, rng_up = rng.spawn(2)
        self.model = model
        self.down = _Direction(model, rng_down)
        self.up = _Direction(model, rng_up)
