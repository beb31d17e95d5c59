"""The companion daemon (``qst-mav run``) flies the sim rig through the bridge over a paced
pseudo-terminal serial line: it stabilises the rig from the paper's initial attitude at 921600
baud with noise on the line and at 115200 baud with the rates the link budget grants; when the
daemon stops (killed, or at the end of its run) the motors reach the safe state within the
watchdog time. Ground truth comes from the sim rig's own log (one row per 1 ms plant step)."""

import json
import math
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import REPO as REPO_ROOT

from qst_mav import config, quat
from qst_mav.testing.bridge_pty import SimBridgePty

# The rig with k1 retuned for its encoders (the experiments' rig default); the paper's own k1
# chatters at the torque limits on 8192-count encoders (docs/EXPERIMENTS.md).
CONFIG = REPO_ROOT / "configs" / "quanser_3dof_tuned.toml"
Q0 = "0.96,0.2,0.2,-0.1"  # the paper's stabilisation start, 34.7 deg from level
FLIGHT_S = 8.0
WATCHDOG_S = config.load(CONFIG).failsafe.watchdog_s


def _truth(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {k: data[k] for k in data.dtype.names}


def _last_command(d: dict[str, np.ndarray]) -> tuple[int, int]:
    """Rows of the last command (the last change of voltage) and of the last driven step."""
    v = np.stack([d["v_front_v"], d["v_back_v"], d["v_left_v"], d["v_right_v"]], axis=1)
    driven = np.flatnonzero(np.any(v != 0.0, axis=1))
    assert driven.size, "the motors were never driven"
    last = int(driven[-1])
    i = last
    while i > 0 and np.array_equal(v[i - 1], v[last]):
        i -= 1
    return i, last


def _check_stabilised(d: dict[str, np.ndarray]) -> dict[str, float]:
    """Error to level (deg) from the moment the daemon armed to its last command."""
    t = d["t_s"]
    q = np.stack([d["q_w"], d["q_x"], d["q_y"], d["q_z"]], axis=1)
    err = np.degrees(quat.angle_between_batch(q, np.array([1.0, 0.0, 0.0, 0.0])))
    armed = d["armed"] > 0
    assert armed.any(), "the daemon never armed the rig"
    t_arm = t[np.argmax(armed)]
    t_end = t[_last_command(d)[0]]
    assert t_end - t_arm > FLIGHT_S - 1.0
    start = err[np.searchsorted(t, t_arm)]
    at3 = err[np.searchsorted(t, t_arm + 3.0)]
    last = err[(t > t_end - 2.0) & (t <= t_end)]
    out = {"start": start, "at3": at3, "last_mean": last.mean(), "last_max": last.max()}
    assert start == pytest.approx(34.7, abs=0.5), out
    assert at3 < 5.0, out
    assert out["last_mean"] < 1.0 and out["last_max"] < 2.0, out
    return out


def _check_safe_after_stop(
    d: dict[str, np.ndarray], watchdog_line: str, stats: dict[str, Any]
) -> float:
    """The bridge cut the motors watchdog_s after the last valid command (its own clock), and
    the plant's voltages are 0 V from then on."""
    t_cmd = float(watchdog_line.split("last valid command at t=")[1].split()[0])
    t_safe = float(watchdog_line.split("motors safe at t=")[1].split()[0])
    gap = t_safe - t_cmd
    # Both times are printed to 0.1 ms: allow that rounding (and the float subtraction's).
    # Late only by as much as the host let the loop wake late at any deadline of the run
    # (5 ms on an idle machine; a loaded one has measured 6 ms).
    late_s = max(0.005, stats["wake_late_us_max"] / 1e6 + 1e-4)
    assert WATCHDOG_S - 1e-4 <= gap <= WATCHDOG_S + late_s, (watchdog_line, stats)
    v = np.stack([d["v_front_v"], d["v_back_v"], d["v_left_v"], d["v_right_v"]], axis=1)
    _, last = _last_command(d)
    assert last + 1 < len(v) and not np.any(v[last + 1 :])
    return gap


def _daemon(conn: str, cfg: Path, tmp: Path, duration: float | None) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "qst_mav", "run", "--config", str(cfg), "--connect", conn]
    cmd += ["--arm", "--summary", str(tmp / "summary.json")]
    if duration is not None:
        cmd += ["--duration", str(duration)]
    return subprocess.Popen(
        cmd,
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
    )


