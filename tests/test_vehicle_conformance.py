"""One conformance suite for every vehicle (issue 14): the SITL over UDP, the rig bridge (sim
rig over a pseudo-terminal) and the vehicle core in process (:class:`PlantVehicle`, no
sockets) answer the same MAVLink the same way, because they are one core
(:mod:`qst_mav.vehicle`). Each test runs against all three; a peer adapter hides only how
bytes travel (UDP, serial, a function call) and which clock runs (wall or vehicle time).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink
from support import CONFIGS

from qst_mav import config
from qst_mav.sitl.params import plant_params
from qst_mav.sitl.plant import Plant
from qst_mav.sitl.process import SitlProcess
from qst_mav.testing.bridge_pty import SimBridgePty
from qst_mav.testing.mavclient import MavClient
from qst_mav.vehicle.plant_vehicle import PlantVehicle
from qst_mav.vehicle.protocol import MODE_MANUAL, MODE_OFFBOARD

CONFIG = str(CONFIGS / "quanser_3dof.toml")  # the bridge drives the Quanser rig: all three fly it
CFG = config.load(CONFIG)
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
SET_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
GET_INTERVAL = mavlink.MAV_CMD_GET_MESSAGE_INTERVAL
REQUEST = mavlink.MAV_CMD_REQUEST_MESSAGE
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
ATTQ = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
DEFAULT_ATTQ_US = round(1e6 / CFG.sensors.attitude_rate_hz)


class Peer:
    """The companion's end: ``mav`` encodes (system 255, component 190); :meth:`recv` gives
    what arrived within ``timeout_s`` (wall time, or vehicle time for the core)."""

    mav: Any
    _pending: list[Any]

    def send(self, msg: Any) -> None:
        raise NotImplementedError

    def recv(self, timeout_s: float) -> list[Any]:
        raise NotImplementedError

    def clock(self) -> float:
        return time.monotonic()

    def wait_for(self, pred: Callable[[Any], bool], timeout_s: float = 3.0) -> Any | None:
        """The first message satisfying ``pred`` (those before it are consumed, those after
        it kept for the next call); None after ``timeout_s``."""
        end = self.clock() + timeout_s
        while True:
            while self._pending:
                m = self._pending.pop(0)
                if pred(m):
                    return m
            now = self.clock()
            if now >= end:
                return None
            self._pending = self.recv(min(0.05, end - now))

    def command(
        self, cmd: int, *p: float, system: int = 1, component: int = 1, as_int: bool = False
    ) -> Any | None:
        """Send a command; its COMMAND_ACK (None if none came)."""
        q = [*p, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        if as_int:
            m = self.mav.command_int_encode(
                system, component, 0, cmd, 0, 0, q[0], q[1], q[2], q[3], 0, 0, 0.0
            )
        else:
            m = self.mav.command_long_encode(system, component, cmd, 0, *q)
        self.send(m)
        return self.wait_for(lambda x: x.get_type() == "COMMAND_ACK" and x.command == cmd, 2.0)

    def answer(self, seconds: float, pred: Callable[[Any], bool] | None = None) -> Any | None:
        """Answer every ATTITUDE_QUATERNION with zero controls stamped with its time, for
        ``seconds`` or until a message satisfies ``pred`` (returned)."""
        end = self.clock() + seconds
        c = [0.0] * 8
        while (now := self.clock()) < end:
            m = self.wait_for(lambda _m: True, min(0.01, end - now))
            if m is None:
                continue
            if m.get_type() == "ATTITUDE_QUATERNION":
                t_us = m.time_boot_ms * 1000
                self.send(self.mav.set_actuator_control_target_encode(t_us, 0, 1, 1, c))
            elif pred is not None and pred(m):
                return m
        return None


class SitlPeer(Peer):
    def __init__(self) -> None:
        self._pending = []
        self.sitl = SitlProcess(["--config", CONFIG], timeout_s=60.0).start()
        self.client = MavClient(self.sitl.address)
        self.mav = self.client.mav
        self.client.heartbeat()  # become a peer: the streams start

    def send(self, msg: Any) -> None:
        self.client.send(msg)

    def recv(self, timeout_s: float) -> list[Any]:
        return self.client.recv(timeout_s)

    def close(self) -> None:
        self.client.close()
        self.sitl.__exit__(None, None, None)


class BridgePeer(Peer):
    def __init__(self) -> None:
        self._pending = []
        self.bridge = SimBridgePty(CONFIG, 921600, timeout_s=60.0).start()
        self.conn = mavutil.mavlink_connection(
            self.bridge.connection_string, source_system=255, source_component=190
        )
        self.mav = self.conn.mav
        self.send(self.mav.heartbeat_encode(18, 8, 0, 0, 4))

    def send(self, msg: Any) -> None:
        self.conn.mav.send(msg)

    def recv(self, timeout_s: float) -> list[Any]:
        m = self.conn.recv_match(blocking=True, timeout=timeout_s)
        return [] if m is None or m.get_type() == "BAD_DATA" else [m]

    def close(self) -> None:
        self.conn.close()
        self.bridge.__exit__(None, None, None)


class CorePeer(Peer):
    """The core in process: bytes in through its parser, its messages packed and parsed back;
    :meth:`recv` advances the plant (vehicle time) until something arrives."""

    def __init__(self) -> None:
        self._pending = []
        self.plant = Plant.from_config(CFG, np.random.default_rng(0))
        self.out: list[Any] = []
        sc = CFG.sensors
        self.v = PlantVehicle(
            self.plant, lambda m, d: self.out.append(m), gyro=sc.gyro,
            attitude_rate_hz=sc.attitude_rate_hz, imu_rate_hz=sc.imu_rate_hz,
            offboard_loss_s=CFG.failsafe.offboard_loss_timeout_s,
            body_params=plant_params(self.plant),
        )  # fmt: skip
        self.v.emit_due()
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = self.v.new_parser()

    def clock(self) -> float:
        return self.plant.t_s

    def send(self, msg: Any) -> None:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.v.on_messages(self.parser.parse_buffer(buf) or [], self.plant.t_s)

    def recv(self, timeout_s: float) -> list[Any]:
        t_end = self.plant.t_s + timeout_s
        while not self.out and self.plant.t_s < t_end:
            self.v.step()
            self.v.wall_tasks(self.plant.t_s)
        out, self.out = self.out, []
        got: list[Any] = []
        for m in out:
            got += self.rx.parse_buffer(bytes(m.pack(self.v.mav))) or []
        return got

    def close(self) -> None:
        pass


PEERS = {"sitl": SitlPeer, "bridge": BridgePeer, "core": CorePeer}


@pytest.fixture(params=sorted(PEERS))
def peer(request: pytest.FixtureRequest) -> Iterator[Peer]:
    p = PEERS[request.param]()
    try:
        yield p
    finally:
        p.close()


def _type(name: str) -> Callable[[Any], bool]:
    return lambda m: m.get_type() == name


def _text(part: str) -> Callable[[Any], bool]:
    return lambda m: m.get_type() == "STATUSTEXT" and part in m.text


pytestmark = [pytest.mark.timeout(120)]


def test_arm_and_disarm_are_acknowledged_to_the_requester(peer: Peer) -> None:
    hb = peer.wait_for(_type("HEARTBEAT"))
    assert hb is not None and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    ack = peer.command(ARM, 1.0)
    assert ack is not None
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (
        ARM, ACCEPTED, 255, 190,
    )  # fmt: skip
    assert peer.wait_for(lambda m: _text("armed")(m) and m.text == "armed") is not None
    hb = peer.wait_for(lambda m: _type("HEARTBEAT")(m) and m.base_mode & 128)
    assert hb is not None
    ack = peer.command(ARM, 0.0)
    assert ack is not None and (ack.result, ack.target_system) == (ACCEPTED, 255)
    assert peer.wait_for(lambda m: _type("HEARTBEAT")(m) and not m.base_mode & 128) is not None


@pytest.mark.parametrize("as_int", [False, True], ids=["COMMAND_LONG", "COMMAND_INT"])
def test_message_intervals_set_get_and_default(peer: Peer, as_int: bool) -> None:
    def get(mid: int) -> int:
        assert peer.command(GET_INTERVAL, mid, as_int=as_int).result == ACCEPTED
        mi = peer.wait_for(lambda m: _type("MESSAGE_INTERVAL")(m) and m.message_id == mid)
        assert mi is not None
        return int(mi.interval_us)

    assert get(ATTQ) == DEFAULT_ATTQ_US
    assert peer.command(SET_INTERVAL, ATTQ, 20_000, as_int=as_int).result == ACCEPTED
    assert get(ATTQ) == 20_000
    assert peer.command(SET_INTERVAL, ATTQ, -1, as_int=as_int).result == ACCEPTED
    assert get(ATTQ) == -1
    assert peer.command(SET_INTERVAL, ATTQ, 0, as_int=as_int).result == ACCEPTED
    assert get(ATTQ) == DEFAULT_ATTQ_US
    assert get(9999) == 0  # a message this vehicle does not have
    assert peer.command(SET_INTERVAL, 9999, 1000, as_int=as_int).result == UNSUPPORTED


@pytest.mark.parametrize("as_int", [False, True], ids=["COMMAND_LONG", "COMMAND_INT"])
def test_request_message(peer: Peer, as_int: bool) -> None:
    av_id = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
    assert peer.command(REQUEST, av_id, as_int=as_int).result == ACCEPTED
    av = peer.wait_for(_type("AUTOPILOT_VERSION"))
    assert av is not None and av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert peer.command(REQUEST, mavlink.MAVLINK_MSG_ID_HEARTBEAT, as_int=as_int).result == 0
    assert peer.wait_for(_type("HEARTBEAT")) is not None
    assert peer.command(REQUEST, 9999, as_int=as_int).result == UNSUPPORTED
    assert peer.command(31000, as_int=as_int).result == UNSUPPORTED  # nobody implements it


def test_target_filtering_is_broadcast_for_requests_named_for_arming(peer: Peer) -> None:
    av_id = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
    assert peer.command(REQUEST, av_id, system=0).result == ACCEPTED  # broadcast request
    assert peer.command(REQUEST, av_id, system=1, component=0).result == ACCEPTED
    assert peer.command(REQUEST, av_id, system=7) is None  # another vehicle's
    assert peer.command(REQUEST, av_id, system=1, component=5) is None
    assert peer.command(ARM, 1.0, system=0) is None  # arming must name this vehicle
    hb = peer.wait_for(_type("HEARTBEAT"))
    assert hb is not None and not hb.base_mode & 128
    assert peer.command(ARM, 1.0, system=1, component=0).result == ACCEPTED


HOSTILE = [
    (ARM, (math.nan,)),
    (ARM, (0.5,)),
    (ARM, (math.inf,)),
    (SET_INTERVAL, (math.nan, 4000)),
    (SET_INTERVAL, (31.5, 4000)),
    (SET_INTERVAL, (31, -7)),
    (SET_INTERVAL, (31, math.inf)),
    (GET_INTERVAL, (-1,)),
    (GET_INTERVAL, (70000,)),
    (REQUEST, (math.nan,)),
    (REQUEST, (1.5,)),
    (SET_MODE, (1, math.nan)),
    (SET_MODE, (300, MODE_MANUAL)),
    (SET_MODE, (1, 6, math.nan)),
]


def test_hostile_parameters_are_denied(peer: Peer) -> None:
    for cmd, params in HOSTILE:
        ack = peer.command(cmd, *params)
        assert ack is not None, (cmd, params)
        assert (ack.result, ack.target_system) == (DENIED, 255), (cmd, params)
    hb = peer.wait_for(_type("HEARTBEAT"))
    assert hb is not None and not hb.base_mode & 128 and hb.custom_mode == MODE_MANUAL
    assert peer.command(GET_INTERVAL, ATTQ).result == ACCEPTED  # nothing half-applied
    mi = peer.wait_for(_type("MESSAGE_INTERVAL"))
    assert mi is not None and mi.interval_us == DEFAULT_ATTQ_US


def _name(m: Any) -> str:
    pid = m.param_id
    return (pid.decode() if isinstance(pid, bytes) else pid).rstrip("\x00")


def test_parameter_protocol(peer: Peer) -> None:
    peer.send(peer.mav.param_request_list_encode(1, 1))
    got: dict[str, Any] = {}
    end = peer.clock() + 5.0
    while peer.clock() < end and (not got or len(got) < next(iter(got.values())).param_count):
        m = peer.wait_for(_type("PARAM_VALUE"), 1.0)
        if m is not None:
            got[_name(m)] = m
    assert {"COM_OF_LOSS_T", "QST_OBL_DISARM"} <= set(got)
    n = len(got)
    assert {m.param_count for m in got.values()} == {n}
    assert sorted(m.param_index for m in got.values()) == list(range(n))
    peer.send(peer.mav.param_request_read_encode(1, 1, b"QST_OBL_DISARM", -1))
    m = peer.wait_for(_type("PARAM_VALUE"))
    assert _name(m) == "QST_OBL_DISARM" and m.param_value == pytest.approx(2.0)

    def set_(name: str, v: float) -> float:
        peer.send(peer.mav.param_set_encode(1, 1, name.encode(), v, 9))
        m = peer.wait_for(lambda x: _type("PARAM_VALUE")(x) and _name(x) == name)
        assert m is not None
        return float(m.param_value)

    assert set_("QST_OBL_DISARM", 3.5) == pytest.approx(3.5)
    assert set_("QST_OBL_DISARM", -1.0) == pytest.approx(3.5)  # refused: the unchanged value
    assert set_("COM_OF_LOSS_T", math.nan) == pytest.approx(got["COM_OF_LOSS_T"].param_value)
    assert set_("COM_OF_LOSS_T", 0.0) == pytest.approx(got["COM_OF_LOSS_T"].param_value)


def test_offboard_is_refused_without_setpoints(peer: Peer) -> None:
    hb = peer.wait_for(_type("HEARTBEAT"))
    assert hb is not None and hb.custom_mode == MODE_MANUAL
    ack = peer.command(SET_MODE, 1, MODE_OFFBOARD)
    assert ack is not None and ack.result == DENIED
    assert peer.wait_for(_text("offboard refused")) is not None
    assert peer.command(SET_MODE, 1, 6).result == DENIED  # PX4's form: main mode 6
    assert peer.command(SET_MODE, 1, 7 << 16).result == DENIED  # a mode this vehicle lacks
    assert peer.command(SET_MODE, 1, 7).result == DENIED
    peer.send(peer.mav.set_mode_encode(1, 1, MODE_OFFBOARD))  # the SET_MODE message too
    ack = peer.wait_for(_type("COMMAND_ACK"))
    assert ack is not None and (ack.command, ack.result) == (SET_MODE, DENIED)
    assert peer.command(SET_MODE, 1, MODE_MANUAL).result == ACCEPTED
    assert peer.command(SET_MODE, 1, 1).result == ACCEPTED  # MANUAL in PX4's form


def test_arming_is_refused_with_a_reason_when_a_check_fails(peer: Peer) -> None:
    assert peer.command(SET_INTERVAL, ATTQ, -1).result == ACCEPTED
    ack = peer.command(ARM, 1.0)
    assert ack is not None and ack.result == DENIED
    st = peer.wait_for(_text("Arming denied"))
    assert st is not None and "attitude stream off" in st.text
    assert st.severity == mavlink.MAV_SEVERITY_CRITICAL
    assert peer.command(SET_INTERVAL, ATTQ, 0).result == ACCEPTED
    assert peer.command(ARM, 1.0).result == ACCEPTED


def test_offboard_while_setpoints_stream_then_loss_then_disarm(peer: Peer) -> None:
    peer.send(peer.mav.param_set_encode(1, 1, b"QST_OBL_DISARM", 0.5, 9))
    assert peer.wait_for(_type("PARAM_VALUE")) is not None
    assert peer.command(ARM, 1.0).result == ACCEPTED
    peer.answer(0.5)
    # PX4's form (MAVSDK's Offboard.start): param2 is the main mode, 6 = OFFBOARD
    mode = peer.mav.command_long_encode(1, 1, SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
    peer.send(mode)
    ack = peer.answer(2.0, lambda m: _type("COMMAND_ACK")(m) and m.command == SET_MODE)
    assert ack is not None and ack.result == ACCEPTED
    hb = peer.answer(2.0, _type("HEARTBEAT"))
    assert hb is not None and hb.custom_mode == MODE_OFFBOARD and hb.base_mode & 128
    # The setpoints stop: out of OFFBOARD, then disarmed after QST_OBL_DISARM.
    st = peer.wait_for(_text("disarmed"), 5.0)
    assert st is not None and "offboard lost" in st.text
    hb = peer.wait_for(_type("HEARTBEAT"))
    assert hb is not None and not hb.base_mode & 128 and hb.custom_mode == MODE_MANUAL


def test_the_simulators_stream_sim_state_with_the_true_attitude(peer: Peer) -> None:
    """SIM_STATE (what PX4's and ArduPilot's SITLs send) is the plant's truth: a unit
    quaternion within the sensors' error (noise, encoder quantization) of the measured one."""
    if isinstance(peer, BridgePeer):
        pytest.skip("a rig has no ground truth to send")
    sim = peer.wait_for(_type("SIM_STATE"))
    att = peer.wait_for(_type("ATTITUDE_QUATERNION"))
    assert sim is not None and att is not None
    q = (sim.q1, sim.q2, sim.q3, sim.q4)
    assert math.isclose(math.fsum(x * x for x in q), 1.0, abs_tol=1e-6)
    dot = abs(sum(a * b for a, b in zip(q, (att.q1, att.q2, att.q3, att.q4), strict=True)))
    assert math.degrees(2.0 * math.acos(min(1.0, dot))) < 1.0
    assert all(math.isfinite(v) for v in (sim.xgyro, sim.ygyro, sim.zgyro))


def test_mavlink_ftp_is_refused_at_once_with_a_nak(peer: Peer) -> None:
    """No file server: an FTP request (OpenFileRO of MAVProxy's parameter file, seq 7) gets
    its NAK (seq 8, the request's opcode, ERR_UnknownCommand) at once, so a ground station
    falls back to the parameter protocol; AUTOPILOT_VERSION does not claim FTP."""
    name = b"@PARAM/param.pck?withdefaults=1"
    req = [7, 0, 0, 4, len(name), 0, 0, 0, 0, 0, 0, 0, *name]
    req += [0] * (251 - len(req))
    peer.send(peer.mav.file_transfer_protocol_encode(0, 1, 1, req))
    nak = peer.wait_for(_type("FILE_TRANSFER_PROTOCOL"), 2.0)
    assert nak is not None and (nak.target_system, nak.target_component) == (255, 190)
    p = list(nak.payload)
    assert (p[0] | p[1] << 8, p[3], p[4], p[5], p[12]) == (8, 129, 1, 4, 7)
    assert peer.command(REQUEST, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == ACCEPTED
    av = peer.wait_for(_type("AUTOPILOT_VERSION"))
    assert av is not None and not av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_FTP
