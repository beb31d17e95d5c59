"""The daemon in closed loop with the SITL over UDP: lockstep for the deterministic checks, real
time for the smoke test and the timing failsafes. A relay between the two sees every packet."""

from __future__ import annotations

import csv
import json
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink
from support import REPO as REPO_ROOT

from qst_mav import config, quat
from qst_mav.daemon import CSV_COLUMNS, SUMMARY_KEYS, run_daemon
from qst_mav.link import LinkError
from qst_mav.sitl.process import SitlProcess
from qst_mav.testing.udp_relay import UdpRelay

pytestmark = pytest.mark.slow

BASE = REPO_ROOT / "configs" / "quanser_3dof.toml"
PAPER_Q0 = "0.96,0.2,0.2,-0.1"
ERR0_DEG = math.degrees(quat.angle_between(quat.normalize((0.96, 0.2, 0.2, -0.1)), quat.IDENTITY))


@pytest.fixture(autouse=True)
def _restore_logging():
    """``qst-mav run`` points the qst_mav logger at stdout; give it back after each test."""
    import logging

    yield
    lg = logging.getLogger("qst_mav")
    lg.handlers[:] = []
    lg.propagate = True


def _config(tmp_path: Path, **failsafe_link: float) -> Path:
    """The rig's config with some [failsafe] / [link] keys changed (key: 'section.name')."""
    text = BASE.read_text()
    for key, value in failsafe_link.items():
        section, name = key.split("__")
        text = text.replace(f"[{section}]\n", f"[{section}]\n{name} = {value}\n", 1)
    p = tmp_path / "cfg.toml"
    p.write_text(text)
    return p


def _lockstep(tmp_path: Path, **failsafe_link: float) -> Path:
    """The config for a lockstep run: there the vehicle waits for the daemon, so a pause of a
    loaded machine is not stale telemetry (as the experiments do, with 5 s); these tests are
    not about the stale timeout."""
    return _config(tmp_path, failsafe__stale_timeout_s=5.0, **failsafe_link)


def _rows(log_dir: Path) -> list[dict[str, float]]:
    with open(log_dir / "cycles.csv", newline="") as f:
        r = csv.reader(f)
        head = next(r)
        assert tuple(head) == CSV_COLUMNS
        return [dict(zip(head, map(float, row), strict=True)) for row in r]


def _sitl(*args: str, cfg: Path = BASE) -> SitlProcess:
    return SitlProcess(["--config", str(cfg), "--seed", "1", *args], timeout_s=20)


def _daemon(cfg_path: Path, connect: str, vehicle_s: float, log_dir: Path, **kw: Any):
    """A daemon run of ``vehicle_s`` of vehicle time (exact in lockstep)."""
    cfg = config.load(cfg_path)
    kw.setdefault("wall_timeout_s", 30.0)
    return run_daemon(
        cfg, connect=connect, vehicle_time_s=vehicle_s, log_dir=log_dir, handle_signals=False, **kw
    )


@pytest.mark.timeout(90)
def test_lockstep_stabilises_from_the_papers_attitude_and_is_deterministic(tmp_path):
    runs = []
    for k in range(2):
        log_dir = tmp_path / f"run{k}"
        with _sitl("--lockstep", "--armed", "--initial-attitude", PAPER_Q0) as sitl:
            summary = _daemon(_lockstep(tmp_path), sitl.connection_string, 6.0, log_dir)
        runs.append((summary, _rows(log_dir)))
    (s, rows), (_, rows2) = runs
    assert tuple(s) == SUMMARY_KEYS
    # every attitude period answered, from t = 0, none lost or late
    assert [r["t_s"] for r in rows] == pytest.approx([k * 0.004 for k in range(1501)])
    assert s["cycles"] == 1501 and s["stale_events"] == 0
    # bit-for-bit the same commands and states in both runs (latency aside)
    # (NaN where the controller has not run yet: the estimator's warm-up cycles, zero sent)
    strip = [[repr(v) for k, v in r.items() if k != "latency_us"] for r in rows]
    strip2 = [[repr(v) for k, v in r.items() if k != "latency_us"] for r in rows2]
    assert strip == strip2
    err = [r["error_deg"] for r in rows]
    assert err[0] == pytest.approx(ERR0_DEG, abs=0.1)
    # converged: from 34.7 deg to under 1.5 deg by 4 s and under 0.6 deg from 5 s on (the
    # settling is lambda's, ~4 s; the rig's encoder quantization leaves a few tenths)
    assert max(err[1000:]) < 1.5 and max(err[1250:]) < 0.6
    assert s["final_error_est_deg"] == pytest.approx(err[-1], rel=1e-5)  # csv: 6 digits
    # (deadline misses are the machine's speed: a loaded one stalls a cycle past 4 ms now and
    # then, which lockstep absorbs; this test is about determinism and convergence)
    assert s["rejected_samples"] == 0


