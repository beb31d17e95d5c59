"""The pymavlink link against a small scripted vehicle on 127.0.0.1 (real UDP)."""

from __future__ import annotations

import hashlib
import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink
from support import poll_until

from qst_mav.link import (
    MAV_STATE_ACTIVE,
    AttitudeTarget,
    LinkError,
    TimesyncReply,
    VehicleHeartbeat,
    open_link,
)
from qst_mav.link.pymavlink_link import PymavlinkLink
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.signing import load_key, timestamp_now

pytestmark = pytest.mark.timeout(30)


class FakeVehicle:
    """System 1 component 1: a heartbeat every 0.1 s to whoever wrote to it, COMMAND_ACKs with
    a scripted result (None = silent), and a record of what it received."""

    def __init__(
        self,
        ack: Callable[[Any], int | None] = lambda m: 0,
        key: bytes | None = None,
        sign: bool = False,
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.peer: tuple[str, int] | None = None
        self.ack = ack
        self.received: list[Any] = []
        self.rejected = 0
        self.out = mavlink.MAVLink(self, srcSystem=1, srcComponent=1)
        self.parser = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser.robust_parsing = True
        if key is not None:
            self.parser.signing.secret_key = key
            self.parser.signing.allow_unsigned_callback = lambda m, i: False
            if sign:
                self.out.signing.secret_key = key
                self.out.signing.sign_outgoing = True
                self.out.signing.timestamp = timestamp_now()
        self.lock = threading.Lock()
        self.stop = False
        self.armed = False
        self.thread = threading.Thread(target=self._run, daemon=True)

    def write(self, buf: bytes) -> None:
        if self.peer is not None:
            self.sock.sendto(buf, self.peer)

    def send(self, msg: Any) -> None:
        with self.lock:
            self.out.send(msg)

    def _run(self) -> None:
        next_hb = 0.0
        while not self.stop:
            now = time.monotonic()
            if now >= next_hb and self.peer is not None:
                self.send(self.out.heartbeat_encode(2, 12, 128 if self.armed else 0, 0, 4))
                next_hb = now + 0.1
            try:
                data, addr = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            self.peer = addr
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    self.rejected += 1
                    continue
                self.received.append(m)
                if m.get_type() == "COMMAND_LONG":
                    r = self.ack(m)
                    if r is not None:
                        self.send(self.out.command_ack_encode(m.command, r, 0, 0, 0, 0))
                elif m.get_type() == "TIMESYNC" and m.tc1 == 0:
                    self.send(self.out.timesync_encode(123_456_789_000, m.ts1))

    def of_type(self, name: str) -> list[Any]:
        return [m for m in list(self.received) if m.get_type() == name]

    def __enter__(self) -> FakeVehicle:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop = True
        self.thread.join(2.0)
        self.sock.close()


def _link(port: int, **kw: Any) -> PymavlinkLink:
    return PymavlinkLink(f"udpout:127.0.0.1:{port}", **kw)


def _collect(link: PymavlinkLink, want: Callable[[list[Any]], bool], timeout_s: float = 2.0):
    out: list[Any] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not want(out):
        out += [ev for _, ev in link.poll(0.05)]
    return out


def test_no_vehicle_is_a_clear_error():
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    link = _link(silent.getsockname()[1])
    t0 = time.monotonic()
    with pytest.raises(
        LinkError, match=r"no HEARTBEAT from a vehicle on 'udpout:127\.0\.0\.1:\d+' within 0\.3 s"
    ):
        link.wait_vehicle(0.3)
    assert time.monotonic() - t0 < 1.0
    link.close()
    silent.close()


def test_bad_connection_string_is_a_clear_error():
    with pytest.raises(LinkError, match="cannot open 'udpout:nowhere'"):
        PymavlinkLink("udpout:nowhere")
    with pytest.raises(LinkError, match="unknown backend"):
        open_link(
            "carrier-pigeon", "x", baud=1, source_system=1, source_component=1, target_system=0
        )


def test_handshake_picks_the_autopilot_and_streams_are_requested():
    with FakeVehicle() as v:
        link = _link(v.port)
        hb = link.wait_vehicle(3.0)
        assert (hb.system, hb.component, link.target_system, link.target_component) == (1, 1, 1, 1)
        assert link.request_streams(250.0, 500.0) == []
        reqs = v.of_type("COMMAND_LONG")
        assert [(int(m.param1), m.param2) for m in reqs] == [(31, 4000.0), (105, 2000.0)]
        assert all(m.target_system == 1 and m.target_component == 1 for m in reqs)
        # our own heartbeat while waiting: an onboard controller, component 191, not healthy
        ours = v.of_type("HEARTBEAT")[0]
        assert (ours.type, ours.autopilot, ours.get_srcComponent()) == (18, 8, 191)
        assert ours.system_status == 1  # MAV_STATE_BOOT
        link.send_heartbeat(MAV_STATE_ACTIVE)
        poll_until(
            lambda: v.of_type("HEARTBEAT")[-1].system_status == MAV_STATE_ACTIVE,
            5.0,
            what="an ACTIVE heartbeat",
        )
        link.close()


def test_imu_rate_zero_is_not_requested():
    with FakeVehicle() as v:
        link = _link(v.port)
        link.wait_vehicle(3.0)
        assert link.request_streams(250.0, 0.0) == []
        assert [int(m.param1) for m in v.of_type("COMMAND_LONG")] == [31]
        link.close()


def test_refused_stream_request_is_a_clear_warning():
    with FakeVehicle(ack=lambda m: 3) as v:  # MAV_RESULT_UNSUPPORTED
        link = _link(v.port)
        link.wait_vehicle(3.0)
        (w,) = link.request_streams(250.0, 0.0)
        assert "refused SET_MESSAGE_INTERVAL ATTITUDE_QUATERNION at 250 Hz" in w
        assert "MAV_RESULT_UNSUPPORTED" in w
        link.close()


def test_silent_vehicle_gets_three_tries_then_a_warning():
    with FakeVehicle(ack=lambda m: None) as v:
        link = _link(v.port)
        link.wait_vehicle(3.0)
        (w,) = link.request_streams(250.0, 0.0)
        assert "no COMMAND_ACK" in w and "after 3 tries" in w
        assert [m.confirmation for m in v.of_type("COMMAND_LONG")] == [0, 1, 2]
        link.close()


def test_arm_command():
    with FakeVehicle(ack=lambda m: 0 if m.command == 400 else 3) as v:
        link = _link(v.port)
        link.wait_vehicle(3.0)
        assert link.arm(1.0)
        (cmd,) = v.of_type("COMMAND_LONG")
        assert cmd.command == 400 and cmd.param1 == 1.0
        link.close()


def test_samples_and_messages_become_typed_events():
    with FakeVehicle() as v:
        link = _link(v.port)
        link.wait_vehicle(3.0)
        v.send(v.out.attitude_quaternion_encode(1234, 0.9, 0.1, 0.2, 0.3, 0, 0, 0))
        v.send(
            v.out.highres_imu_encode(1_234_500, 0, 0, 0, 0.5, -0.5, 0.25, 0, 0, 0, 0, 0, 0, 0, 56)
        )
        v.send(
            v.out.highres_imu_encode(1_234_600, 0, 0, 0, 0.5, -0.5, 0.25, 0, 0, 0, 0, 0, 0, 0, 7)
        )
        q = [1.0, 0.0, 0.0, 0.0]
        gcs = mavlink.MAVLink(v, srcSystem=255, srcComponent=190)  # a ground station
        gcs.send(gcs.set_attitude_target_encode(0, 1, 191, 4 | 64, q, 0.1, 0.2, 0.3, 0.0))
        gcs.send(gcs.set_attitude_target_encode(0, 1, 191, 128, q, 0.1, 0.2, 0.3, 0.0))
        link.send_timesync(111)
        v.send(v.out.timesync_encode(0, 777))  # the vehicle asks for our clock
        evs = _collect(
            link,
            lambda o: (
                any(isinstance(e, TimesyncReply) for e in o)
                and any(isinstance(e, VehicleHeartbeat) for e in o)
            ),
        )
        atts = [e for e in evs if isinstance(e, AttitudeSample)]
        assert atts == [
            AttitudeSample(
                1.234,
                (pytest.approx(0.9), pytest.approx(0.1), pytest.approx(0.2), pytest.approx(0.3)),
            )
        ]
        gyros = [e for e in evs if isinstance(e, GyroSample)]
        assert len(gyros) == 1 and gyros[0].t_s == pytest.approx(1.2345)  # fields 7 = no gyro
        assert gyros[0].omega_rad_s == pytest.approx((0.5, -0.5, 0.25))
        (tgt,) = [e for e in evs if isinstance(e, AttitudeTarget)]  # attitude-ignored one dropped
        assert tgt.omega_rad_s == pytest.approx((0.1, 0.2, 0.0))
        (ts,) = [e for e in evs if isinstance(e, TimesyncReply)]
        assert (ts.tc1_ns, ts.ts1_ns) == (123_456_789_000, 111)
        assert any(isinstance(e, VehicleHeartbeat) for e in evs)
        answers = poll_until(
            lambda: [m for m in v.of_type("TIMESYNC") if m.tc1 != 0], 5.0, what="TIMESYNC answer"
        )
        assert [m.ts1 for m in answers] == [777]
        link.close()


def test_other_systems_samples_are_ignored():
    with FakeVehicle() as v:
        link = _link(v.port)
        link.wait_vehicle(3.0)
        other = mavlink.MAVLink(v, srcSystem=2, srcComponent=1)
        with v.lock:
            other.send(other.attitude_quaternion_encode(1, 1, 0, 0, 0, 0, 0, 0))
        v.send(v.out.attitude_quaternion_encode(2, 1, 0, 0, 0, 0, 0, 0))
        evs = _collect(link, lambda o: any(isinstance(e, AttitudeSample) for e in o))
        assert [e.t_s for e in evs if isinstance(e, AttitudeSample)] == [0.002]
        link.close()


def test_commands_and_debug_on_the_wire():
    with FakeVehicle() as v:
        link = _link(v.port)
        link.wait_vehicle(3.0)
        link.send_controls(4_000, (0.5, -0.25, 1.0))
        link.send_debug(4_000, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, 9.0), 5, 12.5)
        poll_until(lambda: len(v.of_type("NAMED_VALUE_FLOAT")) >= 2, 5.0, what="debug values")
        (c,) = v.of_type("SET_ACTUATOR_CONTROL_TARGET")
        assert (c.time_usec, c.group_mlx, c.target_system, c.target_component) == (4000, 0, 1, 1)
        assert list(c.controls) == [0.5, -0.25, 1.0, 0, 0, 0, 0, 0]
        dv = {m.name: (m.x, m.y, m.z) for m in v.of_type("DEBUG_VECT")}
        assert dv == {"st_s": (1, 2, 3), "st_int": (4, 5, 6), "st_z": (7, 8, 9)}
        nv = {m.name: m.value for m in v.of_type("NAMED_VALUE_FLOAT")}
        assert nv == {"st_sat": 5.0, "st_err_deg": 12.5}
        link.close()


