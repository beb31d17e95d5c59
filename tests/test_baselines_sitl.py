"""``qst-mav run --config X`` flies every controller.kind against the SITL over UDP.

The SITL in lockstep (deterministic, as tests/test_daemon_sitl.py), the rig model from the
paper's start; the daemon a separate process on the command line a user types."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from support import REPO as REPO_ROOT

from qst_mav import quat
from qst_mav.sitl.process import SitlProcess

pytestmark = pytest.mark.slow

CONFIGS = REPO_ROOT / "configs"
PAPER_Q0 = "0.96,0.2,0.2,-0.1"
ERR0_DEG = math.degrees(quat.angle_between(quat.normalize((0.96, 0.2, 0.2, -0.1)), quat.IDENTITY))
DURATION_S = 3.0
# kind -> (config, largest error allowed over the last 0.5 s of the 3 s run, deg). The
# baselines settle in 0.6-1.5 s (in process); the super-twisting laws need about 4 s to
# settle (lambda = 2 1/s), so at 3 s they are only asked to have come most of the way.
CASES = {
    "sta": ("quanser_3dof_tuned.toml", 0.1 * ERR0_DEG),
    "euler-sta": ("quanser_3dof_tuned.toml", 0.1 * ERR0_DEG),
    "px4-cascade": ("quanser_3dof_px4_cascade.toml", 0.3),
    "lqr": ("quanser_3dof_lqr.toml", 0.3),
    "geometric": ("quanser_3dof_geometric.toml", 0.3),
}


def _config(kind: str, tmp_path: Path) -> Path:
    """The shipped file for ``kind``, with the stale-telemetry failsafe at 5 s: in lockstep
    the vehicle waits for the daemon, so a loaded machine's pause is not stale telemetry (the
    experiments do the same, ``runner.LOCKSTEP_STALE_TIMEOUT_S``)."""
    text = (CONFIGS / CASES[kind][0]).read_text()
    text = text.replace("[failsafe]\n", "[failsafe]\nstale_timeout_s = 5.0\n", 1)
    if kind == "euler-sta":
        text = text.replace("[controller]\n", '[controller]\nkind = "euler-sta"\n', 1)
    p = tmp_path / f"{kind}.toml"
    p.write_text(text)
    return p


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", list(CASES))
def test_qst_mav_run_flies_each_kind_against_the_sitl(kind, tmp_path):
    cfg = _config(kind, tmp_path)
    summary = tmp_path / "summary.json"
    sitl_args = ["--config", str(cfg), "--seed", "1", "--lockstep", "--armed"]
    with SitlProcess([*sitl_args, "--initial-attitude", PAPER_Q0], timeout_s=20) as sitl:
        p = subprocess.run(
            [
                sys.executable, "-m", "qst_mav", "run", "--config", str(cfg),
                "--connect", sitl.connection_string, "--vehicle-time", str(DURATION_S),
                "--log", str(tmp_path), "--summary", str(summary),
            ],
            capture_output=True, text=True, cwd=REPO_ROOT, timeout=90,
        )  # fmt: skip
    (tmp_path / "daemon.out").write_text(p.stdout + p.stderr)
    assert p.returncode == 0, p.stderr
    s = json.loads(summary.read_text())
    with open(tmp_path / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    t = [float(r["t_s"]) for r in rows]
    err = [float(r["error_deg"]) for r in rows]
    assert t[-1] == pytest.approx(DURATION_S, abs=0.01)
    assert err[0] == pytest.approx(ERR0_DEG, abs=0.1)
    tail = [e for ti, e in zip(t, err, strict=True) if ti > DURATION_S - 0.5]
    assert max(tail) < CASES[kind][1]
    assert s["rejected_samples"] == 0 and s["stale_events"] == 0
    assert f"(controller {kind})" in (tmp_path / "daemon.out").read_text()