def _sitl_sends_sim_state() -> bool:
    """The vehicle core that streams SIM_STATE (issue 16, another branch) is in this tree."""
    import importlib.util

    try:
        return importlib.util.find_spec("qst_mav.vehicle.protocol") is not None
    except ModuleNotFoundError:
        return False


@pytest.mark.timeout(90)
@pytest.mark.skipif(not _sitl_sends_sim_state(), reason="this SITL does not stream SIM_STATE")
def test_summary_reports_the_true_error_from_the_sitls_sim_state(tmp_path):
    truth_log = tmp_path / "truth.csv"
    args = ("--lockstep", "--armed", "--initial-attitude", PAPER_Q0, "--log", str(truth_log))
    with _sitl(*args) as sitl:
        s = _daemon(_lockstep(tmp_path), sitl.connection_string, 3.0, tmp_path)
    t_end = _rows(tmp_path)[-1]["t_s"]
    with open(truth_log, newline="") as f:
        truth = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    # the oracle: the SITL's own log (double precision), over the last SIM_STATE period
    near_end = [
        math.degrees(2.0 * math.atan2(math.hypot(r["q_x"], r["q_y"], r["q_z"]), abs(r["q_w"])))
        for r in truth
        if t_end - 0.025 <= r["t_s"] <= t_end
    ]
    assert near_end and s["final_error_true_deg"] is not None
    assert min(near_end) - 1e-4 <= s["final_error_true_deg"] <= max(near_end) + 1e-4
    assert s["final_error_est_deg"] is not None  # both: the estimate's and the truth's


@pytest.mark.timeout(60)
def test_realtime_smoke(tmp_path):
    with _sitl("--initial-attitude", PAPER_Q0) as sitl:
        s = _daemon(BASE, sitl.connection_string, 2.0, tmp_path, arm=True)
    # 2 s of vehicle time at 250 Hz is 501 samples; a loaded machine supersedes some (they
    # update the estimate, unanswered), so only the bounds that hold on any machine; the
    # latency's numbers are qst-mav bench latency's business
    assert 250 <= s["cycles"] <= 505
    assert s["vehicle_time_s"] == pytest.approx(2.0, abs=0.0041)
    assert s["latency_us_p50"] is not None and s["latency_us_p50"] > 0
    assert s["final_error_est_deg"] < ERR0_DEG
    assert s["duration_s"] == pytest.approx(2.0, abs=0.25)  # real time: our clock, roughly
    assert s["end_reason"] == "vehicle-time" and s["vehicle_lost_s"] is None


@pytest.mark.timeout(60)
def test_stale_telemetry_zero_torque_no_heartbeat_resume(tmp_path):
    hold = {"t0": 0.0}

    def up(msgs: list[Any], data: bytes, t: int) -> bytes | None:
        # 0.5 s after the first torque the loop sent (not after the first sample: a handshake
        # slowed by a loaded machine would hide the gap in its backlog), nothing for 0.4 s
        if not hold["t0"] and any(
            m.get_type() == "SET_ACTUATOR_CONTROL_TARGET" and any(m.controls[:3]) for m in msgs
        ):
            hold["t0"] = t + 0.5e9
        return data

    def down(msgs: list[Any], data: bytes, t: int) -> bytes | None:
        return None if hold["t0"] and hold["t0"] <= t < hold["t0"] + 0.4e9 else data

    with (
        _sitl("--initial-attitude", PAPER_Q0) as sitl,
        UdpRelay(sitl.address, down_hook=down, up_hook=up) as relay,
    ):
        s = _daemon(BASE, f"udpout:127.0.0.1:{relay.port}", 2.5, tmp_path, arm=True)
        cmds = relay.messages("up", "SET_ACTUATOR_CONTROL_TARGET")
        beats = [
            (t, m) for t, m in relay.messages("up", "HEARTBEAT") if m.get_srcComponent() == 191
        ]
        atts = relay.messages("down", "ATTITUDE_QUATERNION")  # the ones forwarded
    t0 = hold["t0"]
    # The gap as the daemon saw it, in vehicle time (the last sample before it, the first
    # after it) and in the relay's time (when that first one was forwarded): no wall-clock
    # margins, so a loaded machine does not move the edges.
    last_ms = max(m.time_boot_ms for t, m in atts if t < t0)
    back_t, back_ms = min((t, m.time_boot_ms) for t, m in atts if t >= t0)
    assert back_ms - last_ms >= 390
    assert s["stale_events"] >= 1
    # in the gap: zeros only (stamped in the vehicle's time), repeated at 10 Hz
    during = [(t, m) for t, m in cmds if last_ms * 1000 < m.time_usec < back_ms * 1000]
    assert len(during) >= 2
    assert all(list(m.controls[:3]) == [0.0, 0.0, 0.0] for _, m in during)
    # from the first zero until the data is back the daemon does not claim health
    assert not [t for t, _ in beats if during[0][0] <= t < back_t]
    after = [m for _, m in cmds if m.time_usec >= back_ms * 1000]
    assert after and any(any(c != 0.0 for c in m.controls[:3]) for m in after)
    assert [t for t, _ in beats if t >= back_t]  # healthy again: heartbeat at once


