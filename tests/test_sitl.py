"""``qst-mav sitl`` over real UDP on 127.0.0.1: lockstep, streams and rates, commands, offboard
loss, bad input, signing, peers. Each test starts its own vehicle with the harness."""

from __future__ import annotations

import csv
import hashlib
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from support import REPO as REPO_ROOT

from qst_mav import quat
from qst_mav.sitl.plant import LOG_COLUMNS
from qst_mav.sitl.process import SitlProcess
from qst_mav.testing.mavclient import MavClient

CONFIGS = REPO_ROOT / "configs"
FREE = str(CONFIGS / "free_body.toml")
RIG = str(CONFIGS / "quanser_3dof.toml")

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED


def free_body_with(tmp_path: Path, extra: str) -> str:
    """free_body.toml plus extra TOML sections (it has no [failsafe], [link], [disturbance])."""
    p = tmp_path / "cfg.toml"
    p.write_text((CONFIGS / "free_body.toml").read_text() + "\n" + extra)
    return str(p)


def pd_controls(m: Any) -> list[float]:
    """A deterministic function of the received attitude (a crude PD to level), so that a
    lockstep log depends on every sample the vehicle sent."""
    rv = quat.to_rotvec((m.q1, m.q2, m.q3, m.q4))
    w = (m.rollspeed, m.pitchspeed, m.yawspeed)
    w = tuple(0.0 if math.isnan(v) else v for v in w)
    return [max(-1.0, min(1.0, -0.8 * r - 0.2 * wi)) for r, wi in zip(rv, w, strict=True)]


def fly_lockstep(sitl: SitlProcess, client: MavClient, timeout_s: float = 20.0) -> list[int]:
    """Answer every ATTITUDE_QUATERNION until the vehicle exits; the sample times seen."""
    client.heartbeat()
    seen: list[int] = []
    while sitl.poll() is None:
        for m in client.recv(0.2):
            if m.get_type() == "ATTITUDE_QUATERNION":
                seen.append(m.time_boot_ms)
                client.controls(m.time_boot_ms * 1000, pd_controls(m))
    assert sitl.wait(timeout_s) == 0
    return seen


