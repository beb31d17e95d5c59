"""Start ``qst-mav sitl`` as a subprocess for tests and tools.

    with SitlProcess(["--config", "quanser_3dof", "--lockstep", "--armed"]) as sitl:
        conn = mavutil.mavlink_connection(sitl.connection_string)  # "udpout:127.0.0.1:PORT"

It adds ``--listen 127.0.0.1:0`` (unless given) and ``--no-px4-ports`` (unless
``px4_ports=True``: a test or tool has no listener on 14550 / 14540 to feed), reads the
``listening on HOST:PORT`` line, keeps reading stdout in a thread (so the child never blocks
on a full pipe), sends stderr to a file, and on exit terminates the child (SIGTERM, then
kill). If the child died on its own with a non-zero status, its stderr is raised as
:class:`SitlError` (or attached as a note to the exception already propagating). Relative
paths after ``--config``, ``--log``, ``--signing-key`` are the caller's (made absolute here:
the child runs in ``cwd``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
from collections.abc import Sequence
from types import TracebackType
from typing import IO

from qst_mav import cliargs
from qst_mav.errors import QstMavError, report_child_exit


class SitlError(QstMavError, RuntimeError):
    """The SITL subprocess failed to start or died."""


class SitlProcess:
    """A running ``python -m qst_mav sitl ARGS`` (see the module docstring)."""

    def __init__(
        self,
        args: Sequence[str],
        timeout_s: float = 10.0,
        *,
        cwd: str | os.PathLike[str] | None = None,
        env: dict[str, str] | None = None,
        python: str = sys.executable,
        px4_ports: bool = False,
    ) -> None:
        self.args = cliargs.absolute_paths(args)  # the child runs in self.cwd
        if "--listen" not in self.args:
            self.args += ["--listen", "127.0.0.1:0"]
        if not px4_ports and "--no-px4-ports" not in self.args:
            self.args.append("--no-px4-ports")  # the suite's many SITLs: no traffic to nobody
        self.timeout_s = timeout_s
        self.cwd = cwd  # None: the caller's; never the package folder, whose types.py would
        # shadow the standard library's for `python -m`
        self.env = env
        self.python = python
        self.host = ""
        self.port = 0
        self.lines: list[str] = []  # stdout after the first line
        self.proc: subprocess.Popen[str] | None = None
        self._stderr: IO[str] | None = None
        self._reader: threading.Thread | None = None
        self._terminated = False
        self._cond = threading.Condition()

    # ---- addresses ----

    @property
    def address(self) -> tuple[str, int]:
        return (self.host, self.port)

    @property
    def connection_string(self) -> str:
        """A pymavlink connection string that reaches the vehicle."""
        return f"udpout:{self.host}:{self.port}"

    # ---- lifecycle ----

    def start(self) -> SitlProcess:
        self._stderr = tempfile.TemporaryFile("w+", encoding="utf-8")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [self.python, "-m", "qst_mav", "sitl", *self.args],
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            stdin=subprocess.DEVNULL,
            text=True,
            cwd=self.cwd,
            env=self.env,
        )
        first: list[str] = []
        got = threading.Event()

        def reader() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for i, line in enumerate(self.proc.stdout):
                if i == 0:
                    first.append(line.rstrip("\n"))
                    got.set()
                else:
                    with self._cond:
                        self.lines.append(line.rstrip("\n"))
                        self._cond.notify_all()
            got.set()
            with self._cond:
                self._cond.notify_all()

        self._reader = threading.Thread(target=reader, name="sitl-stdout", daemon=True)
        self._reader.start()
        if not got.wait(self.timeout_s) or not first:
            rc = self.proc.poll()
            self._kill()
            what = f"exited with {rc}" if rc is not None else f"said nothing in {self.timeout_s} s"
            raise SitlError(f"qst-mav sitl {what}; stderr:\n{self.stderr_text()}")
        line = first[0]
        prefix = "listening on "
        if not line.startswith(prefix):
            self._kill()
            raise SitlError(f"unexpected first line {line!r}; stderr:\n{self.stderr_text()}")
        host, _, port = line[len(prefix) :].rpartition(":")
        self.host, self.port = host, int(port)
        return self

    def stderr_text(self) -> str:
        if self._stderr is None or self._stderr.closed:
            return ""
        self._stderr.flush()
        self._stderr.seek(0)
        return self._stderr.read()

    def poll(self) -> int | None:
        assert self.proc is not None
        return self.proc.poll()

    def wait(self, timeout_s: float) -> int:
        """Wait for the child to exit by itself (e.g. after ``--duration``); its exit code."""
        assert self.proc is not None
        rc = self.proc.wait(timeout_s)
        if self._reader is not None:
            self._reader.join(2.0)
        return rc

    def terminate(self, timeout_s: float = 5.0) -> int:
        """SIGTERM, then kill after timeout_s; the exit code."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self._terminated = True
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        if self._reader is not None:
            self._reader.join(2.0)
        rc = self.proc.returncode
        assert rc is not None
        return rc

    def _kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5.0)

    def __enter__(self) -> SitlProcess:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        assert self.proc is not None
        died = self.proc.poll()
        self.terminate()
        err = self.stderr_text()
        if self._stderr is not None:
            self._stderr.close()
        report_child_exit("qst-mav sitl", died, err, exc, SitlError)

    def wait_for_line(self, text: str, timeout_s: float) -> str:
        """Wait until a stdout line containing text appears; returns it."""
        found: list[str] = []

        def seen() -> bool:
            found[:] = [ln for ln in self.lines if text in ln]
            return bool(found) or (self.proc is not None and self.proc.poll() is not None)

        with self._cond:
            self._cond.wait_for(seen, timeout_s)
        if found:
            return found[0]
        raise SitlError(f"no line containing {text!r} in {timeout_s} s; got {self.lines!r}")