class _Lines:
    """A process's merged output, read on a thread; ``armed`` set at the daemon's "vehicle
    armed" line."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.text: list[str] = []
        self.armed = threading.Event()
        self.reader = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self.reader.start()

    def _read(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.text.append(line)
            if "vehicle armed" in line:
                self.armed.set()


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_daemon_stabilises_the_rig_at_921600_with_line_noise_then_is_killed(tmp_path):
    log = tmp_path / "truth.csv"
    args = ["--initial-attitude", Q0, "--log", str(log)]
    with SimBridgePty(CONFIG, 921600, noise=3e-4, seed=11, bridge_args=args) as bridge:
        proc = _daemon(bridge.connection_string, CONFIG, tmp_path, None)
        lines = _Lines(proc)
        try:
            # The flight is timed from the daemon's "vehicle armed" (its start-up takes 2 s
            # on an idle machine, more on a loaded one); then it runs until it is killed: no
            # zero command, no goodbye.
            assert lines.armed.wait(30.0), "".join(lines.text)[-2000:]
            with pytest.raises(subprocess.TimeoutExpired):
                proc.wait(FLIGHT_S + 0.5)
        finally:
            proc.kill()
            proc.wait(10)
        lines.reader.join(10)
        out = "".join(lines.text)
        wd = bridge.wait_for_line("watchdog", 2.0)
        assert wd is not None, out[-2000:]
    d = _truth(log)
    _check_stabilised(d)
    _check_safe_after_stop(d, wd, bridge.bridge_stats)
    s, r = bridge.bridge_stats, bridge.relay_stats
    assert r["up_corrupted"] > 0 and r["down_corrupted"] > 0
    assert s["rx_bad"] > 0 and s["commands_rejected"] == 0
    assert s["watchdog_trips"] == 1  # only at the end: the noise never starved the rig
    assert s["tx_dropped"] == 0


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_daemon_stabilises_the_rig_at_115200_at_the_rate_that_fits(tmp_path):
    """The daemon asks for 250 Hz; 115200 baud carries about 99 Hz with its own debug traffic,
    and the bridge says so. The daemon's stale-telemetry timeout must then be set for the slower
    rate (its default is 4 periods of the 250 Hz it asked for)."""
    cfg = tmp_path / "quanser_115200.toml"
    text = CONFIG.read_text(encoding="utf-8")
    assert "\n[failsafe]\n" in text
    cfg.write_text(text.replace("\n[failsafe]\n", "\n[failsafe]\nstale_timeout_s = 0.05\n"))
    log = tmp_path / "truth.csv"
    args = ["--initial-attitude", Q0, "--log", str(log)]
    with SimBridgePty(cfg, 115200, bridge_args=args) as bridge:
        proc = _daemon(bridge.connection_string, cfg, tmp_path, FLIGHT_S)
        try:
            out = proc.communicate(timeout=FLIGHT_S + 20.0)[0]
        finally:
            proc.kill()
        assert proc.returncode == 0, out[-3000:]
        line = bridge.wait_for_line("link 115200: ATTITUDE_QUATERNION 250->", 2.0)
        assert line is not None, bridge.lines
        wd = bridge.wait_for_line("watchdog", 2.0)
        assert wd is not None
    granted = float(line.split("->")[1].split()[0])
    assert 80.0 < granted < 120.0
    summary = json.loads((tmp_path / "summary.json").read_text())
    rate = summary["cycles"] / summary["duration_s"]
    assert rate == pytest.approx(granted, rel=0.1), summary
    assert summary["stale_events"] <= 2, summary  # a late sample on a busy machine, at most
    d = _truth(log)
    _check_stabilised(d)
    _check_safe_after_stop(d, wd, bridge.bridge_stats)
    assert bridge.bridge_stats["tx_dropped"] == 0
    assert bridge.relay_stats["down_overrun"] == 0 and bridge.relay_stats["up_overrun"] == 0
    assert math.isfinite(summary["final_error_est_deg"])