def read_log(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open() as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


# ---- lockstep ---------------------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_two_lockstep_runs_with_one_seed_give_identical_logs(tmp_path):
    logs = []
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        log = tmp_path / f"{name}.csv"
        args = ["--config", FREE, "--lockstep", "--armed", "--seed", str(seed), "--duration",
                "1.0", "--initial-euler-deg", "20,-15,30", "--log", str(log)]  # fmt: skip
        with SitlProcess(args) as sitl, MavClient(sitl.address) as client:
            seen = fly_lockstep(sitl, client)
        # Every sample once, 4 ms apart in simulated time, none skipped.
        assert seen == list(range(0, 1000, 4)) or seen == list(range(0, 1004, 4))
        assert f"commands_applied={len(range(0, 1000, 4))}" in sitl.lines[-1]
        logs.append(log.read_bytes())
    assert logs[0] == logs[1]
    assert logs[0] != logs[2]  # the seed reaches the sensor noise
    header, data = read_log(tmp_path / "a.csv")
    assert header == list(LOG_COLUMNS)
    assert data.shape == (1000, len(LOG_COLUMNS))
    assert data[:, 0] == pytest.approx(np.arange(1, 1001) * 0.001)
    # The controller's answers reached the plant: torque applied, the tilt reduced.
    tau = data[:, LOG_COLUMNS.index("tau_x_nm") : LOG_COLUMNS.index("tau_z_nm") + 1]
    assert np.abs(tau).max() > 0.1
    q_end = tuple(data[-1, 1:5])
    q_start = quat.from_euler(math.radians(20), math.radians(-15), math.radians(30))
    assert quat.angle_between(q_end, quat.IDENTITY) < quat.angle_between(q_start, quat.IDENTITY)
    assert set(data[:, -1]) == {1.0}


@pytest.mark.timeout(30)
def test_lockstep_free_runs_while_disarmed_and_waits_when_armed():
    with SitlProcess(["--config", RIG, "--lockstep"]) as sitl, MavClient(sitl.address) as c:
        c.heartbeat()
        msgs = [m for _, m in c.collect(0.6) if m.get_type() == "ATTITUDE_QUATERNION"]
        span = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000.0
        assert 0.4 < span < 0.7  # disarmed: real-time pace
        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        ack = c.wait_type("COMMAND_ACK", 2.0)
        assert (ack.command, ack.result) == (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, ACCEPTED)
        # Armed and unanswered: time stands still (the awaited sample is only resent).
        stamps = {
            m.time_boot_ms for _, m in c.collect(0.7) if m.get_type() == "ATTITUDE_QUATERNION"
        }
        assert len(stamps) <= 2  # the sample in flight when the arm command landed, at most
        last = max(stamps)
        # Answering advances exactly one attitude period per answer.
        got = []
        t_ms = last
        for _ in range(20):
            c.controls(t_ms * 1000, [0.0, 0.0, 0.0])
            m = c.wait_for(
                lambda m, t=t_ms: m.get_type() == "ATTITUDE_QUATERNION" and m.time_boot_ms > t,
                2.0,
            )
            got.append(m.time_boot_ms - t_ms)
            t_ms = m.time_boot_ms
        assert got == [4] * 20


@pytest.mark.timeout(30)
def test_lockstep_times_out_clearly_when_the_controller_is_silent():
    sitl = SitlProcess(["--config", RIG, "--lockstep", "--armed", "--lockstep-timeout", "0.5"])
    sitl.start()
    rc = sitl.wait(10.0)
    err = sitl.stderr_text()
    sitl.terminate()
    assert rc == 3
    assert "controller went silent" in err and "Traceback" not in err


# ---- streams ----------------------------------------------------------------------------------


def rate_hz(msgs: list[Any], stamp: str, scale: float) -> float:
    t = [getattr(m, stamp) * scale for m in msgs]
    return (len(t) - 1) / (t[-1] - t[0])


@pytest.mark.timeout(40)
def test_streams_arrive_at_the_requested_rates_and_set_message_interval_changes_them():
    with SitlProcess(["--config", FREE]) as sitl, MavClient(sitl.address) as c:
        c.heartbeat()
        c.wait_type("ATTITUDE_QUATERNION", 2.0)
        window = 1.5
        got = c.collect(window)
        by: dict[str, list[Any]] = {}
        for _, m in got:
            by.setdefault(m.get_type(), []).append(m)
        att, imu = by["ATTITUDE_QUATERNION"], by["HIGHRES_IMU"]
        # In vehicle time (the stamps) and on the wall clock, within 10 %.
        assert rate_hz(att, "time_boot_ms", 1e-3) == pytest.approx(250.0, rel=0.10)
        assert rate_hz(imu, "time_usec", 1e-6) == pytest.approx(250.0, rel=0.10)
        assert len(att) / window == pytest.approx(250.0, rel=0.10)
        assert len(imu) / window == pytest.approx(250.0, rel=0.10)
        assert all(m.fields_updated & 56 == 56 for m in imu)
        assert len(by["ATTITUDE"]) / window == pytest.approx(50.0, rel=0.15)
        assert 1 <= len(by["HEARTBEAT"]) <= 2
        hb = by["HEARTBEAT"][0]
        assert (hb.type, hb.get_srcSystem(), hb.get_srcComponent()) == (
            mavlink.MAV_TYPE_QUADROTOR, 1, 1,
        )  # fmt: skip

        for mid, us in ((31, 10_000), (105, 20_000), (30, -1)):
            c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, us)
            ack = c.wait_type("COMMAND_ACK", 2.0)
            assert (ack.command, ack.result) == (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, ACCEPTED)
        c.collect(0.1)  # drain what was in flight
        got = c.collect(window)
        att = [m for _, m in got if m.get_type() == "ATTITUDE_QUATERNION"]
        imu = [m for _, m in got if m.get_type() == "HIGHRES_IMU"]
        assert rate_hz(att, "time_boot_ms", 1e-3) == pytest.approx(100.0, rel=0.10)
        assert rate_hz(imu, "time_usec", 1e-6) == pytest.approx(50.0, rel=0.10)
        assert len(att) / window == pytest.approx(100.0, rel=0.10)
        assert len(imu) / window == pytest.approx(50.0, rel=0.10)
        assert not [m for _, m in got if m.get_type() == "ATTITUDE"]
        heartbeats = [t for t, m in got if m.get_type() == "HEARTBEAT"]
        assert 1 <= len(heartbeats) <= 2

        # 0 restores the default; GET_MESSAGE_INTERVAL reports it.
        c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 31, 0)
        c.wait_type("COMMAND_ACK", 2.0)
        c.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 31)
        mi = c.wait_type("MESSAGE_INTERVAL", 2.0)
        assert (mi.message_id, mi.interval_us) == (31, 4000)


