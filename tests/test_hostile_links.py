"""Hostile links (issue 15): one packet must not crash, blind, hijack or replay anything.

Each numbered defect of the issue is reproduced here through real sockets (UDP on 127.0.0.1,
the bridge over a pseudo-terminal), and the closed loop is flown while a second peer attacks.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink
from support import CONFIGS

from qst_mav import config, quat
from qst_mav.daemon import Daemon, DaemonOptions, build
from qst_mav.link import AttitudeTarget
from qst_mav.link.pymavlink_link import PymavlinkLink
from qst_mav.samples import AttitudeSample
from qst_mav.signing import open_signing, timestamp_now
from qst_mav.sitl.process import SitlProcess
from qst_mav.testing.mavclient import MavClient

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[1]
RIG = str(REPO / "configs" / "quanser_3dof.toml")
TUNED = REPO / "configs" / "quanser_3dof_tuned.toml"
DENIED = mavlink.MAV_RESULT_DENIED
NAN, INF = math.nan, math.inf
# A MAVLink 2 header claiming 255 payload bytes: without per-datagram framing it swallows the
# next datagrams.
FALSE_HEADER = bytes.fromhex("FDFF0000000901000000")

# (command, param1, param2): each once ended `qst-mav sitl` or the bridge with a traceback, or
# was half-applied (issue 15, item 1).
HOSTILE_COMMANDS = [
    (511, NAN, 4000.0),
    (511, INF, 4000.0),
    (511, 31.0, NAN),
    (511, 31.0, INF),
    (511, 31.0, -0.5),
    (511, 31.0, -2.0),
    (511, 31.5, 4000.0),
    (510, NAN, 0.0),
    (510, -1.0, 0.0),
    (510, 70000.0, 0.0),
    (512, NAN, 0.0),
    (512, INF, 0.0),
    (176, 1.0, NAN),
    (176, 1.0, -1.0),
    (176, 1.0, 5e9),
    (400, NAN, 0.0),
    (400, 0.7, 0.0),
]


def _key(tmp_path: Path) -> tuple[Path, bytes]:
    p = tmp_path / "key.txt"
    p.write_text("hostile links\n")
    return p, hashlib.sha256(b"hostile links").digest()


def _acks(client: MavClient, cmd: int, timeout_s: float) -> list[Any]:
    return [
        m
        for _, m in client.collect(timeout_s)
        if m.get_type() == "COMMAND_ACK" and m.command == cmd
    ]


def _armed(client: MavClient) -> bool:
    hb = client.wait_type("HEARTBEAT", 3.0)
    return bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


# ---- 1: one COMMAND_LONG must not end the SITL or the bridge ----------------------------------


def test_hostile_command_parameters_are_denied_and_the_sitl_goes_on():
    with SitlProcess(["--config", RIG]) as sitl, MavClient(sitl.address) as c:
        c.heartbeat()
        c.wait_type("ATTITUDE_QUATERNION", 2.0)
        for cmd, p1, p2 in HOSTILE_COMMANDS:
            c.command(cmd, p1, p2)
            ack = c.wait_for(lambda m, k=cmd: m.get_type() == "COMMAND_ACK" and m.command == k, 2.0)
            assert ack.result == DENIED, (cmd, p1, p2)
            assert sitl.poll() is None, f"the SITL died on {(cmd, p1, p2)}: {sitl.stderr_text()}"
        assert not _armed(c)  # ARM with NaN or 0.7 did nothing
        # still streaming at the rate it had
        c.collect(0.1)
        n = sum(1 for _, m in c.collect(0.5) if m.get_type() == "ATTITUDE_QUATERNION")
        assert n > 50
    assert "Traceback" not in sitl.stderr_text()
    assert f"denied_commands={len(HOSTILE_COMMANDS)}" in sitl.lines[-1]


@pytest.mark.timeout(60)
def test_hostile_command_parameters_are_denied_by_the_bridge():
    from test_bridge_pty import Companion

    from qst_mav.testing.bridge_pty import SimBridgePty

    with SimBridgePty(str(CONFIGS / "quanser_3dof.toml"), 921600) as bridge:
        comp = Companion(bridge)
        try:
            comp.heartbeat()
            assert comp.command(400, 1.0).result == 0  # armed
            for cmd, p1, p2 in HOSTILE_COMMANDS:
                ack = comp.command(cmd, p1, p2)
                assert ack.result in (DENIED, mavlink.MAV_RESULT_UNSUPPORTED), (cmd, p1, p2)
                if cmd in (511, 512, 400):
                    assert ack.result == DENIED, (cmd, p1, p2)
            # the stream goes on (a negative interval did not stop it) and ARM NaN did not
            # disarm: commands still drive the motors
            samples = comp.collect(0.5, lambda m: (0.0, 0.1, 0.0))
            assert len(samples) > 50
            hb = comp.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
            assert hb is not None and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        finally:
            comp.close()
    assert "Traceback" not in bridge.bridge_stderr()


# ---- 2: one false header must not blind the daemon ------------------------------------------


def _listening_link(**kw: Any) -> tuple[PymavlinkLink, tuple[str, int]]:
    link = PymavlinkLink("udpin:127.0.0.1:0", **kw)
    link.target_system, link.target_component = 1, 1
    return link, ("127.0.0.1", int(link.conn.port.getsockname()[1]))


def _attitude(c: MavClient, t_ms: int) -> bytes:
    return c.pack(c.mav.attitude_quaternion_encode(t_ms, 1.0, 0.0, 0.0, 0.0, 0, 0, 0))


def _samples(link: PymavlinkLink, want: int, timeout_s: float = 1.0) -> list[AttitudeSample]:
    out: list[AttitudeSample] = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and len(out) < want:
        out += [e for _, e in link.poll(0.05) if isinstance(e, AttitudeSample)]
    return out


@pytest.mark.parametrize("signed", [False, True])
def test_a_false_length_from_another_peer_does_not_swallow_the_vehicles_samples(tmp_path, signed):
    keyfile, key = _key(tmp_path)
    kw = {"signing_key": open_signing(keyfile, "daemon")} if signed else {}
    link, addr = _listening_link(**kw)
    with (
        MavClient(
            addr, source_system=1, source_component=1, signing_key=key if signed else None
        ) as vehicle,
        MavClient(addr) as junk,
    ):
        vehicle.send_raw(_attitude(vehicle, 1000))
        junk.send_raw(FALSE_HEADER)
        for k in range(1, 6):
            vehicle.send_raw(_attitude(vehicle, 1000 + 4 * k))
        got = _samples(link, 6)
        assert [s.t_s for s in got] == pytest.approx([1.0 + 0.004 * k for k in range(6)])
        assert link.stats().truncated == 1
    link.close()


# ---- 3: signing stops replays, across peers and restarts ------------------------------------


def test_a_signed_command_replayed_from_a_new_port_is_rejected(tmp_path):
    keyfile, key = _key(tmp_path)
    with (
        SitlProcess(["--config", RIG, "--signing-key", str(keyfile)]) as sitl,
        MavClient(sitl.address, signing_key=key) as gcs,
    ):
        gcs.heartbeat()
        gcs.wait_type("ATTITUDE_QUATERNION", 2.0)
        arm = gcs.pack(gcs.mav.command_long_encode(1, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, 0))
        gcs.send_raw(arm)
        assert _acks(gcs, 400, 0.5)[0].result == 0
        gcs.command(400, 0.0)  # disarm, freshly signed
        assert _acks(gcs, 400, 0.5)[0].result == 0 and not _armed(gcs)
        with MavClient(sitl.address) as attacker:  # the captured ARM, from a new port
            attacker.send_raw(arm)
            assert _acks(gcs, 400, 0.5) == []
        assert not _armed(gcs)
    assert "unsigned_rejected=1" in sitl.lines[-1]


def test_a_signed_command_replayed_to_a_restarted_sitl_is_rejected(tmp_path):
    keyfile, key = _key(tmp_path)
    with (
        SitlProcess(["--config", RIG, "--signing-key", str(keyfile)]) as sitl,
        MavClient(sitl.address, signing_key=key) as gcs,
    ):
        gcs.heartbeat()
        arm = gcs.pack(gcs.mav.command_long_encode(1, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, 0))
        gcs.send_raw(arm)
        assert _acks(gcs, 400, 0.5)[0].result == 0
    assert (tmp_path / "key.txt.sitl-streams.json").exists()
    with (
        SitlProcess(["--config", RIG, "--signing-key", str(keyfile)]) as sitl2,
        MavClient(sitl2.address, signing_key=key) as watcher,
        MavClient(sitl2.address) as attacker,
    ):
        watcher.heartbeat()
        watcher.wait_type("ATTITUDE_QUATERNION", 2.0)
        attacker.send_raw(arm)  # seconds old: only the stored stream timestamp stops it
        assert _acks(watcher, 400, 0.5) == []
        assert not _armed(watcher)


def test_a_signed_session_replayed_to_a_restarted_daemon_is_rejected(tmp_path):
    keyfile, key = _key(tmp_path)
    link, addr = _listening_link(signing_key=open_signing(keyfile, "daemon"))
    with MavClient(addr, source_system=1, source_component=1, signing_key=key) as vehicle:
        session = [_attitude(vehicle, 1000 + 4 * k) for k in range(20)]
        for d in session:
            vehicle.send_raw(d)
        assert len(_samples(link, 20)) == 20
        link.close()  # the stream timestamps are saved next to the key
        link2, addr2 = _listening_link(signing_key=open_signing(keyfile, "daemon"))
        with MavClient(addr2) as attacker:
            for d in session:
                attacker.send_raw(d)
            assert _samples(link2, 1, 0.5) == []
            assert link2.stats().replayed == 20
        vehicle.target = addr2
        vehicle.send_raw(_attitude(vehicle, 2000))  # the genuine vehicle goes on
        assert [s.t_s for s in _samples(link2, 1)] == [2.0]
        link2.close()


# ---- 4: one forged packet must not lock the signed daemon out -------------------------------


def _forged(t_ms: int, timestamp: int = (1 << 48) - 1, link_id: int = 0) -> bytes:
    """ATTITUDE_QUATERNION from 1/1 on the vehicle's signing stream (the SITL signs on link 0,
    MavClient on link 1), signed with a wrong key and, by default, the largest timestamp."""
    m = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    m.signing.link_id = link_id
    m.signing.secret_key = hashlib.sha256(b"not the key").digest()
    m.signing.sign_outgoing = True
    m.signing.timestamp = timestamp
    return bytes(m.attitude_quaternion_encode(t_ms, 1.0, 0, 0, 0, 0, 0, 0).pack(m))


def test_a_forged_packet_stamped_far_ahead_does_not_lock_out_the_vehicle(tmp_path):
    keyfile, key = _key(tmp_path)
    link, addr = _listening_link(signing_key=open_signing(keyfile, "daemon"))
    with (
        MavClient(addr, source_system=1, source_component=1, signing_key=key) as vehicle,
        MavClient(addr) as attacker,
    ):
        vehicle.send_raw(_attitude(vehicle, 1000))
        assert len(_samples(link, 1)) == 1
        attacker.send_raw(_forged(1004, link_id=1))
        for k in range(2, 12):
            vehicle.send_raw(_attitude(vehicle, 1000 + 4 * k))
        assert len(_samples(link, 10)) == 10
        assert link.stats().rejected_unsigned == 1
    link.close()


# ---- 5: nobody else redirects the daemon ----------------------------------------------------


def test_attitude_targets_count_only_from_a_ground_station_addressed_to_us():
    link, addr = _listening_link(source_system=1, source_component=191)
    q = [math.cos(0.26), math.sin(0.26), 0.0, 0.0]  # a 30 deg roll
    with (
        MavClient(addr, source_system=99, source_component=1) as stranger,
        MavClient(addr, source_system=255, source_component=190) as gcs,
    ):
        stranger.send(stranger.mav.set_attitude_target_encode(0, 42, 0, 7, q, 0, 0, 0, 0))
        stranger.send(stranger.mav.set_attitude_target_encode(0, 1, 191, 7, q, 0, 0, 0, 0))
        gcs.send(gcs.mav.set_attitude_target_encode(0, 42, 0, 7, q, 0, 0, 0, 0))
        gcs.send(gcs.mav.set_attitude_target_encode(0, 1, 191, 7, q, 0, 0, 0, 0))
        evs: list[Any] = []
        end = time.monotonic() + 1.0
        while time.monotonic() < end and not evs:
            evs = [e for _, e in link.poll(0.05) if isinstance(e, AttitudeTarget)]
        time.sleep(0.1)
        evs += [e for _, e in link.poll(0.05) if isinstance(e, AttitudeTarget)]
    assert len(evs) == 1
    assert link.stats().wrong_target == 3
    link.close()


def _bound_port(link: Any) -> tuple[str, int]:
    """Where a udpout link receives: its socket has a port once it has sent something."""
    link.send_heartbeat(1)
    port = int(link.conn.port.getsockname()[1])
    assert port > 0
    return ("127.0.0.1", port)


@contextlib.contextmanager
def _spam(addr: tuple[str, int], frames: Callable[[], bytes], hz: float) -> Iterator[list[int]]:
    """A second peer sending ``frames()`` to ``addr`` at ``hz`` while the block runs; yields
    a one-element list counting what was sent."""
    stop = threading.Event()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = [0]

    def run() -> None:
        while not stop.wait(1.0 / hz):
            sock.sendto(frames(), addr)
            sent[0] += 1

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        yield sent
    finally:
        stop.set()
        th.join(2.0)
        sock.close()


def test_a_heartbeat_from_another_system_does_not_become_the_vehicle():
    impostor = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    hb = bytes(impostor.heartbeat_encode(2, 12, 0, 0, 4).pack(impostor))
    with SitlProcess(["--config", RIG]) as sitl:
        link = PymavlinkLink(sitl.connection_string)
        with _spam(_bound_port(link), lambda: hb, 50.0) as sent:
            time.sleep(0.1)  # the impostor's HEARTBEATs arrive first
            chosen = link.wait_vehicle(5.0)
        assert sent[0] > 3
        assert (chosen.system, chosen.component) == (1, 1)
        assert any("several vehicles" in w and "7/1" in w for w in link.handshake_warnings)
        link.close()


# ---- closed loop under attack ---------------------------------------------------------------


def _truth_error_deg(log: Path, last_s: float) -> float:
    """Largest ground-truth attitude error (to level) over the log's last ``last_s``."""
    with open(log, newline="") as f:
        rows = list(csv.DictReader(f))
    t_end = float(rows[-1]["t_s"])
    worst = 0.0
    for r in rows:
        if float(r["t_s"]) >= t_end - last_s:
            q = (float(r["q_w"]), float(r["q_x"]), float(r["q_y"]), float(r["q_z"]))
            worst = max(worst, math.degrees(quat.angle_between(q, quat.IDENTITY)))
    return worst