def _corrupt_every(n: int):
    """A down hook that corrupts every n-th ATTITUDE_QUATERNION in turn: NaN, a norm of 1.2,
    a time 100 ms in the past. Returns (hook, counts)."""
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    counts = {"seen": 0, "nan": 0, "norm": 0, "backwards": 0}

    def hook(msgs: list[Any], data: bytes, t: int) -> bytes | None:
        out = b""
        for m in msgs:
            if m.get_type() == "ATTITUDE_QUATERNION":
                counts["seen"] += 1
                k = counts["seen"]
                if k % n == 0 and m.time_boot_ms > 200:
                    kind = ("nan", "norm", "backwards")[(k // n) % 3]
                    counts[kind] += 1
                    q = [m.q1, m.q2, m.q3, m.q4]
                    tb = m.time_boot_ms
                    if kind == "nan":
                        q[1] = math.nan
                    elif kind == "norm":
                        q = [1.2 * v for v in q]
                    else:
                        tb -= 100
                    enc.seq = m.get_seq()
                    out += enc.attitude_quaternion_encode(
                        tb, *q, m.rollspeed, m.pitchspeed, m.yawspeed
                    ).pack(enc)
                    continue
            out += bytes(m.get_msgbuf())
        return out

    return hook, counts


@pytest.mark.timeout(60)
def test_invalid_samples_rejected_counted_and_never_a_nan_sent(tmp_path):
    hook, counts = _corrupt_every(20)
    with (
        _sitl("--lockstep", "--armed", "--initial-attitude", PAPER_Q0) as sitl,
        UdpRelay(sitl.address, down_hook=hook) as relay,
    ):
        s = _daemon(_lockstep(tmp_path), f"udpout:127.0.0.1:{relay.port}", 4.0, tmp_path)
        cmds = relay.messages("up", "SET_ACTUATOR_CONTROL_TARGET")
    bad = counts["nan"] + counts["norm"] + counts["backwards"]
    assert min(counts["nan"], counts["norm"], counts["backwards"]) >= 10
    assert s["rejected_samples"] >= bad
    assert all(all(math.isfinite(c) and -1.0 <= c <= 1.0 for c in m.controls) for _, m in cmds)
    rows = _rows(tmp_path)
    assert s["cycles"] == len(rows) and s["cycles"] >= 1001 - bad
    assert max(r["error_deg"] for r in rows[-100:]) < 2.0  # still flies


def _command(port: int, cmd: int, p1: float) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sock.sendto(
        mav.command_long_encode(1, 1, cmd, 0, p1, 0, 0, 0, 0, 0, 0).pack(mav), ("127.0.0.1", port)
    )
    sock.close()


@pytest.mark.timeout(60)
def test_vehicle_disarmed_no_commands_integral_reset(tmp_path):
    with _sitl("--initial-attitude", PAPER_Q0) as sitl, UdpRelay(sitl.address) as relay:
        import threading

        sent: dict[str, int] = {}

        def script() -> None:
            deadline = time.monotonic() + 20
            while len(relay.messages("up", "SET_ACTUATOR_CONTROL_TARGET")) < 150:
                if time.monotonic() > deadline:
                    return
                time.sleep(0.01)
            sent["disarm"] = time.monotonic_ns()
            _command(sitl.port, 400, 0.0)  # disarm behind the daemon's back
            time.sleep(1.5)
            sent["arm"] = time.monotonic_ns()
            _command(sitl.port, 400, 1.0)

        th = threading.Thread(target=script)
        th.start()
        # (not a test of the stale timeout: a wide one, so a loaded machine's pause is none)
        cfg = _config(tmp_path, failsafe__stale_timeout_s=1.0)
        s = _daemon(cfg, f"udpout:127.0.0.1:{relay.port}", 5.0, tmp_path, arm=True)
        th.join()
        cmds = relay.messages("up", "SET_ACTUATOR_CONTROL_TARGET")
        hbs = relay.messages("down", "HEARTBEAT")
        atts = relay.messages("down", "ATTITUDE_QUATERNION")
    # the daemon learns of it from the vehicle's next HEARTBEAT (1 Hz)
    disarmed = [t for t, m in hbs if not m.base_mode & 128 and t > sent["disarm"]]
    rearmed = [t for t, m in hbs if m.base_mode & 128 and t > sent["arm"]]
    assert disarmed and rearmed
    assert [t for t, _ in cmds if sent["disarm"] - 0.5e9 < t < sent["disarm"]]  # was flying
    # no sample forwarded after the disarmed HEARTBEAT is answered until the armed one
    # (the daemon reads them in order; only answers to earlier samples may still be on the
    # way, however loaded the machine)
    fwd = {m.time_boot_ms * 1000: t for t, m in atts}
    silent = [m for t, m in cmds if t < rearmed[0] and fwd.get(m.time_usec, 0) > disarmed[0]]
    assert silent == []
    assert not [t for t, _ in cmds if disarmed[0] + 0.5e9 < t < rearmed[0]]
    assert [t for t, _ in cmds if t > rearmed[0]]  # control again after re-arming
    rows = _rows(tmp_path)
    gaps = [i for i in range(1, len(rows)) if rows[i]["t_s"] - rows[i - 1]["t_s"] > 0.5]
    assert len(gaps) == 1
    first = rows[gaps[0]]
    k2 = config.load(BASE).controller.k2
    assert all(abs(first[f"int_{a}"]) <= k * 0.0041 for a, k in zip("xyz", k2, strict=True))
    assert s["stale_events"] == 0


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_sends_zero_flushes_logs_and_exits_zero(tmp_path, sig):
    summary_file = tmp_path / "summary.json"
    with (
        _sitl("--lockstep", "--armed", "--initial-attitude", PAPER_Q0) as sitl,
        UdpRelay(sitl.address) as relay,
    ):
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "qst_mav",
                "run",
                "--config",
                str(BASE),
                "--connect",
                f"udpout:127.0.0.1:{relay.port}",
                "--log",
                str(tmp_path),
                "--summary",
                str(summary_file),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=REPO_ROOT,
        )
        deadline = time.monotonic() + 20
        while len(relay.messages("up", "SET_ACTUATOR_CONTROL_TARGET")) < 300:
            assert time.monotonic() < deadline and proc.poll() is None, proc.stderr
            time.sleep(0.05)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=10)
        time.sleep(0.2)
        cmds = relay.messages("up", "SET_ACTUATOR_CONTROL_TARGET")
        atts = relay.messages("down", "ATTITUDE_QUATERNION")
    assert proc.returncode == 0, err
    last = cmds[-1][1]
    assert list(last.controls[:3]) == [0.0, 0.0, 0.0]
    assert last.time_usec == cmds[-2][1].time_usec  # answers the last sample it had
    assert last.time_usec // 1000 in {m.time_boot_ms for _, m in atts}
    summary = json.loads(summary_file.read_text())
    assert tuple(summary) == SUMMARY_KEYS
    assert json.loads(out.strip().splitlines()[-1]) == summary  # printed too
    assert len(_rows(tmp_path)) == summary["cycles"] >= 300
    assert (tmp_path / "traffic.tlog").stat().st_size > 0
    assert "stopping" in out