@pytest.mark.timeout(30)
def test_commands_arm_request_message_timesync_and_unsupported():
    with SitlProcess(["--config", RIG]) as sitl, MavClient(sitl.address) as c:
        c.heartbeat()
        hb = c.wait_type("HEARTBEAT", 3.0)
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        ack = c.wait_type("COMMAND_ACK", 2.0)
        assert (ack.command, ack.result) == (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, ACCEPTED)
        assert (ack.target_system, ack.target_component) == (255, 190)
        assert c.wait_type("STATUSTEXT", 2.0).text == "armed"
        hb = c.wait_type("HEARTBEAT", 3.0)
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED

        c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        ack = c.wait_type("COMMAND_ACK", 2.0)
        assert (ack.command, ack.result) == (mavlink.MAV_CMD_REQUEST_MESSAGE, ACCEPTED)
        av = c.wait_type("AUTOPILOT_VERSION", 2.0)
        assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_SYS_STATUS)
        assert c.wait_type("SYS_STATUS", 2.0).onboard_control_sensors_present & 1 == 0  # no gyro
        # The rig has no gyro: no HIGHRES_IMU stream to change or request.
        c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 4000)
        ack = c.wait_type("COMMAND_ACK", 2.0)
        assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
        c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 105)
        assert c.wait_type("COMMAND_ACK", 2.0).result == mavlink.MAV_RESULT_UNSUPPORTED
        c.command(31000)  # a command nobody implements
        assert c.wait_type("COMMAND_ACK", 2.0).result == mavlink.MAV_RESULT_UNSUPPORTED

        c.send(c.mav.timesync_encode(0, 123456789))
        ts = c.wait_type("TIMESYNC", 2.0)
        att = c.wait_type("ATTITUDE_QUATERNION", 2.0)
        assert ts.ts1 == 123456789
        assert 0 < ts.tc1 <= att.time_boot_ms * 1_000_000 + 50_000_000  # vehicle time, ns
        assert all(math.isnan(v) for v in (att.rollspeed, att.pitchspeed, att.yawspeed))

        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
        assert c.wait_type("COMMAND_ACK", 2.0).result == ACCEPTED
        assert c.wait_type("STATUSTEXT", 2.0).text == "disarmed"


@pytest.mark.timeout(30)
def test_offboard_loss_drops_the_torque_and_says_so(tmp_path):
    cfg = free_body_with(tmp_path, "[failsafe]\noffboard_loss_timeout_s = 0.3\n")
    with SitlProcess(["--config", cfg, "--armed"]) as sitl, MavClient(sitl.address) as c:
        c.heartbeat()
        c.controls(0, [0.5, -0.25, 0.1])
        act = c.wait_for(
            lambda m: m.get_type() == "ACTUATOR_CONTROL_TARGET" and m.controls[0] > 0.4, 2.0
        )
        assert act.controls[:3] == pytest.approx([0.5, -0.25, 0.1], abs=1e-6)
        st = c.wait_type("STATUSTEXT", 2.0)
        assert "offboard lost" in st.text and "torque zero" in st.text
        act = c.wait_type("ACTUATOR_CONTROL_TARGET", 1.0)
        assert act.controls[:3] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
        c.controls(0, [0.1, 0.0, 0.0])
        assert c.wait_type("STATUSTEXT", 2.0).text == "offboard regained"
    assert any("offboard lost" in ln for ln in sitl.lines)
    assert "offboard_losses=1" in sitl.lines[-1]


# ---- bad input --------------------------------------------------------------------------------