def _fly_under_attack(
    tmp_path: Path, frames: Callable[[], bytes], signing: bool
) -> tuple[dict[str, Any], float]:
    keyfile, _ = _key(tmp_path)
    truth = tmp_path / "truth.csv"
    args = ["--config", str(TUNED), "--armed", "--log", str(truth)]
    if signing:
        args += ["--signing-key", str(keyfile)]
    cfg = config.load(TUNED)
    with SitlProcess(args) as sitl:
        link, pipeline = build(
            cfg,
            connect=sitl.connection_string,
            backend="pymavlink",
            reference_spec="hold",
            signing_key_path=str(keyfile) if signing else None,
            log_dir=None,
        )
        d = Daemon(cfg, link, pipeline, DaemonOptions(duration_s=5.0, wall_timeout_s=30.0))
        with _spam(_bound_port(link), frames, 40.0) as sent:
            summary = d.run()
    assert sent[0] > 150  # 40 per second for about 5 s
    return summary, _truth_error_deg(truth, 2.0)


def test_the_daemon_holds_the_sitl_while_a_peer_sends_junk(tmp_path):
    import random

    rng = random.Random(15)

    def junk() -> bytes:
        if rng.random() < 0.5:
            return FALSE_HEADER
        return b"\xfd" + bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 60)))

    summary, err = _fly_under_attack(tmp_path, junk, signing=False)
    # (each false header once cost a stale event: about 200 here; a loaded machine can still
    # trip the 16 ms stale timeout now and then, which is the timeout's business, not junk's)
    assert summary["stale_events"] <= 2
    assert err < 1.0