def _run_cli(relay_port: int, summary: Path, *extra: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "qst_mav", "run", "--config", str(BASE), "--arm"]
    cmd += ["--connect", f"udpout:127.0.0.1:{relay_port}", "--summary", str(summary), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop_the_vehicle_after(sitl: SitlProcess, relay: UdpRelay, flown_s: float) -> int:
    """Let the daemon fly the SITL for ``flown_s`` after its first command, then stop the SITL
    (SIGTERM: it exits and streams no more); when the first command went out (relay's ns)."""
    deadline = time.monotonic() + 20
    while not (cmds := relay.messages("up", "SET_ACTUATOR_CONTROL_TARGET")):
        assert time.monotonic() < deadline, "the daemon never flew the vehicle"
        time.sleep(0.01)
    first = cmds[0][0]
    time.sleep(max(0.0, (first + flown_s * 1e9 - time.monotonic_ns()) / 1e9))
    sitl.terminate()
    return first


GRACE_S = 1.5  # the exit itself: the zero command, logs, the interpreter's shutdown


@pytest.mark.timeout(60)
def test_run_duration_ends_non_zero_when_the_vehicle_stops_and_does_not_return(tmp_path):
    """qst-mav run --duration 5 against a SITL that stops after 1 s: it ends on our clock
    (--duration is not vehicle time), with exit 3 and the reason, warning meanwhile."""
    summary_file = tmp_path / "summary.json"
    with _sitl("--initial-attitude", PAPER_Q0) as sitl, UdpRelay(sitl.address) as relay:
        proc = _run_cli(relay.port, summary_file, "--duration", "5")
        first = _stop_the_vehicle_after(sitl, relay, 1.0)
        out, err = proc.communicate(timeout=30)
        ended = time.monotonic_ns()
    assert proc.returncode == 3, err
    assert (ended - first) / 1e9 <= 5.0 + GRACE_S
    summary = json.loads(summary_file.read_text())
    assert summary["end_reason"] == "duration"
    assert summary["vehicle_lost_s"] == pytest.approx(4.0, abs=0.5)
    assert "vehicle lost: duration over with the vehicle silent for" in err
    # a warning every 2 s of the silence, saying for how long
    lines = [ln for ln in out.splitlines() if "telemetry stale: no valid attitude" in ln]
    said = [ln.split("for ")[1].split(" s")[0] for ln in lines]
    # (the last check before the end may come a moment before the silence reaches a
    # multiple of 2 s that the summary's figure, taken at shutdown, has just passed)
    lost = summary["vehicle_lost_s"]
    every_2_s = [f"{2.0 * k:.1f}" for k in range(1, int(lost / 2.0) + 1)]
    assert said[0] == "2.0" and said == every_2_s[: len(said)]
    assert len(said) >= int((lost - 0.1) / 2.0)


@pytest.mark.timeout(60)
def test_run_gives_up_on_a_vehicle_that_does_not_return(tmp_path):
    summary_file = tmp_path / "summary.json"
    with _sitl("--initial-attitude", PAPER_Q0) as sitl, UdpRelay(sitl.address) as relay:
        proc = _run_cli(relay.port, summary_file, "--give-up", "2.5", "--timeout", "40")
        first = _stop_the_vehicle_after(sitl, relay, 1.0)
        out, err = proc.communicate(timeout=30)
        ended = time.monotonic_ns()
    assert proc.returncode == 3, err
    assert (ended - first) / 1e9 <= 1.0 + 2.5 + GRACE_S
    summary = json.loads(summary_file.read_text())
    assert summary["end_reason"] == "vehicle-lost"
    assert summary["vehicle_lost_s"] == pytest.approx(2.5, abs=0.1)
    assert "vehicle lost: gave up after" in err and "vehicle lost: no valid attitude" in out


@pytest.mark.timeout(60)
def test_signing_closed_loop_accepts_signed_rejects_unsigned(tmp_path):
    key = tmp_path / "key.txt"
    key.write_text("qst-mav test key\n")
    # real time: the SITL's lockstep resend repeats the awaited sample's bytes, which a
    # signing receiver must reject as a replay (old timestamp)
    with _sitl("--signing-key", str(key)) as sitl:
        s = _daemon(
            BASE, sitl.connection_string, 2.0, tmp_path / "a", signing_key_path=str(key), arm=True
        )
    # (real time: checking every signature costs time, and a loaded machine supersedes
    # samples, so the count is only a floor that says control went on for the 2 s)
    assert s["cycles"] >= 50 and s["rejected_samples"] == 0
    assert s["vehicle_time_s"] == pytest.approx(2.0, abs=0.0041)
    cfg = _config(tmp_path, link__heartbeat_timeout_s=1.0)
    with _sitl() as sitl, pytest.raises(LinkError, match="no HEARTBEAT"):  # unsigned vehicle
        _daemon(cfg, sitl.connection_string, 1.0, tmp_path / "b", signing_key_path=str(key))


@pytest.mark.timeout(60)
def test_ground_station_attitude_target_takes_over_while_it_arrives(tmp_path):
    enc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    q_t = quat.from_euler(math.radians(10.0), 0.0, 0.0)

    def down(msgs: list[Any], data: bytes, t: int) -> bytes | None:
        for m in msgs:
            if m.get_type() == "ATTITUDE_QUATERNION" and 1000 <= m.time_boot_ms < 2000:
                tgt = enc.set_attitude_target_encode(0, 1, 1, 7 | 64, list(q_t), 0, 0, 0, 0)
                return data + tgt.pack(enc)
        return data

    cfg = _lockstep(tmp_path, link__attitude_target_timeout_s=0.05)
    with _sitl("--lockstep", "--armed") as sitl, UdpRelay(sitl.address, down_hook=down) as relay:
        _daemon(cfg, f"udpout:127.0.0.1:{relay.port}", 4.0, tmp_path)
    rows = _rows(tmp_path)

    def qd(r: dict[str, float]) -> tuple[float, float, float, float]:
        return (r["qd_w"], r["qd_x"], r["qd_y"], r["qd_z"])

    assert all(qd(r) == quat.IDENTITY for r in rows if r["t_s"] < 0.999)
    during = [r for r in rows if 1.01 <= r["t_s"] < 1.999]
    assert during and all(quat.angle_between(qd(r), q_t) < 1e-6 for r in during)
    assert all(qd(r) == quat.IDENTITY for r in rows if r["t_s"] >= 3.0)
    # and the vehicle follows it: about 10 deg of roll by 2 s
    r2 = min(rows, key=lambda r: abs(r["t_s"] - 1.99))
    roll = quat.to_euler((r2["q_w"], r2["q_x"], r2["q_y"], r2["q_z"]))[0]
    assert math.degrees(roll) == pytest.approx(10.0, abs=4.0)


@pytest.mark.timeout(30)
def test_no_vehicle_exits_one_with_a_clear_message(tmp_path, capsys):
    from qst_mav.cli import main

    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    cfg = _config(tmp_path, link__heartbeat_timeout_s=0.5)
    rc = main(
        ["run", "--config", str(cfg), "--connect", f"udpout:127.0.0.1:{silent.getsockname()[1]}"]
    )
    silent.close()
    err = capsys.readouterr().err
    assert rc == 1
    assert "qst-mav run: error: no HEARTBEAT from a vehicle" in err and "Traceback" not in err


def test_bad_arguments_exit_two(tmp_path, capsys):
    from qst_mav.cli import main

    assert main(["run", "--config", str(BASE), "--duration", "-1"]) == 2
    assert "--duration must be positive" in capsys.readouterr().err
    assert main(["run", "--config", str(BASE), "--rt-priority", "0"]) == 2
    assert main(["run", "--config", str(BASE), "--timeout", "0"]) == 2
    assert "--timeout must be positive" in capsys.readouterr().err
    assert main(["run", "--config", str(BASE), "--give-up", "-1"]) == 2
    assert "--give-up must be seconds > 0, or 0 for never" in capsys.readouterr().err
    assert main(["run", "--config", str(tmp_path / "missing.toml")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_journald_log_format(monkeypatch, capsys):
    import io
    import logging

    from qst_mav.daemon import setup_logging

    monkeypatch.setenv("JOURNAL_STREAM", "8:1234")
    buf = io.StringIO()
    setup_logging(stream=buf)
    logging.getLogger("qst_mav.daemon").warning("stale telemetry")
    logging.getLogger("qst_mav.daemon").info("armed")
    assert buf.getvalue().splitlines() == ["<4>stale telemetry", "<6>armed"]
    monkeypatch.delenv("JOURNAL_STREAM")
    setup_logging(stream=buf)
    logging.getLogger("qst_mav.daemon").info("plain")
    assert buf.getvalue().splitlines()[-1].endswith("INFO plain")
    logging.getLogger("qst_mav").handlers[:] = []
    logging.getLogger("qst_mav").propagate = True