@pytest.mark.timeout(30)
def test_bad_input_is_counted_and_never_applied(tmp_path):
    cfg = free_body_with(tmp_path, "[failsafe]\noffboard_loss_timeout_s = 30.0\n")
    log = tmp_path / "log.csv"
    args = ["--config", cfg, "--armed", "--log", str(log)]
    with SitlProcess(args) as sitl, MavClient(sitl.address) as c:
        c.heartbeat()
        good = [0.25, -0.5, 0.125]
        c.controls(0, good)
        c.wait_for(lambda m: m.get_type() == "ACTUATOR_CONTROL_TARGET" and m.controls[0] > 0.2, 2)

        rng = np.random.default_rng(11)
        for _ in range(30):
            c.send_raw(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
        pkt = c.pack(c.mav.set_actuator_control_target_encode(0, 0, 1, 1, [0.9] * 8))
        c.send_raw(pkt[:-5])  # truncated
        bad_crc = bytearray(pkt)
        bad_crc[12] ^= 0xFF
        c.send_raw(bytes(bad_crc))  # corrupted
        c.send_raw(b"\xfd")  # a lone start byte
        c.controls(0, [math.nan, 0.0, 0.0])
        c.controls(0, [0.0, 1.5, 0.0])
        c.controls(0, [0.0, 0.0, -math.inf])
        c.controls(0, [0.9, 0.9, 0.9], target_system=7)
        c.controls(0, [0.9, 0.9, 0.9], group=1)
        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, target_system=9)  # not for us

        c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_SYS_STATUS)
        ss = c.wait_type("SYS_STATUS", 3.0)
        assert ss.errors_comm >= 4  # truncated + corrupted + lone byte + random garbage
        assert ss.errors_count1 == 3  # NaN, 1.5, -inf
        assert ss.errors_count2 == 2  # target system 7, 9
        # Still alive, still armed, still applying the good command and nothing else.
        hb = c.wait_type("HEARTBEAT", 3.0)
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        acts = [m for _, m in c.collect(0.3) if m.get_type() == "ACTUATOR_CONTROL_TARGET"]
        assert acts and all(m.controls[:3] == pytest.approx(good, abs=1e-6) for m in acts)
        rc = sitl.terminate()
    assert rc == 0
    summary = sitl.lines[-1]
    assert "rejected_controls=3" in summary and "wrong_target=2" in summary
    assert "unsupported_group=1" in summary and "commands_applied=1" in summary
    # SIGTERM flushed the whole log: one row per step, and the torque never left `good`.
    header, data = read_log(log)
    assert header == list(LOG_COLUMNS)
    assert np.allclose(np.diff(data[:, 0]), 0.001)
    tau = data[:, LOG_COLUMNS.index("tau_x_nm") : LOG_COLUMNS.index("tau_z_nm") + 1]
    lim = np.array([2.0, 2.0, 2.0])
    assert set(map(tuple, np.round(tau / lim, 9))) <= {(0.0, 0.0, 0.0), tuple(good)}
    assert data[-1, 0] > 0.5


# ---- signing ----------------------------------------------------------------------------------


@pytest.mark.timeout(30)
def test_signing_signs_outgoing_and_rejects_unsigned(tmp_path):
    keyfile = tmp_path / "key.txt"
    keyfile.write_text("  correct horse battery staple \n")
    key = hashlib.sha256(b"correct horse battery staple").digest()
    with (
        SitlProcess(["--config", RIG, "--signing-key", str(keyfile)]) as sitl,
        MavClient(sitl.address, signing_key=key) as signed,
    ):
        signed.heartbeat()
        m = signed.wait_type("ATTITUDE_QUATERNION", 2.0)  # parses only if signed with key
        assert m._signed
        with (
            MavClient(sitl.address) as plain,
            MavClient(sitl.address, signing_key=hashlib.sha256(b"wrong").digest()) as wrong,
        ):
            plain.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            wrong.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            # ACKs go to every peer: the signed client would see one had either been taken.
            assert not [m for _, m in signed.collect(0.5) if m.get_type() == "COMMAND_ACK"]
        signed.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_SYS_STATUS)
        ss = signed.wait_type("SYS_STATUS", 2.0)
        assert ss.errors_count3 == 2
        hb = signed.wait_type("HEARTBEAT", 2.0)
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        signed.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        assert signed.wait_type("COMMAND_ACK", 2.0).result == ACCEPTED
    assert "unsigned_rejected=2" in sitl.lines[-1]


