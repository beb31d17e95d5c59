"""The daemon as a process: logging on stdout (journald-aware), real-time scheduling and CPU
pinning, and SIGINT/SIGTERM as a clean stop."""

from __future__ import annotations

import logging
import os
import signal
import sys
from typing import IO, TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:
    from qst_mav.daemon.core import Daemon

log = logging.getLogger("qst_mav.daemon")


class _JournalFormatter(logging.Formatter):
    """``<N>message``: systemd-journald reads the syslog priority prefix from stdout."""

    PRIORITY: ClassVar[dict[int, int]] = {
        logging.DEBUG: 7,
        logging.INFO: 6,
        logging.WARNING: 4,
        logging.ERROR: 3,
        logging.CRITICAL: 2,
    }

    def format(self, record: logging.LogRecord) -> str:
        return f"<{self.PRIORITY.get(record.levelno, 6)}>{super().format(record)}"


def setup_logging(level: int = logging.INFO, stream: IO[str] | None = None) -> None:
    """Logs on stdout, one line each: with a ``<N>`` priority prefix and no timestamp under
    systemd (``JOURNAL_STREAM`` set; journald stamps lines itself), else time and level."""
    handler = logging.StreamHandler(stream if stream is not None else sys.stdout)
    if os.environ.get("JOURNAL_STREAM"):
        handler.setFormatter(_JournalFormatter("%(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%H:%M:%S"))
    root = logging.getLogger("qst_mav")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


def set_realtime(priority: int | None, cpu: int | None) -> None:
    """``--rt-priority N`` (SCHED_FIFO) and ``--cpu N`` (affinity); LinkError-free ValueError
    naming what failed and why."""
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, ValueError) as exc:
            raise ValueError(f"--cpu {cpu}: cannot pin to that CPU: {exc}") from None
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, ValueError) as exc:
            raise ValueError(
                f"--rt-priority {priority}: cannot switch to SCHED_FIFO: {exc} (needs root or "
                "CAP_SYS_NICE, e.g. AmbientCapabilities=CAP_SYS_NICE in the systemd unit; "
                "see docs/DEPLOY.md)"
            ) from None


class SignalStop:
    """SIGINT/SIGTERM set ``daemon.stop_requested``; a wakeup pipe ends the current wait."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.old: dict[int, Any] = {}
        self.r, self.w = os.pipe()
        os.set_blocking(self.r, False)
        os.set_blocking(self.w, False)
        self.old_fd = -1

    def __enter__(self) -> SignalStop:
        def stop(signum: int, frame: Any) -> None:
            self.daemon.stop_requested = True
            log.info("%s: stopping", signal.Signals(signum).name)

        for s in (signal.SIGINT, signal.SIGTERM):
            self.old[s] = signal.signal(s, stop)
        self.old_fd = signal.set_wakeup_fd(self.w, warn_on_full_buffer=False)
        self.daemon.link.set_wakeup_fd(self.r)
        return self

    def __exit__(self, *exc: object) -> None:
        signal.set_wakeup_fd(self.old_fd)
        for s, h in self.old.items():
            signal.signal(s, h)
        os.close(self.r)
        os.close(self.w)
