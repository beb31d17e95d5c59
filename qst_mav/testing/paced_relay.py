"""A serial line between two programs on one machine: two pseudo-terminal pairs joined by a relay
that forwards bytes at ``baud / 10`` bytes per second each way, and can flip bits.

    python -m qst_mav.testing.paced_relay --baud 115200 [--noise 1e-4] [--seed 0]

prints ``relay A_DEVICE B_DEVICE`` as its first line: one program opens A (the bridge), the other
B (the companion), both as ordinary serial devices (pyserial, pymavlink). A pty on its own moves
bytes as fast as the kernel copies them, so 115200 and 921600 baud would behave alike; the relay
makes them differ as real UARTs do:

* each byte takes ``10 / baud`` s on the wire (8N1); bytes queue behind each other, so a sender
  that writes faster than the line sees its backlog (and latency) grow;
* the relay holds at most ``fifo_bytes`` per direction, like a UART's FIFO: beyond it the sender's
  own tty buffer fills and its writes are refused, as on a real port;
* a receiver that does not read loses bytes (an overrun), counted;
* with ``noise`` each byte is corrupted with that probability (one random bit flipped, seeded),
  so the MAVLink CRC on the far side has something to reject.

Both slave ends stay open in the relay (set raw), so a program can close and reopen its end.
SIGTERM or SIGINT stops it; it then prints ``relay stats {...}`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import sys
import time
import tty
from dataclasses import dataclass, field
from types import FrameType

import numpy as np

from qst_mav.bridge.budget import BITS_PER_BYTE


@dataclass
class _Direction:
    """One way of the wire: bytes read from ``src`` wait until their wire time, then go to
    ``dst``. ``segments`` are (time the first byte of the chunk finishes, bytes)."""

    name: str
    src: int
    dst: int
    segments: list[tuple[float, bytearray]] = field(default_factory=list)
    t_free: float = 0.0  # when the wire finishes the last queued byte
    queued: int = 0
    forwarded: int = 0
    corrupted: int = 0
    overrun: int = 0


class PacedRelay:
    """Two pty pairs and the paced, noisy wire between them (see the module docstring)."""

    def __init__(
        self,
        baud: int,
        *,
        noise: float = 0.0,
        seed: int = 0,
        fifo_bytes: int = 256,
        tick_s: float = 0.0005,
    ) -> None:
        if baud <= 0:
            raise ValueError(f"baud must be positive, got {baud}")
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise is a probability per byte, got {noise}")
        self.baud = baud
        self.byte_s = BITS_PER_BYTE / baud
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.fifo_bytes = fifo_bytes
        self.tick_s = tick_s
        self._fds: list[int] = []
        a_master, a_slave = self._pair()
        b_master, b_slave = self._pair()
        self.a_path = os.ttyname(a_slave)
        self.b_path = os.ttyname(b_slave)
        self.down = _Direction("a->b", a_master, b_master)
        self.up = _Direction("b->a", b_master, a_master)
        self.stop_requested = False

    def _pair(self) -> tuple[int, int]:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, no signals, 8-bit clean
        os.set_blocking(master, False)
        self._fds += [master, slave]
        return master, slave

    # ---- one direction ----

    def _take(self, d: _Direction, now: float) -> None:
        room = self.fifo_bytes - d.queued
        if room <= 0:
            return
        try:
            data = os.read(d.src, room)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO: no slave open on that side right now
            return
        if not data:
            return
        buf = bytearray(data)
        if self.noise > 0.0:
            hits = np.flatnonzero(self.rng.random(len(buf)) < self.noise)
            for i in hits:
                buf[i] ^= 1 << int(self.rng.integers(8))
            d.corrupted += len(hits)
        start = max(d.t_free, now)
        d.segments.append((start + self.byte_s, buf))
        d.t_free = start + len(buf) * self.byte_s
        d.queued += len(buf)

    def _deliver(self, d: _Direction, now: float) -> None:
        while d.segments:
            t_first, buf = d.segments[0]
            if now < t_first:
                return
            n = min(len(buf), 1 + int((now - t_first) / self.byte_s))
            chunk = bytes(buf[:n])
            try:
                w = os.write(d.dst, chunk)
            except (BlockingIOError, InterruptedError):
                w = 0
            except OSError:
                w = 0
            if w < n:  # the receiver is not reading: those bytes are lost, as in an overrun
                d.overrun += n - w
            d.forwarded += w
            d.queued -= n
            if n == len(buf):
                d.segments.pop(0)
            else:
                d.segments[0] = (t_first + n * self.byte_s, buf[n:])

    def _next_due(self, d: _Direction) -> float | None:
        return d.segments[0][0] if d.segments else None

    # ---- loop ----

    def run(self, until: float | None = None) -> None:
        """Forward until :attr:`stop_requested` (or the monotonic time ``until``)."""
        dirs = (self.down, self.up)
        while not self.stop_requested:
            now = time.monotonic()
            if until is not None and now >= until:
                return
            for d in dirs:
                self._deliver(d, now)
            due = [t for t in (self._next_due(d) for d in dirs) if t is not None]
            timeout = 0.1 if not due else max(self.tick_s, min(due) - now)
            rfds = [d.src for d in dirs if d.queued < self.fifo_bytes]
            try:
                readable, _, _ = select.select(rfds, [], [], timeout)
            except InterruptedError:
                continue
            now = time.monotonic()
            for d in dirs:
                if d.src in readable:
                    self._take(d, now)

    def stats(self) -> dict[str, int | float]:
        out: dict[str, int | float] = {"baud": self.baud, "noise": self.noise}
        for key, d in (("down", self.down), ("up", self.up)):
            out[f"{key}_forwarded"] = d.forwarded
            out[f"{key}_corrupted"] = d.corrupted
            out[f"{key}_overrun"] = d.overrun
        return out

    def close(self) -> None:
        for fd in self._fds:
            try:
                os.close(fd)
            except OSError:
                continue
        self._fds = []


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m qst_mav.testing.paced_relay", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--baud", type=int, required=True, help="line speed (8N1)")
    p.add_argument("--noise", type=float, default=0.0, help="probability per byte of a bit flip")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise")
    args = p.parse_args(argv)
    try:
        relay = PacedRelay(args.baud, noise=args.noise, seed=args.seed)
    except ValueError as exc:
        print(f"relay: error: {exc}", file=sys.stderr)
        return 2

    def _stop(signum: int, frame: FrameType | None) -> None:
        relay.stop_requested = True

    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, _stop)
    print(f"relay {relay.a_path} {relay.b_path}", flush=True)
    try:
        relay.run()
    finally:
        print("relay stats " + json.dumps(relay.stats(), sort_keys=True), flush=True)
        relay.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
