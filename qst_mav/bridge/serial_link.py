"""The serial line: pyserial opens and configures the port (raw, 8N1, baud), the bridge then reads
and writes its file descriptor without blocking, so a slow line never stalls the rig loop.

Outgoing bytes wait in a bounded queue. Telemetry frames (``droppable``) that would overflow it
are not queued and are counted; HEARTBEAT, COMMAND_ACK and STATUSTEXT always are. With the link
budget of :mod:`.budget` the queue stays short; a growing drop count means the line is slower
than its baud rate says (a USB adapter's latency timer, a busy host), and the bridge reports it.
"""

from __future__ import annotations

import contextlib
import errno
import os
from typing import Any

from qst_mav.errors import LinkError


class SerialLink:
    """A non-blocking serial port with a bounded send queue."""

    def __init__(self, device: str, baud: int, max_queue_bytes: int | None = None) -> None:
        import serial

        try:
            self._port: Any = serial.Serial(
                device,
                baud,
                timeout=0,
                write_timeout=0,
                dsrdtr=False,
                rtscts=False,
                xonxoff=False,
                exclusive=True,
            )
        except (serial.SerialException, ValueError, OSError) as exc:
            raise LinkError(f"cannot open serial device {device!r} at {baud} baud: {exc}") from None
        self.device = device
        self.baud = baud
        self.fd: int = self._port.fileno()
        # A quarter of a second of line time, at least 1 KiB.
        self.max_queue_bytes = max_queue_bytes or max(1024, baud // 40)
        self._out = bytearray()
        self.tx_bytes = 0
        self.rx_bytes = 0
        self.tx_dropped_frames = 0

    @property
    def pending(self) -> int:
        """Bytes waiting to be written."""
        return len(self._out)

    def queue(self, buf: bytes, droppable: bool = False) -> bool:
        """Queue a frame; a droppable one is refused (and counted) when the queue is full."""
        if droppable and len(self._out) + len(buf) > self.max_queue_bytes:
            self.tx_dropped_frames += 1
            return False
        self._out += buf
        return True

    def flush(self) -> None:
        """Write as much of the queue as the port takes now."""
        out = self._out
        while out:
            try:
                n = os.write(self.fd, out)
            except BlockingIOError:
                return
            except OSError as exc:
                raise LinkError(f"serial device {self.device} failed: {exc}") from None
            if n <= 0:
                return
            self.tx_bytes += n
            del out[:n]

    def read(self) -> bytes:
        """Whatever has arrived (possibly nothing)."""
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EAGAIN:
                return b""
            raise LinkError(f"serial device {self.device} failed: {exc}") from None
        if not data:
            raise LinkError(f"serial device {self.device} was closed")
        self.rx_bytes += len(data)
        return data

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._port.close()
