"""MAVProxy 1.8 (a test dependency) as a real peer (issue 16): between the bundled SITL and
``qst-mav run`` in a closed loop over UDP on 127.0.0.1, and as the ground station whose
parameter fetch must finish and whose ``param set`` must change the running plant.

MAVProxy runs headless: ``--daemon`` where nothing is typed into it, or reading commands from a
pipe on stdin (its interactive shell reads plain lines; end of input stops it). Its state (logs,
``mav.parm``) goes to ``--state-basedir`` and everything it keeps in ``$HOME`` (``.mavproxy``,
``.tilecache``) to a HOME in tmp_path, so it writes nothing into the checkout or the user's home.
"""

from __future__ import annotations

import json
import math
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from support import config_path
from test_peers_ports import free_udp_port, truth_error_deg

from qst_mav import quat
from qst_mav.sitl.process import SitlProcess
from qst_mav.testing.mavclient import MavClient

pytestmark = pytest.mark.slow

PAPER_Q0 = "0.96,0.2,0.2,-0.1"
PARAMS = {
    "COM_OF_LOSS_T", "QST_DIST_X", "QST_DIST_Y", "QST_DIST_Z", "QST_ATT_NOISE", "QST_OBL_DISARM",
}  # fmt: skip


class MavProxy:
    """``python -m MAVProxy.mavproxy`` in ``home`` with stdout collected line by line; with
    ``shell=True`` its command line is fed through stdin (:meth:`command`)."""

    def __init__(
        self, home: Path, master: str, outs: Sequence[str] = (), *, shell: bool = False
    ) -> None:
        self.home = home
        self.state = home / "state"
        args = ["--master", master, "--state-basedir", str(self.state)]
        for o in outs:
            args += ["--out", o]
        self.argv = [sys.executable, "-m", "MAVProxy.mavproxy", *args]
        if not shell:
            self.argv.append("--daemon")
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        self.proc: subprocess.Popen[str] | None = None

    def __enter__(self) -> MavProxy:
        env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
        env["HOME"] = str(self.home)  # ~/.mavproxy, ~/.tilecache, ~/.mavinit.scr
        self.proc = subprocess.Popen(
            self.argv,
            cwd=self.home,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        out = self.proc.stdout
        assert out is not None
        threading.Thread(target=lambda: [self.lines.put(ln) for ln in out], daemon=True).start()
        return self

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        assert self.proc is not None and self.proc.stdin is not None
        # the shell stops at the end of its input, --daemon on SIGTERM (it ignores the other)
        self.proc.stdin.close()
        if "--daemon" in self.argv:
            self.proc.terminate()
        try:
            self.proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5.0)
        self._drain(0.0)
        if e is not None:
            e.add_note("MAVProxy said:\n" + "".join(self.seen[-60:]))

    def _drain(self, timeout_s: float) -> str | None:
        try:
            ln = self.lines.get(timeout=timeout_s) if timeout_s > 0 else self.lines.get_nowait()
        except queue.Empty:
            return None
        self.seen.append(ln)
        return ln

    def wait_for(self, text: str, timeout_s: float) -> str:
        """The first line (from now on) containing text."""
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            ln = self._drain(min(left, 0.5))
            if ln is not None and text in ln:
                return ln
            assert self.proc is not None
            if self.proc.poll() is not None and self.lines.empty():
                break
        raise AssertionError(f"MAVProxy printed no {text!r} in {timeout_s} s")

    def command(self, line: str) -> None:
        assert self.proc is not None and self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()


def _sim_state_error_deg(tlog: Path) -> list[float]:
    """The true error of every SIM_STATE in MAVProxy's telemetry log (none if the vehicle
    sends no SIM_STATE)."""
    log = mavutil.mavlink_connection(str(tlog))
    out = []
    while (m := log.recv_match(type="SIM_STATE")) is not None:
        q = quat.normalize((m.q1, m.q2, m.q3, m.q4))
        out.append(math.degrees(quat.angle_between(q, quat.IDENTITY)))
    return out


def _fly(tmp_path: Path, cfg: Path | str, sitl: list[str], run: list[str]) -> dict[str, Any]:
    """SITL -> MAVProxy (udpout master, udpin out) -> ``qst-mav run`` from the paper's 34.7
    deg (armed by the SITL's ``--armed`` or the daemon's ``--arm``): the daemon's summary and
    stdout, the SITL's ground-truth log, the vehicle time of the daemon's last cycle, and
    MAVProxy's telemetry log."""
    gt, mp_out = tmp_path / "gt.csv", free_udp_port()
    sitl_args = ["--config", str(cfg), "--initial-attitude", PAPER_Q0, "--log", str(gt), *sitl]
    argv = ["--config", str(cfg), "--connect", f"udpout:127.0.0.1:{mp_out}", *run]
    argv += ["--summary", str(tmp_path / "s.json"), "--log", str(tmp_path / "daemon")]
    with (
        SitlProcess(sitl_args, timeout_s=20) as vehicle,
        MavProxy(
            tmp_path, f"udpout:{vehicle.host}:{vehicle.port}", [f"udpin:127.0.0.1:{mp_out}"]
        ) as mp,
    ):
        mp.wait_for("Detected vehicle 1:1", 20.0)
        done = subprocess.run(
            [sys.executable, "-m", "qst_mav", "run", *argv],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=90,
        )
        assert done.returncode == 0, done.stdout + done.stderr
        mp.wait_for("ARMED", 5.0)  # MAVProxy saw the vehicle's heartbeat say so
    # (the SITL ran before and after the daemon: the vehicle time from the daemon's log)
    cycles = np.loadtxt(tmp_path / "daemon" / "cycles.csv", delimiter=",", skiprows=1, ndmin=2)
    return {
        "summary": json.loads((tmp_path / "s.json").read_text()),
        "stdout": done.stdout,
        "gt": gt,
        "t_end": float(cycles[-1, 0]),
        "tlog": mp.state / "mav.tlog",
    }


