"""The bridge's vehicle side with a fake rig and a fake clock: arming, the command path through
the allocation code, the limits, the watchdog, the range fault, commands and their ACKs, the
link budget, CRC rejection, signing. No sockets, no sleeping."""

import math
import struct
from dataclasses import replace

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav2
from support import CONFIGS, FakeClock

from qst_mav import config
from qst_mav.allocation import QuanserMixer, from_controls
from qst_mav.bridge.encoders import EncoderGeometry
from qst_mav.bridge.rig import SAFE_VOLTAGES, EncoderReading
from qst_mav.bridge.vehicle import BridgeVehicle
from qst_mav.config import actuator_torque_authority
from qst_mav.signing import timestamp_now

CFG = config.load(str(CONFIGS / "quanser_3dof.toml"))
WATCHDOG_S = CFG.failsafe.watchdog_s


class FakeRig:
    """Records every write; encoder reads report ``counts`` stamped ``read_lag_s`` before now."""

    name = "fake"

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.counts = (0, 0, 0)
        self.read_lag_s = 0.0
        self.v = SAFE_VOLTAGES
        self.writes: list[tuple[float, tuple[float, ...]]] = []
        self.enabled = False
        self.reads = 0

    def read_encoders(self) -> EncoderReading:
        self.reads += 1
        return EncoderReading(self.clock() - self.read_lag_s, self.counts)

    def write_voltages(self, v):
        self.v = v
        self.writes.append((self.clock(), v))

    def enable(self):
        self.enabled = True

    def disable(self):
        self.v = SAFE_VOLTAGES
        self.enabled = False

    def close(self):
        pass


class Companion:
    """The far end: encodes what a companion sends, parses what the bridge sends."""

    def __init__(self, key: bytes | None = None) -> None:
        self.mav = mav2.MAVLink(None, srcSystem=255, srcComponent=191)
        self.rx = mav2.MAVLink(None, srcSystem=255, srcComponent=191)
        self.rx.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = timestamp_now()  # a new stream must be current
            self.rx.signing.secret_key = key
        self.received: list = []

    def frame(self, msg) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def feed(self, data: bytes, droppable: bool = False) -> bool:
        self.received += self.rx.parse_buffer(data) or []
        return True

    def of_type(self, t: str) -> list:
        return [m for m in self.received if m.get_type() == t]


def make(baud: int = 921600, cfg=CFG, key: bytes | None = None):
    clock = FakeClock()
    rig = FakeRig(clock)
    comp = Companion(key)
    v = BridgeVehicle(cfg, rig, comp.feed, baud=baud, boot_s=clock(), signing_key=key)
    v.start(clock())
    return clock, rig, comp, v


def t_usec(v: BridgeVehicle, t_s: float) -> int:
    return v.time_boot_ms(t_s) * 1000


def actuator(comp, v, clock, c, *, stamp_s=None, target=1, group=0):
    stamp = clock() if stamp_s is None else stamp_s
    msg = comp.mav.set_actuator_control_target_encode(
        t_usec(v, stamp), group, target, 1, [c[0], c[1], c[2], 0.0, 0, 0, 0, 0]
    )
    v.on_bytes(comp.frame(msg), clock())