def test_signing_accepts_signed_and_rejects_unsigned(tmp_path):
    keyfile = tmp_path / "key"
    keyfile.write_text("  correct horse battery staple \n")
    key = load_key(keyfile)
    assert key == hashlib.sha256(b"correct horse battery staple").digest()
    # An unsigned vehicle: nothing it says gets through, and it is counted.
    with FakeVehicle() as v:
        link = _link(v.port, signing_key=key)
        with pytest.raises(LinkError):
            link.wait_vehicle(0.5)
        assert link.stats().rejected_unsigned >= 3
        link.close()
    # A vehicle signing with the same key: accepted; what we send is signed with that key.
    with FakeVehicle(key=key, sign=True) as v:
        link = _link(v.port, signing_key=key)
        link.wait_vehicle(3.0)
        link.send_controls(1000, (0.1, 0.0, 0.0))
        poll_until(lambda: v.of_type("SET_ACTUATOR_CONTROL_TARGET"), 5.0, what="the command")
        assert v.rejected == 0 and len(v.of_type("SET_ACTUATOR_CONTROL_TARGET")) == 1
        assert link.stats().rejected_unsigned == 0
        link.close()
    # A vehicle with another key rejects us.
    with FakeVehicle(key=hashlib.sha256(b"other").digest(), sign=False) as v:
        link = _link(v.port, signing_key=key)
        link.send_heartbeat(MAV_STATE_ACTIVE)
        poll_until(lambda: v.rejected >= 1, 5.0, what="a rejected frame")
        assert v.of_type("HEARTBEAT") == []
        link.close()


