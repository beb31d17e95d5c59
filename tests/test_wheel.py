"""The product as a user gets it (issue 16): a wheel built from the checkout, installed with its
declared dependencies from the package registry into a fresh venv (no site-packages of this
one), run from a temporary folder: ``qst-mav demo``, ``gains``, ``config list``, ``bench``,
and ``qst-mav sitl`` heard by a ground station on UDP 14550 as PX4 SITL is.

Port 14550 is the machine's, not the test's: runs on one machine take turns through a file
lock, and the test skips (saying so) only if another program holds the port
(tests/test_peers_ports.py, ``exclusive_udp_port``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from test_peers_ports import exclusive_udp_port

REPO = Path(__file__).resolve().parent.parent
GCS_PORT = 14550  # PX4 SITL's (and ours) ground-station destination


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory) -> Path:
    """A fresh venv with the checkout's wheel and its dependencies (about 30 s here)."""
    root = tmp_path_factory.mktemp("wheel")
    src = _tracked_copy(root / "src")
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", str(src), "-w", str(root)],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert build.returncode == 0, build.stderr
    (whl,) = root.glob("qst_mav-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    assert "qst_mav/data/quanser_3dof.toml" in names and "qst_mav/sitl/process.py" in names
    assert not [n for n in names if n.startswith("sitl/")]  # no top-level 'sitl' package
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    inst = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q", str(whl)]
    done = subprocess.run(inst, capture_output=True, text=True, timeout=400, env=_env())
    assert done.returncode == 0, done.stdout + done.stderr
    return venv


def _tracked_copy(dest: Path) -> Path:
    """The checkout's tracked files (symlinks kept) copied to dest: setuptools' build/ in the
    checkout would keep modules that have since moved, and they would ship in the wheel."""
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True)
    for rel in filter(None, listed.stdout.decode().split("\0")):
        to = dest / rel
        to.parent.mkdir(parents=True, exist_ok=True)
        if (REPO / rel).is_symlink():
            to.symlink_to(os.readlink(REPO / rel))
        elif (REPO / rel).exists():  # deleted but not yet committed: not part of the tree
            shutil.copy2(REPO / rel, to)
    return dest


def _env() -> dict[str, str]:
    """This process's environment without what would point a child at the checkout's venv."""
    drop = ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME", "PYTHONSTARTUP")
    return {k: v for k, v in os.environ.items() if k not in drop}


def _run(venv: Path, cwd: Path, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(venv / "bin" / "qst-mav"), *args],
        cwd=cwd,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow
@pytest.mark.timeout(600)  # the module's venv is built inside the first test's time
def test_the_wheel_is_not_the_checkout(wheel_venv, tmp_path):
    py = wheel_venv / "bin" / "python"
    code = "import qst_mav.sitl as s, pymavlink, mavsdk; print(s.__file__)"
    where = subprocess.run(
        [str(py), "-c", code], cwd=tmp_path, env=_env(), capture_output=True, text=True
    )
    assert where.returncode == 0, where.stderr
    assert str(REPO) not in where.stdout and str(wheel_venv) in where.stdout
    top = subprocess.run([str(py), "-c", "import sitl"], cwd=tmp_path, capture_output=True)
    assert top.returncode != 0, "the wheel must not install a top-level 'sitl' package"
    sys_site = subprocess.run(
        [str(py), "-c", "import sys; print(sys.flags.no_site, sys.path)"],
        env=_env(),
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert str(Path(sys.executable).parent.parent) not in sys_site  # not this venv's packages


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_installed_wheel_works_from_any_folder(wheel_venv, tmp_path):
    r = _run(wheel_venv, tmp_path, "gains", "quanser_3dof")
    assert r.returncode == 0, r.stderr
    assert "quanser_3dof.toml" in r.stdout
    r = _run(wheel_venv, tmp_path, "config", "list")
    assert r.returncode == 0 and "quanser_3dof_tuned " in r.stdout, r.stderr
    r = _run(wheel_venv, tmp_path, "bench", "plant", "--steps", "200", "--repeat", "1",
             "--lockstep-s", "0.3")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "lockstep UDP" in r.stdout
    r = _run(wheel_venv, tmp_path, "bench", "estimator", "--duration", "2", "--json")
    assert r.returncode == 0, r.stderr
    assert list(tmp_path.iterdir()) == []  # none of these writes into the working folder


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_installed_experiment_flies_over_mavlink(wheel_venv, tmp_path):
    """``qst-mav experiment stabilize`` from the wheel: the SITL and the daemon as the
    installed package's subprocesses, lockstep over UDP, metrics written."""
    out = tmp_path / "exp"
    r = _run(wheel_venv, tmp_path, "experiment", "stabilize", "--duration", "10", "-q",
             "--out", str(out), timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr  # every verdict passed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["converged"] and metrics["final_error_deg"] < 0.5, metrics


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_installed_demo_flies_and_converges(wheel_venv, tmp_path):
    # 8 s: the paper's start settles in about 4 s; the config's pulse at 15 s is not flown
    r = _run(wheel_venv, tmp_path, "demo", "--duration", "8", timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    out = tmp_path / "demo-output"
    for name in ("demo.png", "cycles.csv", "traffic.tlog", "ground_truth.csv", "summary.json"):
        assert (out / name).stat().st_size > 0, name
    s = json.loads((out / "summary.json").read_text())
    assert s["cycles"] >= 0.8 * 250 * 8, s
    # rc 0 is the demo's own verdict (true error under 1 deg over the last quarter); check it
    # from its ground truth over the daemon's last 2 s
    t_end = np.loadtxt(out / "cycles.csv", delimiter=",", skiprows=1, ndmin=2)[-1, 0]
    gt = np.loadtxt(out / "ground_truth.csv", delimiter=",", skiprows=1, ndmin=2)
    w = np.abs(gt[(gt[:, 0] >= t_end - 2.0) & (gt[:, 0] <= t_end), 1])  # t_s, q_w, ...
    assert w.size > 1000
    assert 0.0 < np.degrees(2.0 * np.arccos(np.clip(w, 0.0, 1.0))).max() < 1.0


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_installed_sitl_is_heard_on_14550_like_px4s(wheel_venv, tmp_path):
    """A ground station listening on 14550, sending nothing, hears the vehicle: HEARTBEAT and
    ATTITUDE_QUATERNION from system 1 (``--listen`` on a free port: only 14550 is tested)."""
    argv = ["sitl", "--config", "quanser_3dof", "--listen", "127.0.0.1:0", "--duration", "20"]
    with exclusive_udp_port(GCS_PORT):
        gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{GCS_PORT}")
        sitl = subprocess.Popen(
            [str(wheel_venv / "bin" / "qst-mav"), *argv],
            cwd=tmp_path,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert sitl.stdout is not None
            first = sitl.stdout.readline()
            assert first.startswith("listening on 127.0.0.1:"), first
            # what comes from the vehicle's own socket: not another vehicle on this machine
            port = int(first.rsplit(":", 1)[1])
            heard = _hear(gcs, {"HEARTBEAT", "ATTITUDE_QUATERNION"}, port, 20.0)
        finally:
            sitl.terminate()
            _, err = sitl.communicate(timeout=10)
            gcs.close()
    assert sitl.returncode == 0, err
    assert set(heard) == {"HEARTBEAT", "ATTITUDE_QUATERNION"}, (heard, err)
    hb, q = heard["HEARTBEAT"], heard["ATTITUDE_QUATERNION"]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID  # a vehicle, not a companion
    assert abs(q.q1**2 + q.q2**2 + q.q3**2 + q.q4**2 - 1.0) < 1e-5


def _hear(conn: Any, types: set[str], from_port: int, timeout_s: float) -> dict[str, Any]:
    """The first message of each type heard from 127.0.0.1:from_port within timeout_s."""
    heard: dict[str, Any] = {}
    end = time.monotonic() + timeout_s
    while set(heard) != types and time.monotonic() < end:
        conn.clients.clear()  # udpin: the senders of the datagrams read by this call
        m = conn.recv_match(type=sorted(types), blocking=True, timeout=0.5)
        if m is not None and conn.clients == {("127.0.0.1", from_port)}:
            heard.setdefault(m.get_type(), m)
    return heard