def command(comp, v, clock, cmd, p1=0.0, p2=0.0, target=1):
    msg = comp.mav.command_long_encode(target, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
    v.on_bytes(comp.frame(msg), clock())
    return comp.of_type("COMMAND_ACK")[-1]


def arm(comp, v, clock):
    ack = command(comp, v, clock, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED
    return ack


def f32(c):
    """Controls as they cross the wire (float32)."""
    return tuple(struct.unpack("<f", struct.pack("<f", x))[0] for x in c)


def expected_volts(c):
    tau = from_controls(f32(c), actuator_torque_authority(CFG.actuators))
    return QuanserMixer(CFG.actuators).allocate(tau).commands


def test_no_motor_output_before_an_explicit_arm():
    clock, rig, comp, v = make()
    for _ in range(50):
        clock.t += 0.004
        v.step(clock())
        actuator(comp, v, clock, (0.5, 0.5, 0.5))
    assert rig.writes == [] and rig.v == SAFE_VOLTAGES and not rig.enabled
    assert v.stats.commands_ignored_disarmed == 50
    hb = comp.of_type("HEARTBEAT")[-1]
    assert not hb.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED


def test_arm_then_commands_go_through_the_allocation_code():
    clock, rig, comp, v = make()
    arm(comp, v, clock)
    assert rig.enabled and rig.writes == []  # armed, still 0 V until a command
    c = (0.2, -0.1, 0.3)
    actuator(comp, v, clock, c)
    assert rig.v == pytest.approx(expected_volts(c), abs=1e-12)
    assert rig.v != pytest.approx(expected_volts((0.2, -0.1, 0.29)), abs=1e-3)
    # The voltages make the torque the companion asked for (no saturation here).
    mixer = QuanserMixer(CFG.actuators)
    assert mixer.torques(rig.v) == pytest.approx(
        from_controls(f32(c), actuator_torque_authority(CFG.actuators)), abs=1e-9
    )
    clock.t += 1.0
    v.step(clock())
    hb = comp.of_type("HEARTBEAT")[-1]
    assert hb.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED


@given(st.tuples(*[st.floats(-1.0, 1.0)] * 3))
def test_voltages_stay_within_the_amplifier_limits(c):
    clock, rig, comp, v = make()
    arm(comp, v, clock)
    actuator(comp, v, clock, c)
    vmax = CFG.actuators.voltage_limit_v
    assert len(rig.writes) == 1
    assert all(abs(x) <= vmax + 1e-12 for x in rig.v)


def test_full_demand_saturates_at_24_volts():
    clock, rig, comp, v = make()
    arm(comp, v, clock)
    actuator(comp, v, clock, (1.0, -1.0, 1.0))
    assert max(abs(x) for x in rig.v) == pytest.approx(24.0)


@pytest.mark.parametrize(
    "why, kwargs",
    [
        ("nan", {"c": (math.nan, 0.0, 0.0)}),
        ("out of range", {"c": (0.0, 1.5, 0.0)}),
        ("group 1", {"c": (0.1, 0.0, 0.0), "group": 1}),
        ("stale sample", {"c": (0.1, 0.0, 0.0), "stale": WATCHDOG_S + 0.01}),
        ("from the future", {"c": (0.1, 0.0, 0.0), "stale": -0.05}),
    ],
)
def test_invalid_commands_are_rejected_and_never_applied(why, kwargs):
    clock, rig, comp, v = make()
    arm(comp, v, clock)
    clock.t += 1.0
    stamp = clock() - kwargs.get("stale", 0.0)
    actuator(comp, v, clock, kwargs["c"], stamp_s=stamp, group=kwargs.get("group", 0))
    assert rig.writes == [], why
    assert v.stats.commands_rejected == 1


def test_commands_for_another_system_are_ignored():
    clock, rig, comp, v = make()
    arm(comp, v, clock)
    actuator(comp, v, clock, (0.1, 0.0, 0.0), target=7)
    assert rig.writes == [] and v.stats.commands_foreign == 1


def test_watchdog_sets_the_safe_state_exactly_after_watchdog_s():
    clock, rig, comp, v = make()
    arm(comp, v, clock)
    t_cmd = clock.t = clock.t + 0.5
    actuator(comp, v, clock, (0.3, 0.2, 0.1))
    assert rig.v != SAFE_VOLTAGES
    # The loop is told to wake at the watchdog deadline at the latest.
    deadline = v.step(clock())
    assert deadline <= t_cmd + WATCHDOG_S
    clock.t = t_cmd + WATCHDOG_S - 1e-4
    v.step(clock())
    assert rig.v != SAFE_VOLTAGES
    clock.t = t_cmd + WATCHDOG_S
    v.step(clock())
    assert rig.v == SAFE_VOLTAGES and rig.writes[-1][0] == t_cmd + WATCHDOG_S
    assert v.stats.watchdog_trips == 1 and v.armed
    assert any("watchdog" in m.text for m in comp.of_type("STATUSTEXT"))
    # Still armed: the next valid command drives the motors again.
    clock.t += 0.5
    actuator(comp, v, clock, (0.1, 0.0, 0.0))
    assert rig.v == pytest.approx(expected_volts((0.1, 0.0, 0.0)))


def test_invalid_commands_do_not_feed_the_watchdog():
    clock, rig, comp, v = make()
    arm(comp, v, clock)
    t_cmd = clock()
    actuator(comp, v, clock, (0.3, 0.0, 0.0))
    for k in range(1, 30):
        clock.t = t_cmd + k * 0.004
        actuator(comp, v, clock, (math.nan, 0.0, 0.0))
        v.step(clock())
    assert rig.v == SAFE_VOLTAGES and v.stats.watchdog_trips == 1


def test_encoder_out_of_range_disarms_and_latches():
    clock, rig, comp, v = make()
    arm(comp, v, clock)
    actuator(comp, v, clock, (0.3, 0.0, 0.0))
    geo = EncoderGeometry.from_config(CFG)
    beyond = geo.counts(0.0, math.radians(40.0), 0.0)
    rig.counts = beyond
    clock.t += 0.01
    v.step(clock())
    assert rig.v == SAFE_VOLTAGES and not v.armed and not rig.enabled
    assert v.stats.range_faults == 1
    crit = [m for m in comp.of_type("STATUSTEXT") if m.severity == mav2.MAV_SEVERITY_CRITICAL]
    assert crit and "pitch" in crit[0].text
    hb_state = v.fault
    assert hb_state is not None
    # Commands are not applied while disarmed; arming is refused while still out of range.
    actuator(comp, v, clock, (0.3, 0.0, 0.0))
    assert rig.v == SAFE_VOLTAGES
    ack = command(comp, v, clock, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack.result == mav2.MAV_RESULT_DENIED
    # Back in range: an explicit arm clears the fault.
    rig.counts = (0, 0, 0)
    clock.t += 0.01
    v.step(clock())
    arm(comp, v, clock)
    assert v.fault is None


def test_attitude_is_stamped_at_the_encoder_read():
    clock, rig, comp, v = make()
    rig.counts = (100, -200, 300)
    rig.read_lag_s = 0.0007  # the read happened 0.7 ms before the loop saw it
    clock.t += 1.2345
    comp.received.clear()
    v.step(clock())
    att = comp.of_type("ATTITUDE_QUATERNION")[-1]
    t_read = clock() - 0.0007
    assert att.time_boot_ms == round((t_read - v.boot_s) * 1000)
    q = EncoderGeometry.from_config(CFG).attitude(rig.counts)
    assert (att.q1, att.q2, att.q3, att.q4) == pytest.approx(q, abs=1e-7)


def _count_attitude(clock, v, comp, seconds):
    comp.received.clear()
    end = clock.t + seconds
    while clock.t < end:
        clock.t = min(v.step(clock()), end)
    return len(comp.of_type("ATTITUDE_QUATERNION"))


def test_streams_at_the_configured_rate():
    clock, _rig, comp, v = make()
    n = _count_attitude(clock, v, comp, 2.0)
    assert n == pytest.approx(2.0 * CFG.sensors.attitude_rate_hz, abs=2)


def test_supported_commands_are_acked():
    clock, _rig, comp, v = make()
    ack = command(comp, v, clock, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 31, 10000)  # 100 Hz
    assert (ack.command, ack.result) == (511, mav2.MAV_RESULT_ACCEPTED)
    assert _count_attitude(clock, v, comp, 1.0) == pytest.approx(100, abs=2)
    comp.received.clear()
    ack = command(comp, v, clock, mav2.MAV_CMD_REQUEST_MESSAGE, 31)
    assert (ack.command, ack.result) == (512, mav2.MAV_RESULT_ACCEPTED)
    assert len(comp.of_type("ATTITUDE_QUATERNION")) == 1
    ack = command(comp, v, clock, mav2.MAV_CMD_REQUEST_MESSAGE, 0)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and comp.of_type("HEARTBEAT")
    ack = command(comp, v, clock, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert (ack.command, ack.result) == (400, mav2.MAV_RESULT_ACCEPTED)
    ack = command(comp, v, clock, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and not v.armed
    # The rig has no gyro, and no takeoff.
    ack = command(comp, v, clock, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 4000)
    assert ack.result == mav2.MAV_RESULT_UNSUPPORTED
    ack = command(comp, v, clock, mav2.MAV_CMD_NAV_TAKEOFF)
    assert (ack.command, ack.result) == (22, mav2.MAV_RESULT_UNSUPPORTED)
    ack = command(comp, v, clock, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 31, -1)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED
    assert _count_attitude(clock, v, comp, 0.5) == 0


def test_set_message_interval_is_cut_by_the_link_budget_and_said():
    clock, _rig, comp, v = make(baud=115200)
    comp.received.clear()
    ack = command(comp, v, clock, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 31, 2000)  # 500 Hz
    assert ack.result == mav2.MAV_RESULT_ACCEPTED
    granted = v.plan.granted_hz[31]
    assert granted < 250.0
    texts = [m.text for m in comp.of_type("STATUSTEXT")]
    assert f"link 115200: ATTITUDE_QUATERNION 500->{granted:.0f} Hz" in texts
    assert _count_attitude(clock, v, comp, 2.0) == pytest.approx(2.0 * granted, abs=2)
    # The same request at 921600 is granted in full.
    clock, _rig, comp, v = make(baud=921600)
    command(comp, v, clock, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 31, 2000)
    assert v.plan.granted_hz[31] == 500.0
    assert _count_attitude(clock, v, comp, 1.0) == pytest.approx(500, abs=2)


def test_a_new_companion_hears_about_the_reduced_rates():
    clock, _rig, comp, v = make(baud=115200)
    comp.received.clear()
    hb = comp.mav.heartbeat_encode(18, 8, 0, 0, 4)
    v.on_bytes(comp.frame(hb), clock())
    assert any("->" in m.text for m in comp.of_type("STATUSTEXT"))


def test_corrupted_frames_are_rejected_by_the_crc_and_the_next_one_applies():
    clock, rig, comp, v = make()
    arm(comp, v, clock)
    msg = comp.mav.set_actuator_control_target_encode(
        t_usec(v, clock()), 0, 1, 1, [0.4, 0.0, 0.0, 0.0, 0, 0, 0, 0]
    )
    bad = bytearray(comp.frame(msg))
    bad[20] ^= 0x10  # a payload bit
    v.on_bytes(bytes(bad), clock())
    assert rig.writes == [] and v.stats.rx_bad >= 1  # the frame, then its bytes rescanned
    actuator(comp, v, clock, (0.2, 0.0, 0.0))
    assert rig.v == pytest.approx(expected_volts((0.2, 0.0, 0.0)))


def test_timesync_is_answered_in_vehicle_time():
    clock, _rig, comp, v = make()
    clock.t += 2.5
    v.on_bytes(comp.frame(comp.mav.timesync_encode(0, 123456)), clock())
    ts = comp.of_type("TIMESYNC")[-1]
    assert ts.ts1 == 123456 and ts.tc1 == pytest.approx(2.5e9, rel=1e-9)


def test_signed_link_rejects_unsigned_commands():
    key = bytes(range(32))
    clock, rig, comp, v = make(key=key)
    arm(comp, v, clock)  # signed: accepted
    plain = Companion()
    msg = plain.mav.set_actuator_control_target_encode(
        t_usec(v, clock()), 0, 1, 1, [0.4, 0.0, 0.0, 0.0, 0, 0, 0, 0]
    )
    v.on_bytes(plain.frame(msg), clock())
    assert rig.writes == [] and v.stats.rx_unsigned_rejected == 1
    actuator(comp, v, clock, (0.4, 0.0, 0.0))
    assert len(rig.writes) == 1
    assert all(m.get_signed() for m in comp.received if m.get_type() != "BAD_DATA")


def test_shutdown_leaves_the_motors_safe():
    clock, rig, comp, v = make()
    arm(comp, v, clock)
    actuator(comp, v, clock, (0.5, 0.5, 0.0))
    v.shutdown("SIGTERM")
    assert rig.v == SAFE_VOLTAGES and not rig.enabled
    assert "SIGTERM" in comp.of_type("STATUSTEXT")[-1].text


def test_the_bridge_needs_the_quanser_actuators():
    cfg = config.load(str(CONFIGS / "free_body.toml"))
    clock = FakeClock()
    with pytest.raises(config.ConfigError, match=r"actuators\.kind"):
        BridgeVehicle(cfg, FakeRig(clock), lambda b, d: True, baud=115200, boot_s=0.0)
    bad = replace(CFG, sensors=replace(CFG.sensors, encoder_counts_per_rev=0))
    with pytest.raises(config.ConfigError, match="encoder_counts_per_rev"):
        BridgeVehicle(bad, FakeRig(clock), lambda b, d: True, baud=115200, boot_s=0.0)


def test_a_late_loop_keeps_the_stream_rate():
    """Woken up to 3 ms late every time (a busy host), the stream still averages its rate."""
    import random

    clock, _rig, comp, v = make()
    rnd = random.Random(1)
    comp.received.clear()
    end = clock.t + 2.0
    while clock.t < end:
        clock.t = max(clock.t, v.step(clock()) + rnd.uniform(0.0, 0.003))
    n = len(comp.of_type("ATTITUDE_QUATERNION"))
    assert n == pytest.approx(2.0 * CFG.sensors.attitude_rate_hz, rel=0.01)


def test_no_two_samples_share_a_time_stamp():
    """Encoders that report the same read time twice (a sim rig inside one plant step) do not
    produce a repeated sample: the slot waits for a newer stamp."""
    clock, rig, comp, v = make()
    comp.received.clear()
    frozen = clock.t + 0.0104
    rig.read_lag_s = 0.0
    while clock.t < frozen + 0.02:
        lag = clock.t - frozen if frozen <= clock.t < frozen + 0.006 else 0.0
        rig.read_lag_s = lag  # the read time stands still for 6 ms
        clock.t = v.step(clock())
    stamps = [m.time_boot_ms for m in comp.of_type("ATTITUDE_QUATERNION")]
    assert len(stamps) == len(set(stamps)) and stamps == sorted(stamps)
    assert len(stamps) >= 6


def test_read_to_apply_latency_is_measured_per_applied_command():
    clock, _rig, comp, v = make()
    assert v.latency_summary()["read_to_apply_ms_p50"] is None
    arm(comp, v, clock)
    for k in range(100):
        clock.t += 0.004
        sample_t = clock.t
        clock.t += 0.001 + 0.002 * (k % 2)  # answers arrive 1 ms or 3 ms after the read
        actuator(comp, v, clock, (0.1, 0.0, 0.0), stamp_s=sample_t)
    s = v.latency_summary()
    assert len(v.command_age_s) == 100
    assert s["read_to_apply_ms_p50"] == pytest.approx(3.0, abs=0.51)  # ms rounding of stamps
    assert s["read_to_apply_ms_p99"] == pytest.approx(3.0, abs=0.51)
    assert min(v.command_age_s) == pytest.approx(0.001, abs=0.00051)