def test_signing_key_file_errors(tmp_path):
    with pytest.raises(LinkError, match="cannot read"):
        load_key(tmp_path / "missing")
    (tmp_path / "empty").write_text(" \n")
    with pytest.raises(LinkError, match="empty"):
        load_key(tmp_path / "empty")


def test_tlog_holds_both_directions_and_mavlogdump_reads_it(tmp_path):
    tlog = tmp_path / "traffic.tlog"
    with FakeVehicle() as v:
        link = _link(v.port, tlog_path=tlog)
        link.wait_vehicle(3.0)
        for k in range(5):
            v.send(v.out.attitude_quaternion_encode(k, 1, 0, 0, 0, 0, 0, 0))
        _collect(link, lambda o: sum(isinstance(e, AttitudeSample) for e in o) >= 5)
        for k in range(3):
            link.send_controls(k * 1000, (0.0, 0.1 * k, 0.0))
        link.close()
    import importlib.util

    spec = importlib.util.find_spec("pymavlink.tools.mavlogdump")  # importing it runs argparse
    assert spec is not None and spec.origin is not None
    out = subprocess.run(
        [
            sys.executable,
            spec.origin,
            "--types",
            "ATTITUDE_QUATERNION,SET_ACTUATOR_CONTROL_TARGET",
            str(tlog),
        ],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert sum("ATTITUDE_QUATERNION" in ln for ln in lines) == 5
    assert sum("SET_ACTUATOR_CONTROL_TARGET" in ln for ln in lines) == 3
    # timestamps are wall-clock: mavlogdump prints today's date
    assert time.strftime("%Y-%m-%d") in lines[0]


def test_poll_wakes_on_the_wakeup_fd():
    import os

    with FakeVehicle() as v:
        link = _link(v.port)
        r, w = os.pipe()
        os.set_blocking(r, False)
        link.set_wakeup_fd(r)
        os.write(w, b"\x02")
        t0 = time.monotonic()
        assert link.poll(5.0) == []
        assert time.monotonic() - t0 < 0.5
        os.close(r)
        os.close(w)
        link.close()


def test_nan_in_samples_passes_through_to_the_gate():
    # The link does not judge samples; the pipeline's gate does (and counts them).
    with FakeVehicle() as v:
        link = _link(v.port)
        link.wait_vehicle(3.0)
        v.send(v.out.attitude_quaternion_encode(5, math.nan, 0, 0, 0, 0, 0, 0))
        evs = _collect(link, lambda o: any(isinstance(e, AttitudeSample) for e in o))
        (s,) = [e for e in evs if isinstance(e, AttitudeSample)]
        assert math.isnan(s.q[0])
        link.close()


def test_tlog_path_unwritable(tmp_path: Path):
    with pytest.raises(OSError):
        _link(9, tlog_path=tmp_path / "no" / "such" / "dir.tlog")


def test_sim_state_becomes_the_vehicles_truth_and_only_from_the_vehicle():
    from qst_mav.link import VehicleTruth

    with FakeVehicle() as v:
        link = _link(v.port)
        link.wait_vehicle(3.0)
        q = (0.9, 0.1, -0.3, 0.2)  # SIM_STATE q1..q4 = w, x, y, z (a float32 each)
        other = mavlink.MAVLink(v, srcSystem=7, srcComponent=1)
        with v.lock:  # another system's ground truth is not this vehicle's
            other.send(
                other.sim_state_encode(
                    1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
                )
            )
        v.send(
            v.out.sim_state_encode(*q, 0, 0, 0, 0, 0, 0, 0.5, -0.25, 2.0, 0, 0, 0, 0, 0, 0, 0, 0)
        )
        evs = _collect(link, lambda o: any(isinstance(e, VehicleTruth) for e in o))
        (t,) = [e for e in evs if isinstance(e, VehicleTruth)]
        assert t.q == pytest.approx(q, rel=1e-6) and t.omega_rad_s == (0.5, -0.25, 2.0)
        link.close()


def test_mavsdk_backend_reads_sim_state_too():
    pytest.importorskip("mavsdk")
    from qst_mav.link import VehicleTruth
    from qst_mav.link.mavsdk_link import MavsdkLink

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with FakeVehicle() as v:
        v.peer = ("127.0.0.1", port)  # MAVSDK listens (udpin://): the vehicle sends there
        link = MavsdkLink(f"udpin://127.0.0.1:{port}")
        try:
            link.wait_vehicle(10.0)
            q = (0.8, -0.2, 0.4, 0.4)
            v.send(v.out.sim_state_encode(*q, 0, 0, 0, 0, 0, 0, 0.1, 0.2, -0.3, *[0] * 9))
            evs = _collect(link, lambda o: any(isinstance(e, VehicleTruth) for e in o), 5.0)
        finally:
            link.close()
    (t,) = [e for e in evs if isinstance(e, VehicleTruth)]
    assert t.q == pytest.approx(q, rel=1e-6)
    assert t.omega_rad_s == pytest.approx((0.1, 0.2, -0.3), rel=1e-6)
