"""The serial transport for tests and experiments: the ``sim`` rig's bridge behind a baud-paced
pseudo-terminal relay.

    with SimBridgePty("quanser_3dof", 115200) as bridge:
        conn = mavutil.mavlink_connection(bridge.connection_string)   # "/dev/pts/N,115200"
        # or: qst-mav run --connect bridge.connection_string ...

It starts ``python -m qst_mav.testing.paced_relay`` (two pty pairs joined at ``baud / 10``
bytes/s, with
optional bit-flip noise) and ``python -m qst_mav bridge --rig sim`` on the relay's A side; the
companion opens :attr:`SimBridgePty.device` (the B side). Both children's stdout is read in
threads; on exit the bridge gets SIGTERM first (motors safe), then the relay, and their final
``stats`` lines are parsed into :attr:`bridge_stats` and :attr:`relay_stats`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from qst_mav import cliargs
from qst_mav.errors import QstMavError, report_child_exit


class BridgeHarnessError(QstMavError, RuntimeError):
    """The relay or the bridge failed to start or died."""


class _Child:
    """A subprocess whose first stdout line is awaited and whose later lines are kept."""

    def __init__(
        self, name: str, argv: Sequence[str], cwd: Path | None, env: dict[str, str] | None
    ):
        self.name = name
        self.argv = list(argv)
        self.cwd = cwd
        self.env = env
        self.first = ""
        self.lines: list[str] = []
        self.proc: subprocess.Popen[str] | None = None
        self._stderr: IO[str] | None = None
        self._reader: threading.Thread | None = None
        self._cond = threading.Condition()

    def start(self, timeout_s: float) -> str:
        self._stderr = tempfile.TemporaryFile("w+", encoding="utf-8")  # noqa: SIM115
        self.proc = subprocess.Popen(
            self.argv,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            stdin=subprocess.DEVNULL,
            text=True,
            cwd=self.cwd,
            env=self.env,
        )
        got = threading.Event()

        def reader() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for i, line in enumerate(self.proc.stdout):
                if i == 0:
                    self.first = line.rstrip("\n")
                    got.set()
                else:
                    with self._cond:
                        self.lines.append(line.rstrip("\n"))
                        self._cond.notify_all()
            got.set()
            with self._cond:
                self._cond.notify_all()

        self._reader = threading.Thread(target=reader, name=f"{self.name}-stdout", daemon=True)
        self._reader.start()
        if not got.wait(timeout_s) or not self.first:
            rc = self.proc.poll()
            self.kill()
            what = f"exited with {rc}" if rc is not None else f"said nothing in {timeout_s} s"
            raise BridgeHarnessError(f"{self.name} {what}; stderr:\n{self.stderr_text()}")
        return self.first

    def stderr_text(self) -> str:
        if self._stderr is None or self._stderr.closed:
            return ""
        self._stderr.flush()
        self._stderr.seek(0)
        return self._stderr.read()

    def terminate(self, timeout_s: float = 5.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        if self._reader is not None:
            self._reader.join(2.0)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5.0)

    def close(self) -> None:
        if self._stderr is not None:
            self._stderr.close()

    def wait_for_line(self, text: str, timeout_s: float) -> str | None:
        found: list[str] = []

        def seen() -> bool:
            found[:] = [ln for ln in self.lines if text in ln]
            return bool(found) or (self.proc is not None and self.proc.poll() is not None)

        with self._cond:
            self._cond.wait_for(seen, timeout_s)
        return found[0] if found else None

    def stats(self, prefix: str) -> dict[str, Any]:
        for ln in reversed(self.lines):
            if ln.startswith(prefix):
                data: dict[str, Any] = json.loads(ln[len(prefix) :])
                return data
        return {}


class SimBridgePty:
    """The sim-rig bridge behind a paced pty pair (see the module docstring).

    ``noise`` is the probability per byte, each way, of a flipped bit; ``bridge_args`` are added
    to the bridge's command line (``--initial-euler-deg``, ``--log``, ``--signing-key`` ...).
    """

    def __init__(
        self,
        config_path: str | os.PathLike[str],
        baud: int,
        *,
        noise: float = 0.0,
        seed: int = 0,
        bridge_args: Sequence[str] = (),
        timeout_s: float = 15.0,
        cwd: str | os.PathLike[str] | None = None,
        env: dict[str, str] | None = None,
        python: str = sys.executable,
    ) -> None:
        # the children run in self.cwd: the caller's relative paths made absolute here
        self.config_path = cliargs.absolute_paths(["--config", str(config_path)])[1]
        self.baud = int(baud)
        self.noise = noise
        self.seed = seed
        self.bridge_args = cliargs.absolute_paths(bridge_args)
        self.timeout_s = timeout_s
        self.cwd = Path(cwd) if cwd is not None else None  # None: the caller's folder
        self.env = env
        self.python = python
        self.device = ""  # the companion's end
        self.rig_device = ""  # the bridge's end
        self.bridge_stats: dict[str, Any] = {}
        self.relay_stats: dict[str, Any] = {}
        self.bridge_rc: int | None = None
        self._relay: _Child | None = None
        self._bridge: _Child | None = None

    @property
    def connection_string(self) -> str:
        """A pymavlink connection string for the companion: ``DEVICE,BAUD``."""
        return f"{self.device},{self.baud}"

    @property
    def lines(self) -> list[str]:
        """The bridge's stdout after its first line (log lines, then the stats line)."""
        return self._bridge.lines if self._bridge is not None else []

    def start(self) -> SimBridgePty:
        relay = _Child(
            "relay",
            [
                self.python,
                "-m",
                "qst_mav.testing.paced_relay",
                "--baud",
                str(self.baud),
                "--noise",
                repr(self.noise),
                "--seed",
                str(self.seed),
            ],
            self.cwd,
            self.env,
        )
        first = relay.start(self.timeout_s)
        parts = first.split()
        if len(parts) != 3 or parts[0] != "relay":
            relay.kill()
            raise BridgeHarnessError(f"relay: unexpected first line {first!r}")
        self._relay = relay
        self.rig_device, self.device = parts[1], parts[2]
        bridge = _Child(
            "qst-mav bridge",
            [
                self.python,
                "-m",
                "qst_mav",
                "bridge",
                "--rig",
                "sim",
                "--serial",
                self.rig_device,
                "--baud",
                str(self.baud),
                "--config",
                self.config_path,
                *self.bridge_args,
            ],
            self.cwd,
            self.env,
        )
        try:
            first = bridge.start(self.timeout_s)
        except BaseException:
            relay.terminate()
            relay.close()
            raise
        self._bridge = bridge
        if not first.startswith("listening on "):
            self.stop()
            raise BridgeHarnessError(
                f"qst-mav bridge: unexpected first line {first!r}; stderr:\n{bridge.stderr_text()}"
            )
        return self

    def wait_for_line(self, text: str, timeout_s: float) -> str | None:
        """The first bridge stdout line containing ``text`` within ``timeout_s``, else None."""
        return self._bridge.wait_for_line(text, timeout_s) if self._bridge is not None else None

    def bridge_stderr(self) -> str:
        return self._bridge.stderr_text() if self._bridge is not None else ""

    def stop(self) -> None:
        """SIGTERM the bridge (motors safe), then the relay; collect their stats."""
        if self._bridge is not None:
            self.bridge_rc = self._bridge.terminate()
            self.bridge_stats = self._bridge.stats("bridge stats ")
        if self._relay is not None:
            self._relay.terminate()
            self.relay_stats = self._relay.stats("relay stats ")

    def __enter__(self) -> SimBridgePty:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        died = None
        if self._bridge is not None and self._bridge.proc is not None:
            died = self._bridge.proc.poll()
        self.stop()
        err = self.bridge_stderr()
        for c in (self._bridge, self._relay):
            if c is not None:
                c.close()
        report_child_exit("qst-mav bridge", died, err, exc, BridgeHarnessError)