@pytest.mark.timeout(120)
def test_the_daemon_flies_the_sitl_through_mavproxy_in_lockstep(tmp_path):
    """Lockstep through MAVProxy: the vehicle advances only on the command answering each
    sample, so MAVProxy must forward every one of them both ways; the flight converges."""
    cfg = tmp_path / "lockstep.toml"  # a paused machine is not stale telemetry in lockstep
    text = config_path("quanser_3dof").read_text()
    cfg.write_text(text.replace("[failsafe]\n", "[failsafe]\nstale_timeout_s = 5.0\n", 1))
    # armed from the start: a disarmed lockstep vehicle free-runs in real time
    f = _fly(tmp_path, cfg, ["--lockstep", "--armed"], ["--vehicle-time", "6", "--duration", "60"])
    s = f["summary"]
    assert s["cycles"] == 1501 and s["rejected_samples"] == 0, s  # every period, from t = 0
    assert s["final_error_est_deg"] < 1.0, s
    err = truth_error_deg(f["gt"], f["t_end"] - 2.0, f["t_end"])
    assert err.size > 1000 and 0.0 < err.max() < 1.0, err.max()  # 0: a stub, not the rig
    truth = _sim_state_error_deg(f["tlog"])
    if truth:  # a vehicle that reports SIM_STATE: it agrees with the log
        assert truth[0] > 30.0 and min(truth[-50:]) < 1.0


@pytest.mark.timeout(120)
def test_mavproxys_jitter_in_real_time_does_not_reset_the_daemon(tmp_path):
    """Real time through MAVProxy (pure Python: on a loaded machine it forwards in bursts and
    leaves gaps of 16-20 ms): the daemon answers the newest sample of a burst and coasts
    through the gaps (``failsafe.stale_coast_s``) without a reset, and flies the vehicle."""
    f = _fly(tmp_path, "quanser_3dof", [], ["--arm", "--duration", "8"])  # ARM through MAVProxy
    s = f["summary"]
    assert s["cycles"] >= 0.5 * 250 * 8, s  # 1533-1988 of 2000 measured, by the load
    assert "estimator and controller reset" not in f["stdout"], f["stdout"]
    # flown from 34.7 deg: how close is the lockstep test's business (0.05-2.2 deg measured
    # here at the end, the worse on a machine at load average 30)
    assert truth_error_deg(f["gt"], f["t_end"] - 1.0, f["t_end"]).max() < 5.0


def _param_lines(parm: Path) -> dict[str, float]:
    out = {}
    for ln in parm.read_text().splitlines():
        name, value = ln.split()[:2]
        out[name] = float(value)
    return out


@pytest.mark.timeout(120)
def test_mavproxy_fetches_the_parameters_and_param_set_changes_the_plant(tmp_path):
    """MAVProxy as a user's ground station: its parameter fetch completes (it tries MAVLink
    FTP first and falls back to PARAM_REQUEST_LIST), ``param set`` of a disturbance torque
    spins up the free body seen by another peer behind MAVProxy, and an out-of-range value is
    reported as not taken."""
    mp_out = free_udp_port()
    sitl_args = ["--config", "free_body", "--initial-euler-deg", "0,0,0"]
    with (
        SitlProcess(sitl_args, timeout_s=20) as sitl,
        MavProxy(
            tmp_path, f"udpout:{sitl.host}:{sitl.port}", [f"udpin:127.0.0.1:{mp_out}"], shell=True
        ) as mp,
    ):
        mp.wait_for(f"Received {len(PARAMS)} parameters", 40.0)
        mp.wait_for(f"Saved {len(PARAMS)} parameters", 5.0)
        got = _param_lines(mp.state / "mav.parm")
        assert set(got) == PARAMS
        assert got["QST_DIST_Y"] == 0.0 and got["COM_OF_LOSS_T"] > 0.0
        with MavClient(("127.0.0.1", mp_out)) as c:
            c.heartbeat()  # MAVProxy's udpin output sends to whoever spoke last
            rest = c.wait_type("ATTITUDE_QUATERNION", 10.0)
            assert abs(rest.pitchspeed) < 0.05
            mp.command("param set QST_DIST_Y 0.5")
            spun = c.wait_for(
                lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.pitchspeed > 1.0, 10.0
            )
            assert abs(spun.rollspeed) < 0.2 * spun.pitchspeed
        mp.command("param fetch QST_DIST_Y")
        assert "0.5000000" in mp.wait_for("QST_DIST_Y =", 10.0)
        mp.command("param set COM_OF_LOSS_T -1")  # out of range: answered unchanged
        ln = mp.wait_for("Failed to set COM_OF_LOSS_T", 20.0)
        assert f"{got['COM_OF_LOSS_T']:.3g}" in ln or str(got["COM_OF_LOSS_T"]) in ln, ln