@pytest.mark.timeout(30)
def test_lockstep_resends_are_freshly_signed_so_a_signing_peer_accepts_them(tmp_path):
    # A resend of the awaited sample must not be a replay: a signing receiver rejects a repeated
    # signature timestamp, and a lockstep loop that missed the first copy would wait for ever.
    keyfile = tmp_path / "key.txt"
    keyfile.write_text("lockstep key")
    key = hashlib.sha256(b"lockstep key").digest()
    with (
        SitlProcess(
            ["--config", RIG, "--lockstep", "--armed", "--signing-key", str(keyfile)]
        ) as sitl,
        MavClient(sitl.address, signing_key=key) as peer,
    ):
        peer.heartbeat()
        first = peer.wait_type("ATTITUDE_QUATERNION", 2.0)
        # Ignore it (as if lost): the vehicle resends it every 0.2 s.
        again = peer.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION", 1.0)
        assert again.time_boot_ms == first.time_boot_ms and again._signed
        assert again.get_seq() != first.get_seq()
        peer.controls(again.time_boot_ms * 1000, [0.0, 0.0, 0.0])
        nxt = peer.wait_for(
            lambda m: (
                m.get_type() == "ATTITUDE_QUATERNION" and m.time_boot_ms != first.time_boot_ms
            ),
            2.0,
        )
        assert nxt.time_boot_ms == first.time_boot_ms + 4


# ---- peers, --out, initial attitude, CLI errors ----------------------------------------------


@pytest.mark.timeout(30)
def test_every_peer_and_each_out_address_get_the_streams():
    listener = MavClient(("127.0.0.1", 9))  # never sends: reached only through --out
    try:
        args = ["--config", FREE, "--out", f"127.0.0.1:{listener.port}",
                "--initial-euler-deg", "10,-20,30"]  # fmt: skip
        with SitlProcess(args) as sitl, MavClient(sitl.address) as a, MavClient(sitl.address) as b:
            m = listener.wait_type("ATTITUDE_QUATERNION", 3.0)
            q0 = quat.from_euler(math.radians(10), math.radians(-20), math.radians(30))
            assert quat.angle_between((m.q1, m.q2, m.q3, m.q4), q0) < 0.01  # noise 0.5 mrad
            a.heartbeat()
            b.heartbeat()
            assert a.wait_type("ATTITUDE_QUATERNION", 2.0).get_srcSystem() == 1
            assert b.wait_type("HIGHRES_IMU", 2.0).get_srcComponent() == 1
    finally:
        listener.close()


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "qst_mav", "sitl", *args],
        capture_output=True, text=True, timeout=20, cwd=REPO_ROOT,
    )  # fmt: skip


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--config", "/nonexistent.toml"], "cannot read"),
        (["--config", FREE, "--listen", "nope"], "--listen nope"),
        (["--config", FREE, "--listen", "127.0.0.1:99999"], "out of range"),
        (["--config", FREE, "--initial-euler-deg", "1,2"], "--initial-euler-deg"),
        (["--config", FREE, "--initial-attitude", "0,0,0,0"], "zero norm"),
        (["--config", FREE, "--initial-attitude", "1,0,0,0", "--initial-euler-deg", "0,0,0"],
         "not allowed with"),
        (["--config", FREE, "--signing-key", "/nonexistent.key"], "--signing-key"),
        (["--config", FREE, "--duration", "-1"], "--duration"),
    ],
)  # fmt: skip
def test_bad_arguments_exit_2_with_a_message(args, needle):
    r = run_cli(*args)
    assert r.returncode == 2
    assert needle in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.timeout(30)
def test_duration_ends_the_run_with_a_summary():
    with SitlProcess(["--config", RIG, "--duration", "0.3"]) as sitl:
        assert sitl.wait(10.0) == 0
    assert sitl.lines[-1].startswith("summary: t=0.300s steps=300")
