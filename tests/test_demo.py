"""``qst-mav demo`` end to end (short runs), its convergence rule, and the latency benchmark's
command (run briefly; no timing is asserted)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from support import REPO as REPO_ROOT

from qst_mav.daemon import SUMMARY_KEYS
from qst_mav.demo import check_convergence


def test_convergence_rule():
    t = np.arange(0.0, 10.0, 0.01)
    err = 30.0 * np.exp(-t)  # under 5 deg after ln(6) = 1.79 s
    ok, worst, settle = check_convergence(t, err, 5.0)
    assert ok and worst == pytest.approx(30.0 * np.exp(-7.5), rel=1e-3)
    assert settle == pytest.approx(np.log(6.0), abs=0.011)
    bad = err.copy()
    bad[-10:] = 6.0  # a late excursion
    ok, worst, settle = check_convergence(t, bad, 5.0)
    assert not ok and worst == 6.0 and settle is None
    ok, _, settle = check_convergence(t, np.full_like(t, 1.0), 5.0)
    assert ok and settle == 0.0
    ok, _, settle = check_convergence(t[:3], np.array([9.0, 8.0, 7.0]), 5.0)
    assert not ok and settle is None
    assert check_convergence([], [], 5.0)[0] is False


def test_convergence_rule_gives_a_pulse_the_robustness_allowance():
    """A pulse inside the final window: the 3 s after its start are judged by recovery, not by
    the tolerance; the settling time is the undisturbed one."""
    t = np.arange(0.0, 20.0, 0.01)
    err = np.where(t < 0.8, 30.0, 0.02)
    pushed = err.copy()
    pushed[(t >= 15.0) & (t < 15.8)] = 1.64  # the default config's 15 s pulse, in size
    ok, worst, settle = check_convergence(t, pushed, 1.0, [15.0])
    assert ok and worst == 0.02 and settle == pytest.approx(0.8, abs=0.011)
    assert not check_convergence(t, pushed, 1.0)[0]  # without the allowance it fails
    late = err.copy()
    late[(t >= 15.0) & (t < 18.2)] = 1.64  # not back within 3 s
    ok, worst, _ = check_convergence(t, late, 1.0, [15.0])
    assert not ok and worst == 1.64
    short = t < 16.0  # the flight ends inside the allowance: it must end under the tolerance
    assert check_convergence(t[short], pushed[short], 1.0, [15.0])[0]
    ending = pushed.copy()
    ending[(t >= 15.0) & (t < 16.0)] = 1.64
    ok, worst, _ = check_convergence(t[short], ending[short], 1.0, [15.0])
    assert not ok and worst == 1.64
    assert check_convergence(t, pushed, 1.0, [15.0, 25.0])[0]  # one after the flight: harmless


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_demo_runs_and_writes_its_plot(tmp_path):
    out = tmp_path / "demo"
    p = subprocess.run(
        [sys.executable, "-m", "qst_mav", "demo", "--duration", "17", "--out-dir", str(out)],
        capture_output=True,
        text=True,
        timeout=80,
        cwd=tmp_path,  # not the repository: the shipped config is found from the package
    )
    assert p.returncode == 0, p.stdout + p.stderr
    png = out / "demo.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert f"plot: {png.resolve()}" in p.stdout.replace("\n", "")
    summary = json.loads((out / "summary.json").read_text())
    assert tuple(summary) == SUMMARY_KEYS and summary["cycles"] > 1000
    assert (out / "ground_truth.csv").stat().st_size > 0
    assert (out / "traffic.tlog").stat().st_size > 0
    words = " ".join(p.stdout.split())  # rich wraps at 80 columns, with a trailing space
    assert "34.7 deg from" in words and "quanser_3dof_designed.toml" in words
    # the default config's 15 s pulse is flown, and recovered within the allowance
    assert "disturbances: 0.3 N m pitch pulse at 15 s for 0.5 s; 2 pulses after" in words


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_demo_exits_nonzero_when_it_does_not_converge(tmp_path):
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "qst_mav",
            "demo",
            "--duration",
            "1",
            "--out-dir",
            str(tmp_path),
            "--tolerance-deg",
            "0.01",
        ],
        capture_output=True,
        text=True,
        timeout=80,
        cwd=REPO_ROOT,
    )
    assert p.returncode == 1
    assert "qst-mav demo: did not converge" in p.stderr
    assert (tmp_path / "demo.png").is_file()  # the plot is still written, to see why


def test_demo_bad_arguments(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "qst_mav", "demo", "--duration", "-2", "--out-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )
    assert p.returncode == 2 and "--duration must be positive" in p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_latency_benchmark_runs():
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "qst_mav",
            "bench",
            "latency",
            "--rate",
            "250",
            "--duration",
            "1.5",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=80,
        cwd=REPO_ROOT,
    )
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["cycles"] > 250 and r["e2e_matched"] > 250
    for k in ("processing_us_p50", "processing_us_p99", "e2e_us_p50", "e2e_us_p99"):
        assert r[k] > 0
    assert 0 < r["daemon_cpu_percent"] < 100


def test_the_demo_names_the_disturbances_it_flies():
    """The shipped rig config has the robustness pulses at 15, 30, 45 s: a 20 s demo flies
    the first and says so (it said "the paper's stabilisation test" and nothing else)."""
    from qst_mav import config
    from qst_mav.config import DisturbanceConfig, PulseConfig
    from qst_mav.demo import disturbances

    d = config.load("quanser_3dof").disturbance
    assert disturbances(d, 20.0) == (
        "disturbances: 0.3 N m pitch pulse at 15 s for 0.5 s; "
        "2 pulses after the flight's end, not flown"
    )
    assert disturbances(d, 6.0) == "no disturbances (3 pulses after the flight's end, not flown)"
    assert disturbances(DisturbanceConfig(), 20.0) == "no disturbances"
    more = DisturbanceConfig(
        constant_nm=(0.0, 0.1, 0.0),
        sine_amplitude_nm=(0.05, 0.0, 0.0),
        sine_frequency_hz=0.5,
        random_std_nm=0.01,
        pulses=(PulseConfig(t_s=2.0, axis="roll", magnitude_nm=-0.2, duration_s=0.25),),
    )
    assert disturbances(more, 20.0) == (
        "disturbances: -0.2 N m roll pulse at 2 s for 0.25 s; constant (0, 0.1, 0) N m; "
        "sine (0.05, 0, 0) N m at 0.5 Hz; random 0.01 N m std, 2 Hz"
    )
