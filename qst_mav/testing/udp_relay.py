"""A UDP relay between a daemon and a vehicle that sees (and may change) every packet.

    vehicle (SITL) <--UDP--> [relay upstream socket | relay listen socket] <--UDP--> daemon

The daemon connects with ``udpout:127.0.0.1:<relay.port>``; the relay forwards its datagrams
to the vehicle from one socket of its own (so the vehicle sees one peer) and the vehicle's
answers back to the daemon's last address. Each datagram is parsed with pymavlink (no key:
signed packets parse, unchecked) and timestamped with ``time.monotonic_ns`` when read.

Two uses:

* tests: a hook per direction may drop a datagram, rewrite it (corrupt a sample, hold back
  telemetry to make it stale) or pass it; :meth:`UdpRelay.inject_down` sends a packet to the
  daemon as if the vehicle had sent it (a ground station's SET_ATTITUDE_TARGET forwarded by a
  router);
* ``qst-mav bench latency``: the end-to-end latency of each control cycle, from the relay
  forwarding an ATTITUDE_QUATERNION (time_boot_ms T) to the relay receiving the
  SET_ACTUATOR_CONTROL_TARGET with time_usec = T * 1000. Against the SITL's own socket this
  adds two loopback hops and the relay's own reading, which :func:`hop_ns` measures.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

# hook(messages, datagram, t_ns) -> datagram to forward, or None to drop it
Hook = Callable[[list[Any], bytes, int], bytes | None]


class UdpRelay:
    """See the module docstring. ``record`` keeps ``(t_ns, message)`` per direction."""

    def __init__(
        self,
        upstream: tuple[str, int],
        *,
        down_hook: Hook | None = None,
        up_hook: Hook | None = None,
        record: bool = True,
        latency: bool = False,
    ) -> None:
        self.upstream = upstream
        self.down_hook = down_hook
        self.up_hook = up_hook
        self.record = record
        self.listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.listen.bind(("127.0.0.1", 0))
        self.port: int = self.listen.getsockname()[1]
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.up.bind(("127.0.0.1", 0))
        for s in (self.listen, self.up):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.setblocking(False)
        self.daemon_addr: tuple[str, int] | None = None
        self.down: list[tuple[int, Any]] = []  # vehicle -> daemon
        self.upward: list[tuple[int, Any]] = []  # daemon -> vehicle
        self._pd = mavlink.MAVLink(None)
        self._pu = mavlink.MAVLink(None)
        self._pd.robust_parsing = self._pu.robust_parsing = True
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-relay", daemon=True)
        # latency bookkeeping: attitude time_boot_ms -> forward time; matched answers
        self.latency = latency
        self._att_fwd_ns: dict[int, int] = {}
        self.e2e_ns: list[int] = []
        self.forwarded_down = 0
        self.forwarded_up = 0

    # ---- lifecycle ----

    def start(self) -> UdpRelay:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.listen.close()
        self.up.close()

    def __enter__(self) -> UdpRelay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- traffic ----

    def inject_down(self, datagram: bytes) -> None:
        """Send ``datagram`` to the daemon as if it came from the vehicle side."""
        with self._lock:
            if self.daemon_addr is not None:
                self.listen.sendto(datagram, self.daemon_addr)

    def messages(self, direction: str, name: str) -> list[tuple[int, Any]]:
        """Recorded ``(t_ns, msg)`` of one type, ``direction`` "down" or "up"."""
        with self._lock:
            src = self.down if direction == "down" else self.upward
            return [(t, m) for t, m in src if m.get_type() == name]

    def _run(self) -> None:
        listen, up = self.listen, self.up
        while not self._stop.is_set():
            try:
                ready = select.select([listen, up], [], [], 0.05)[0]
            except (OSError, ValueError):
                return
            for s in ready:
                while True:
                    try:
                        data, addr = s.recvfrom(65536)
                    except (BlockingIOError, OSError):
                        break
                    t = time.monotonic_ns()
                    if s is listen:
                        self._from_daemon(data, addr, t)
                    else:
                        self._from_vehicle(data, t)

    def _from_daemon(self, data: bytes, addr: tuple[str, int], t: int) -> None:
        self.daemon_addr = addr
        msgs = self._pu.parse_buffer(data) or []
        if self.latency:
            for m in msgs:
                if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                    t0 = self._att_fwd_ns.pop(m.time_usec // 1000, None)
                    if t0 is not None:
                        self.e2e_ns.append(t - t0)
        if self.record:
            with self._lock:
                self.upward.extend((t, m) for m in msgs)
        out: bytes | None = data
        if self.up_hook is not None:
            out = self.up_hook(msgs, data, t)
        if out is not None:
            self.up.sendto(out, self.upstream)
            self.forwarded_up += 1

    def _from_vehicle(self, data: bytes, t: int) -> None:
        msgs = self._pd.parse_buffer(data) or []
        out: bytes | None = data
        if self.down_hook is not None:
            out = self.down_hook(msgs, data, t)
        if out is None or self.daemon_addr is None:
            return
        # stamped before the send: a daemon that preempts us answers before sendto returns
        t_sent = time.monotonic_ns()
        with self._lock:
            self.listen.sendto(out, self.daemon_addr)
        self.forwarded_down += 1
        if self.latency:
            for m in msgs:
                if m.get_type() == "ATTITUDE_QUATERNION":
                    self._att_fwd_ns[m.time_boot_ms] = t_sent
            if len(self._att_fwd_ns) > 10_000:  # unanswered ones (disarmed): forget
                self._att_fwd_ns.clear()
        if self.record:
            with self._lock:
                self.down.extend((t, m) for m in msgs)


_ECHO = (
    "import socket,sys\n"
    "s=socket.socket(socket.AF_INET,socket.SOCK_DGRAM);s.bind(('127.0.0.1',0))\n"
    "print(s.getsockname()[1],flush=True)\n"
    "while True:\n"
    "    d,a=s.recvfrom(2048)\n"
    "    if d==b'q':break\n"
    "    s.sendto(d,a)\n"
)


def hop_ns(n: int = 2000) -> tuple[float, float]:
    """Median and p99 (ns) of one loopback UDP hop between two processes (half the round trip
    to an echo subprocess, wake-ups included): what the relay adds per direction, besides its
    parsing (about 10 us per message)."""
    import subprocess
    import sys

    echo = subprocess.Popen(
        [sys.executable, "-c", _ECHO], stdout=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL
    )
    try:
        assert echo.stdout is not None
        port = int(echo.stdout.readline())
        a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        a.bind(("127.0.0.1", 0))
        a.settimeout(2.0)
        payload = bytes(60)
        halves = []
        for _ in range(n):
            t0 = time.monotonic_ns()
            a.sendto(payload, ("127.0.0.1", port))
            a.recvfrom(2048)
            halves.append((time.monotonic_ns() - t0) / 2)
        a.sendto(b"q", ("127.0.0.1", port))
        a.close()
    finally:
        echo.wait(5)
    halves.sort()
    return halves[len(halves) // 2], halves[int(len(halves) * 0.99)]
