"""The vehicle core's pure parts with a fake clock (vehicle time passed in): the offboard
state machine (modes, loss, disarm), the stream schedule, and SIM_STATE's ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink
from support import CONFIGS

from qst_mav import config
from qst_mav.sitl.plant import Plant
from qst_mav.vehicle.offboard import DISARM, LOST, Offboard
from qst_mav.vehicle.plant_vehicle import PlantVehicle
from qst_mav.vehicle.protocol import MODE_MANUAL, MODE_OFFBOARD, MSG_SIM_STATE
from qst_mav.vehicle.streams import Stream, StreamSchedule

LOSS_S, DISARM_S = 0.1, 2.0


def test_offboard_is_entered_by_streaming_setpoints_and_left_on_loss_then_disarm():
    o = Offboard(LOSS_S, DISARM_S)
    assert o.mode == MODE_MANUAL
    assert o.request(MODE_OFFBOARD, 0.0) is not None  # no setpoints yet: refused
    o.on_arm(1.0)
    assert o.setpoint(1.004, armed=True) == (True, False)
    assert o.mode == MODE_OFFBOARD and o.request(MODE_OFFBOARD, 1.05) is None
    assert o.check(1.004 + LOSS_S - 1e-6, armed=True) is None  # not yet
    assert o.check(1.004 + LOSS_S + 1e-3, armed=True) == LOST
    assert o.mode == MODE_MANUAL and o.lost
    t_lost = 1.004 + LOSS_S + 1e-3
    assert o.check(t_lost + DISARM_S - 1e-3, armed=True) is None
    assert o.check(t_lost + DISARM_S, armed=True) == DISARM


def test_a_setpoint_regains_offboard_before_the_disarm():
    o = Offboard(LOSS_S, DISARM_S)
    o.on_arm(0.0)
    o.setpoint(0.0, armed=True)
    assert o.check(0.2, armed=True) == LOST
    assert o.setpoint(1.0, armed=True) == (True, True)  # regained
    assert o.mode == MODE_OFFBOARD
    assert o.check(1.0 + DISARM_S + 0.05, armed=True) == LOST  # a new loss, a new timer


def test_no_disarm_before_any_setpoint_or_when_switched_off():
    o = Offboard(LOSS_S, DISARM_S)
    o.on_arm(0.0)  # armed before its companion started (--armed)
    assert o.check(0.2, armed=True) == LOST
    assert o.check(100.0, armed=True) is None  # it waits for the companion
    o = Offboard(LOSS_S, 0.0)
    o.on_arm(0.0)
    o.setpoint(0.0, armed=True)
    assert o.check(0.2, armed=True) == LOST
    assert o.check(1000.0, armed=True) is None
    assert Offboard(LOSS_S, DISARM_S).check(50.0, armed=False) is None


def test_strict_offboard_applies_setpoints_only_in_offboard():
    o = Offboard(LOSS_S, DISARM_S, auto_offboard=False)
    o.on_arm(0.0)
    assert o.setpoint(0.01, armed=True) == (False, False)  # streaming, but MANUAL
    assert o.check(0.05, armed=True) is None  # a setpoint feeds the timer
    assert o.request(MODE_OFFBOARD, 0.05) is None  # streaming: entered
    assert o.setpoint(0.06, armed=True) == (True, False)
    assert o.request(12345, 0.06) is not None  # unknown mode
    assert o.setpoint(0.07, armed=False) == (False, False)


@given(
    st.sampled_from([1e-4, 5e-4, 1e-3, 2e-3]),
    st.integers(min_value=1, max_value=40),
    st.integers(min_value=50, max_value=3000),
)
def test_a_stream_fires_every_interval_despite_float_time(step_s, every, steps):
    """An interval of n steps fires at exactly every n-th step over ``steps`` steps, whatever
    the rounding of k * step_s (the schedule's half-step eps)."""
    s = StreamSchedule({1: Stream.of(every * step_s)}, step_s)
    fired = [k for k in range(steps + 1) if s.due(k * step_s)]
    assert fired == list(range(0, steps + 1, every))


def test_set_interval_keeps_the_phase_and_off_and_default():
    s = StreamSchedule({1: Stream.of(0.004)}, 0.001)
    assert s.due(0.0) == [1]
    assert s.set_interval(1, 10_000, 0.001) == mavlink.MAV_RESULT_ACCEPTED
    assert s.interval_us(1) == 10_000
    assert [k for k in range(1, 30) if s.due(k * 0.001)] == [4, 14, 24]  # next due kept
    assert s.set_interval(1, -1, 0.03) == mavlink.MAV_RESULT_ACCEPTED and s.interval_us(1) == -1
    assert not [k for k in range(30, 60) if s.due(k * 0.001)]
    s.set_interval(1, 0, 0.06)
    assert s.interval_us(1) == 4000 and s.due(0.06) == [1]
    assert s.set_interval(1, math.nan, 0.06) == mavlink.MAV_RESULT_DENIED


def test_soonest_falls_when_a_stream_is_switched_on_or_held():
    s = StreamSchedule({1: Stream.of(0.02), 2: Stream.of(None)}, 0.001)
    assert s.due(0.0) == [1] and s.soonest == pytest.approx(0.02)
    s.set_interval(2, 1000, 0.005)  # on now: due at once
    assert s.soonest <= 0.005 and s.due(0.005) == [2]
    s.set_interval(2, -1, 0.006)
    assert s.due(0.006) == [] and s.soonest == pytest.approx(0.02)
    s.hold(1, 0.007)  # a slot put back earlier
    assert s.soonest <= 0.007 and s.due(0.007) == [1]


def _vehicle(sim_state_us: float) -> tuple[Plant, PlantVehicle, list]:
    cfg = config.load(CONFIGS / "free_body.toml")
    plant = Plant.from_config(cfg, np.random.default_rng(5))
    plant.set_state((0.9, 0.3, 0.2, 0.1), (0.4, -0.3, 0.2))
    out: list = []
    sc = cfg.sensors
    v = PlantVehicle(
        plant, lambda m, d: out.append((m, plant.q, plant.omega_rad_s)), gyro=sc.gyro,
        attitude_rate_hz=sc.attitude_rate_hz, imu_rate_hz=sc.imu_rate_hz,
        offboard_loss_s=0.1,
    )  # fmt: skip
    v.set_interval(MSG_SIM_STATE, sim_state_us, 0.0)
    v.emit_due()
    for _ in range(300):
        v.step()
    return plant, v, out


def test_sim_state_is_the_plants_truth_and_draws_no_noise():
    _, _, out = _vehicle(0)
    sims = [(m, q, w) for m, q, w in out if m.get_msgId() == MSG_SIM_STATE]
    assert len(sims) == pytest.approx(300 * 1e-3 / 0.02, abs=1)  # 50 Hz of 0.3 s
    for m, q, w in sims:
        assert (m.q1, m.q2, m.q3, m.q4) == q  # w, x, y, z: exact, before float32
        assert (m.xgyro, m.ygyro, m.zgyro) == w
        assert not math.isnan(m.roll)
    # Switched off, the sensor messages (their noise draws) are exactly the same.
    _, _, quiet = _vehicle(-1)
    a = [m.to_dict() for m, _, _ in out if m.get_msgId() != MSG_SIM_STATE]
    b = [m.to_dict() for m, _, _ in quiet]
    assert a == b and len(a) > 100


def test_streaming_counts_setpoints_heard_but_not_applied():
    """Lockstep (a stamp that answers no sample) or age can keep a setpoint from the motors;
    it still shows the companion streams (MAVSDK's Offboard.start after set_actuator_control)."""
    o = Offboard(LOSS_S, DISARM_S)
    o.heard(3.0)
    assert o.request(MODE_OFFBOARD, 3.4) is None  # within 0.5 s: PX4's "more than 2 Hz"
    o = Offboard(LOSS_S, DISARM_S)
    o.heard(3.0)
    assert o.request(MODE_OFFBOARD, 3.6) is not None


def _core(results: list) -> PlantVehicle:
    cfg = config.load(CONFIGS / "free_body.toml")
    plant = Plant.from_config(cfg, np.random.default_rng(0))
    sc = cfg.sensors
    v = PlantVehicle(
        plant, lambda m, d: results.append(m), gyro=sc.gyro,
        attitude_rate_hz=sc.attitude_rate_hz, imu_rate_hz=sc.imu_rate_hz, offboard_loss_s=0.1,
    )  # fmt: skip
    v.emit_due()
    return v


def test_an_offboard_request_waits_briefly_for_the_first_setpoint():
    """Request first, setpoint 0.1 s later: ACCEPTED then; with no setpoint: DENIED after
    REQUEST_WAIT_S, with the reason after the ACK."""
    out: list = []
    v = _core(out)
    v.set_mode(MODE_OFFBOARD, v.plant.t_s, out.append)
    for _ in range(100):
        v.step()
    assert out[-1] != mavlink.MAV_RESULT_ACCEPTED and v.offboard.mode == MODE_MANUAL
    sp = v.mav.set_actuator_control_target_encode(0, 0, 1, 1, [0.0] * 8)
    v.on_message(sp, v.plant.t_s)
    assert mavlink.MAV_RESULT_ACCEPTED in out and v.offboard.mode == MODE_OFFBOARD
    out.clear()
    v = _core(out)
    v.set_mode(MODE_OFFBOARD, v.plant.t_s, out.append)
    for _ in range(300):
        v.step()
    i = out.index(mavlink.MAV_RESULT_DENIED)
    texts = [m.text for m in out[i:] if hasattr(m, "get_type") and m.get_type() == "STATUSTEXT"]
    assert "offboard refused: no setpoints" in texts
    assert v.counters.mode_refused == 1


def test_ftp_nak_wraps_the_sequence_and_reads_a_short_request() -> None:
    from qst_mav.vehicle.protocol import FTP_OP_NAK, FTP_PAYLOAD_LEN, ftp_nak

    nak = ftp_nak([0xFF, 0xFF, 3, 5], error=10)
    assert len(nak) == FTP_PAYLOAD_LEN and all(0 <= b <= 255 for b in nak)
    assert (nak[0], nak[1], nak[2], nak[3], nak[4], nak[5], nak[12]) == (
        0,
        0,
        3,
        FTP_OP_NAK,
        1,
        5,
        10,
    )
    assert ftp_nak([])[:6] == [1, 0, 0, FTP_OP_NAK, 1, 0]
