"""A minimal MAVLink 2 peer for tests and benchmarks: :class:`MavClient`."""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from qst_mav.signing import timestamp_now
from qst_mav.sitl.process import SitlError


class MavClient:
    """A minimal MAVLink 2 peer on 127.0.0.1 for tests: pymavlink's generated class over a
    UDP socket bound to a free port. Messages it sends make it a peer of the vehicle."""

    def __init__(
        self,
        target: tuple[str, int],
        *,
        source_system: int = 255,
        source_component: int = 190,
        signing_key: bytes | None = None,
    ) -> None:
        self.target = target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        if signing_key is not None:
            s = self.mav.signing
            s.secret_key = signing_key
            s.sign_outgoing = True
            s.link_id = 1
            s.timestamp = timestamp_now()
            s.allow_unsigned_callback = lambda _mav, _mid: False

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> MavClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def pack(self, msg: Any) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send(self, msg: Any) -> None:
        self.sock.sendto(self.pack(msg), self.target)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(18, 8, 0, 0, 4))

    def command(self, command: int, *params: float, target_system: int = 1) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.send(self.mav.command_long_encode(target_system, 1, command, 0, *p))

    def controls(
        self, time_usec: int, c: Sequence[float], target_system: int = 1, group: int = 0
    ) -> None:
        full = [*c, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:8]
        self.send(
            self.mav.set_actuator_control_target_encode(time_usec, group, target_system, 1, full)
        )

    def recv(self, timeout_s: float) -> list[Any]:
        """The messages of the next datagram (empty on timeout)."""
        r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        if not r:
            return []
        data, _ = self.sock.recvfrom(65535)
        msgs = self.mav.parse_buffer(data) or []
        return [m for m in msgs if not isinstance(m, mavlink.MAVLink_bad_data)]

    def collect(self, duration_s: float) -> list[tuple[float, Any]]:
        """(wall arrival time, message) of everything received for duration_s."""
        out: list[tuple[float, Any]] = []
        end = time.monotonic() + duration_s
        while (now := time.monotonic()) < end:
            for m in self.recv(end - now):
                out.append((time.monotonic(), m))
        return out

    def wait_for(self, pred: Callable[[Any], bool], timeout_s: float) -> Any:
        """The first message satisfying pred; SitlError on timeout."""
        end = time.monotonic() + timeout_s
        while (now := time.monotonic()) < end:
            for m in self.recv(end - now):
                if pred(m):
                    return m
        raise SitlError(f"no matching message within {timeout_s} s")

    def wait_type(self, msg_type: str, timeout_s: float) -> Any:
        return self.wait_for(lambda m: m.get_type() == msg_type, timeout_s)
