"""``qst-mav experiment stabilize --transport serial``: the sim rig through the bridge over a
paced pseudo-terminal converges like the UDP (lockstep SITL) run of the same experiment."""

import json
import subprocess
import sys

import pytest
from support import REPO as REPO_ROOT

DURATION_S = 7.0


def _experiment(transport: str, out) -> dict:
    cmd = [sys.executable, "-m", "qst_mav", "experiment", "stabilize", "-q"]
    cmd += ["--transport", transport, "--duration", str(DURATION_S), "--out", str(out)]
    p = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    return json.loads((out / "metrics.json").read_text())


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_stabilize_over_serial_converges_like_the_udp_run(tmp_path):
    serial = _experiment("serial", tmp_path / "serial")
    udp = _experiment("mavlink", tmp_path / "udp")
    for m in (serial, udp):
        assert m["converged"] is True
        assert m["final_error_deg"] < 0.5
    # The same stages on the same plant: the settling is the same to a few control periods,
    # though the serial run is real time (jitter, 1 ms plant steps) and the UDP one lockstep.
    assert serial["settling_time_s"] == pytest.approx(udp["settling_time_s"], abs=0.2)
    assert serial["rmse_deg"] == pytest.approx(udp["rmse_deg"], rel=0.1)
    assert (tmp_path / "serial" / "serial-quaternion" / "truth.csv").stat().st_size > 0


@pytest.mark.timeout(60)
def test_serial_transport_refuses_the_free_body(tmp_path):
    cmd = [sys.executable, "-m", "qst_mav", "experiment", "singularity", "-q"]
    cmd += ["--transport", "serial", "--duration", "1", "--out", str(tmp_path)]
    p = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode != 0
    err = p.stdout + p.stderr
    assert "serial transport flies the Quanser rig" in err and "Traceback" not in err
