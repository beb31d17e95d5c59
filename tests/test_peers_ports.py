"""PX4 habits against the bundled SITL (issue 16): it streams to 127.0.0.1:14540 unasked, as
PX4 SITL does for an offboard API, so ``qst-mav run --connect udpin://0.0.0.0:14540`` (a
MAVSDK URL, with the default pymavlink backend) and ``udpin:...:14540`` (a pymavlink string,
with the MAVSDK backend) find it and fly it without being told where it is.

14540 is the machine's port: :func:`exclusive_udp_port` makes runs on one machine take turns
and skips, saying so, only when another program holds the port. The other peer tests take
their helpers from here.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from qst_mav.sitl.process import SitlProcess

pytestmark = pytest.mark.slow

PAPER_Q0 = "0.96,0.2,0.2,-0.1"


@contextlib.contextmanager
def exclusive_udp_port(port: int, wait_s: float = 120.0) -> Iterator[None]:
    """Hold UDP 127.0.0.1:port for the block: a file lock shared by every test run on this
    machine (waited for up to wait_s), then a bind without SO_REUSEADDR to see that no other
    program has it (pymavlink's and MAVProxy's listeners set SO_REUSEADDR, so a second one
    would bind too and the datagrams would go to one of them)."""
    lock = Path(tempfile.gettempdir()) / f"qst-mav-udp-{port}.lock"
    with open(lock, "a") as f:
        end = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > end:
                    pytest.skip(f"{lock} held by another test run for {wait_s:g} s")
                time.sleep(0.5)
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as exc:
            if exc.errno != errno.EADDRINUSE:
                raise
            pytest.skip(f"UDP 127.0.0.1:{port} is in use by another program on this machine")
        finally:
            probe.close()
        yield


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def truth_error_deg(gt_csv: Path, t0_s: float, t1_s: float) -> np.ndarray:
    """The true attitude error from level (deg) in the SITL's ground-truth log between vehicle
    times t0_s and t1_s."""
    d = np.loadtxt(gt_csv, delimiter=",", skiprows=1, ndmin=2)  # t_s, q_w, q_x, ...
    w = np.abs(d[(d[:, 0] >= t0_s) & (d[:, 0] <= t1_s), 1])
    return np.degrees(2.0 * np.arccos(np.clip(w, 0.0, 1.0)))


@pytest.mark.timeout(240)
@pytest.mark.parametrize(
    ("backend", "connect"),
    [("pymavlink", "udpin://127.0.0.1:14540"), ("mavsdk", "udpin:127.0.0.1:14540")],
)
def test_the_daemon_finds_the_sitl_on_px4s_offboard_port(tmp_path, backend, connect):
    duration_s = 6.0
    gt = tmp_path / "gt.csv"
    sitl_args = ["--config", "quanser_3dof", "--initial-attitude", PAPER_Q0, "--log", str(gt)]
    argv = ["--backend", backend, "--connect", connect, "--arm", "--duration", str(duration_s)]
    argv += ["--summary", str(tmp_path / "s.json"), "--log", str(tmp_path / "d")]
    with exclusive_udp_port(14540), SitlProcess(sitl_args, timeout_s=20, px4_ports=True):
        run = subprocess.run(
            [sys.executable, "-m", "qst_mav", "run", "--config", "quanser_3dof", *argv],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=90,
        )
    assert run.returncode == 0, run.stdout + run.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    # every sample the vehicle sent reached a daemon that found it by itself (half the 250 Hz
    # is the floor for a loaded 2-core machine: the point here is the connection)
    assert s["cycles"] >= 0.5 * 250 * duration_s, s
    cycles = np.loadtxt(tmp_path / "d" / "cycles.csv", delimiter=",", skiprows=1, ndmin=2)
    t0, t1 = float(cycles[0, 0]), float(cycles[-1, 0])
    err = truth_error_deg(gt, t0, t1)
    assert err[0] > 30.0  # it started at the paper's 34.7 deg
    assert truth_error_deg(gt, t1 - 1.0, t1).max() < 2.0, s  # and was flown to level
