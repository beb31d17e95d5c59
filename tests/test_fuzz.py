"""The fuzz harness in CI (issue 15): a bounded sample of hostile packets at each component,
the generator's coverage, checks that each invariant check does catch a violation, and the
regression tests of what the fuzzer found.

About 10^5 packets per component (half with signing on, half off); the 10^6 run is the
command in docs/RELIABILITY.md.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest
from fuzz_gen import KINDS, MAX_TIMESTAMP, FuzzGenerator
from fuzz_links import (
    KEY,
    Violations,
    _log_check,
    controls_problem,
    fuzz_bridge,
    fuzz_daemon,
    fuzz_sitl,
    message_problem,
    voltages_problem,
)
from pymavlink.dialects.v20 import common as mavlink

from qst_mav.framing import StreamMAVLink
from qst_mav.signing import Signing, timestamp_now

PACKETS = 50_000  # per mode: 10^5 per component


def _assert_held(r: dict[str, Any]) -> None:
    assert r["packets"] == PACKETS
    assert r["message_types_sent"] == r["message_types_total"] == len(mavlink.mavlink_map)
    assert r["ok"], r["first_violations"]


# ---- the sample ------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("signed", [False, True])
def test_fuzz_daemon(signed: bool) -> None:
    r = fuzz_daemon(PACKETS, seed=15, signed=signed)
    _assert_held(r)
    assert r["commands_sent"] > 1000
    if signed:
        assert r["counters"]["rejected_unsigned"] > PACKETS // 10
        assert r["answered_while_armed"] >= PACKETS // 10 // 3 - 1


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("signed", [False, True])
def test_fuzz_bridge(signed: bool) -> None:
    r = fuzz_bridge(PACKETS, seed=15, signed=signed)
    _assert_held(r)
    assert r["counters"]["rx_bad"] > PACKETS // 10
    if signed:
        assert r["counters"]["commands_applied"] == r["genuine_commands"] + 1


@pytest.mark.slow
@pytest.mark.timeout(150)
@pytest.mark.parametrize("signed", [False, True])
def test_fuzz_sitl_over_udp(signed: bool, tmp_path: Path) -> None:
    r = fuzz_sitl(PACKETS, seed=15, signed=signed, tmp=tmp_path)
    _assert_held(r)
    assert r["log_rows"] > 100 and r["final_attitude_per_s"] >= 20
    c = r["counters"]
    assert c["bad_packets"] + c["truncated_packets"] > PACKETS // 10
    if signed:
        assert c["unsigned_rejected"] > PACKETS // 10


# ---- the generator ---------------------------------------------------------------------------


def test_the_generator_is_reproducible_and_covers_every_kind_and_type() -> None:
    a, b = FuzzGenerator(7), FuzzGenerator(7)
    for g in (a, b):
        g.capture(b"\xfd\x09" + bytes(20))
    pa = [a.packet() for _ in range(3000)]
    assert pa == [b.packet() for _ in range(3000)]
    assert pa != [FuzzGenerator(8).packet() for _ in range(3000)]
    assert set(a.counts) == set(KINDS)
    assert a.types_sent == set(mavlink.mavlink_map)
    assert not a.unencodable


def test_forged_frames_never_verify_with_the_real_key() -> None:
    g = FuzzGenerator(3)
    signing = Signing(KEY)
    stamps = set()
    for _ in range(300):
        f = bytearray(g.forged())
        assert f[0] == 0xFD and f[2] & 1  # MAVLink 2, signed
        stamps.add(int.from_bytes(f[-12:-6], "little"))
        assert not signing.check(f, f[5], f[6])
    assert {0, MAX_TIMESTAMP} <= stamps
    assert signing.counters.accepted == 0


# ---- each check catches what it is there for ---------------------------------------------------


def test_message_check_flags_nan_non_unit_quaternions_and_bad_frames() -> None:
    m = mavlink.MAVLink_attitude_quaternion_message(1, 1.0, 0, 0, 0, math.nan, math.nan, math.nan)
    assert message_problem(m) is None  # the rig's rates are "unknown" on purpose
    assert "|q|" in str(
        message_problem(mavlink.MAVLink_attitude_quaternion_message(1, 0.9, 0, 0, 0, 0, 0, 0))
    )
    sys_status = mavlink.MAVLink_actuator_control_target_message(1, 0, [math.inf] + [0.0] * 7)
    assert "controls" in str(message_problem(sys_status))
    assert message_problem(mavlink.MAVLink_bad_data(b"\xfd", "Bad prefix")) is not None
    imu = mavlink.MAVLink_highres_imu_message(1, *[math.nan] * 12, 0, 56)
    assert "xgyro" in str(message_problem(imu))


def test_output_checks_flag_nan_and_out_of_range() -> None:
    assert controls_problem(4000, (0.0, 1.0, -1.0)) is None
    for c in ((math.nan, 0.0, 0.0), (1.0001, 0.0, 0.0), (0.0, -math.inf, 0.0)):
        assert controls_problem(4000, c) is not None
    assert controls_problem(-1, (0.0, 0.0, 0.0)) is not None
    assert voltages_problem((1.0, -24.0, 0.0, 0.0), 24.0) is None
    assert voltages_problem((1.0, -24.1, 0.0, 0.0), 24.0) is not None
    assert voltages_problem((math.nan, 0.0, 0.0, 0.0), 24.0) is not None


def test_log_check_flags_arming_voltage_and_growing_torque(tmp_path: Path) -> None:
    from qst_mav.sitl.plant import LOG_COLUMNS

    def write(rows: list[dict[str, float]]) -> Path:
        p = tmp_path / "log.csv"
        lines = [",".join(LOG_COLUMNS)]
        lines += [",".join(str(r.get(c, 0.0)) for c in LOG_COLUMNS) for r in rows]
        p.write_text("\n".join(lines) + "\n")
        return p

    fading = [{"t_s": 0.1 * k, "tau_x_nm": 0.5**k} for k in range(10)]
    v = Violations()
    _log_check(write(fading), 0.25, True, v)
    assert not v.count
    for bad in ({"armed": 1}, {"v_left_v": 2.0}, {"tau_y_nm": 0.01}):
        v = Violations()
        _log_check(write([*fading, {"t_s": 1.5, **bad}]), 0.25, True, v)
        assert v.count, bad


def test_the_daemon_driver_catches_a_nan_command(monkeypatch: pytest.MonkeyPatch) -> None:
    from qst_mav.pipeline import ControlPipeline

    real = ControlPipeline.on_attitude

    def nan_out(self: ControlPipeline, sample: Any) -> Any:
        res = real(self, sample)
        return dataclasses.replace(res, controls=(math.nan, 0.0, 0.0))

    monkeypatch.setattr(ControlPipeline, "on_attitude", nan_out)
    r = fuzz_daemon(3000, seed=1, signed=True)
    assert r["violations"].get("commands_finite_in_range", 0) > 0


def test_the_drivers_catch_an_exception(monkeypatch: pytest.MonkeyPatch) -> None:
    from qst_mav.bridge.vehicle import BridgeVehicle
    from qst_mav.daemon import Daemon

    def boom(*a: Any) -> None:
        raise ValueError("boom")

    monkeypatch.setattr(Daemon, "tick", boom)
    monkeypatch.setattr(BridgeVehicle, "step", boom)
    for r in (fuzz_daemon(200, seed=1, signed=False), fuzz_bridge(200, seed=1, signed=False)):
        assert r["violations"].get("no_exception", 0) == 2 and not r["ok"]  # run, end


def test_the_bridge_driver_catches_voltages_beyond_the_limit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from qst_mav.allocation import QuanserMixer

    monkeypatch.setattr(QuanserMixer, "clip", lambda self, v: tuple(3.0 * x for x in v))
    r = fuzz_bridge(3000, seed=1, signed=True)
    assert r["violations"].get("voltages_finite_within_limits", 0) > 0


def test_the_bridge_driver_catches_output_while_disarmed(monkeypatch: pytest.MonkeyPatch) -> None:
    from qst_mav.bridge.vehicle import BridgeVehicle

    monkeypatch.setattr(BridgeVehicle, "disarm", lambda self, reason="": None)
    r = fuzz_bridge(3000, seed=1, signed=True)
    assert r["violations"].get("disarmed_stays_disarmed", 0) > 0


def test_the_sitl_driver_catches_a_vehicle_that_dies(monkeypatch: pytest.MonkeyPatch) -> None:
    import fuzz_links

    real = fuzz_links._sitl_fuzz

    def fuzz_then_kill(sitl: Any, *a: Any) -> int:
        n = real(sitl, *a)
        sitl.proc.kill()
        sitl.proc.wait(5.0)
        return n

    monkeypatch.setattr(fuzz_links, "_sitl_fuzz", fuzz_then_kill)
    r = fuzz_sitl(500, seed=1, signed=False)
    assert r["violations"].get("no_exit", 0) > 0 and not r["ok"]


# ---- what the fuzzer found -------------------------------------------------------------------


def _genuine(signed: bool = False) -> tuple[Any, bytes]:
    m = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if signed:
        m.signing.secret_key = KEY
        m.signing.sign_outgoing = True
        m.signing.timestamp = timestamp_now()
    cmd = m.command_long_encode(1, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, 0)
    return m, bytes(cmd.pack(m))


def _parsed(p: StreamMAVLink, data: bytes) -> list[str]:
    """The known messages parsed from ``data``. Bad data and ids no dialect knows (a false
    frame found inside a garbled one, whose CRC cannot be checked) are what receivers drop."""
    out = (m.get_type() for m in p.parse_buffer(data) or [])
    return [t for t in out if t != "BAD_DATA" and not t.startswith("UNKNOWN_")]


def test_a_false_header_with_undefined_flags_does_not_swallow_the_next_frame() -> None:
    """Found by the fuzzer: pymavlink rejects a MAVLink 2 header with undefined
    incompatibility flags after waiting for its claimed length, without decode(), so the
    rescan never happened; junk with a 0xFD in it lost the bridge 100 % of the commands."""
    _, arm = _genuine()
    p = StreamMAVLink(None)
    p.robust_parsing = True
    assert _parsed(p, bytes([0xFD, 40, 0x80]) + arm + bytes(60)) == ["COMMAND_LONG"]
    # also when the false frame ends the buffer exactly (pymavlink empties it then)
    p = StreamMAVLink(None)
    p.robust_parsing = True
    false = bytes([0xFD, len(arm) - 12, 0x80]) + bytes(9)
    assert _parsed(p, false + arm) == ["COMMAND_LONG"]


def test_a_signed_frame_cut_inside_its_signature_does_not_swallow_the_next_frame() -> None:
    """Found by the fuzzer: a signed frame truncated in its signature block keeps a good CRC;
    the next frame's first bytes complete the signature, which fails, and were skipped."""
    m, first = _genuine(signed=True)
    second = bytes(m.command_long_encode(1, 1, 400, 0, 0.0, 0, 0, 0, 0, 0, 0).pack(m))
    p = StreamMAVLink(None)
    p.robust_parsing = True
    Signing(KEY).install(p, sign_outgoing=False)
    assert _parsed(p, first[:-3] + second + bytes(300)) == ["COMMAND_LONG"]


def test_the_bridge_arms_after_junk_with_a_false_header() -> None:
    from fuzz_links import _BridgeRig

    v = Violations()
    rig = _BridgeRig(True, v)
    rig.bridge.on_bytes(bytes([0xFD, 200, 0x42, 7, 7, 7]), rig.clock())
    rig.genuine_armed = True
    rig.bridge.on_bytes(rig.command(400, 1.0) + bytes(250), rig.clock())
    assert [a.result for a in rig.acks if a.command == 400] == [0]
    assert rig.bridge.armed and not v.count