def test_the_signed_daemon_holds_the_sitl_under_forged_and_replayed_packets(tmp_path):
    keyfile, key = _key(tmp_path)
    # genuine signed packets of the vehicle's stream, captured by a peer of the SITL, replayed
    captured: list[bytes] = []
    with (
        SitlProcess(["--config", RIG, "--signing-key", str(keyfile)]) as sitl,
        MavClient(sitl.address, signing_key=key) as tap,
    ):
        tap.heartbeat()
        tap.sock.settimeout(0.1)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            with contextlib.suppress(TimeoutError):
                captured.append(tap.sock.recvfrom(65535)[0])
    assert captured
    k = [0]

    def hostile() -> bytes:
        k[0] += 1
        if k[0] % 2:
            return _forged(k[0], timestamp=timestamp_now() + (k[0] << 20))
        return captured[k[0] % len(captured)]

    summary, err = _fly_under_attack(tmp_path, hostile, signing=True)
    assert summary["stale_events"] <= 2
    assert err < 1.0


def test_the_sitl_zeroes_the_torque_a_tenth_of_a_second_after_the_commander_goes(tmp_path):
    truth = tmp_path / "truth.csv"
    with (
        SitlProcess(["--config", RIG, "--armed", "--log", str(truth)]) as sitl,
        MavClient(sitl.address) as c,
    ):
        c.heartbeat()
        m = c.wait_type("ATTITUDE_QUATERNION", 2.0)
        c.controls(m.time_boot_ms * 1000, (1.0, 1.0, 1.0))  # one saturated command, then silence
        st = c.wait_for(lambda x: x.get_type() == "STATUSTEXT" and "offboard lost" in x.text, 2.0)
        assert "0.1s" in st.text
    with open(truth, newline="") as f:
        rows = [r for r in csv.DictReader(f)]
    driven = [float(r["t_s"]) for r in rows if float(r["tau_x_nm"]) != 0.0]
    assert driven, "the command was never applied"
    # driven for the offboard timeout (plus the motor lag's decay), not the old 0.5 s
    assert driven[-1] - driven[0] < 0.25


def test_own_signed_frames_reflected_back_are_rejected(tmp_path):
    keyfile, _ = _key(tmp_path)
    link, addr = _listening_link(signing_key=open_signing(keyfile, "daemon"))
    # what the daemon signs (its own heartbeat as 1/191 on link 0), sent back to it
    own = link.mav.heartbeat_encode(18, 8, 0, 0, 4).pack(link.mav)
    with MavClient(addr) as mirror:
        mirror.send_raw(bytes(own))
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline and not link.stats().rejected_unsigned:
            link.poll(0.05)
    assert link.signing is not None and link.signing.counters.reflected == 1
    assert link.stats().rejected_unsigned == 1
    link.close()
