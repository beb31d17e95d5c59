"""The bridge over a real (pseudo-terminal) serial line: the paced relay, the link budget as the
companion sees it at 115200 and 921600 baud, the watchdog, CRC rejection of line noise, and the
safe state on signals. A pymavlink serial connection plays the companion."""

import contextlib
import csv
import itertools
import math
import os
import select
import signal
import threading
import time

import pytest
from pymavlink import mavutil
from support import CONFIGS

from qst_mav.testing.bridge_pty import SimBridgePty
from qst_mav.testing.paced_relay import PacedRelay

CONFIG = str(CONFIGS / "quanser_3dof.toml")


# ---- the relay on its own ------------------------------------------------------------------


def _open_raw(path: str) -> int:
    return os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)


def _push(fd_in: int, fd_out: int, data: bytes, timeout_s: float) -> tuple[bytes, float]:
    """Write data into one end and read the other until all of it is back; (bytes, seconds)."""
    got = bytearray()
    sent = 0
    t0 = time.monotonic()
    end = t0 + timeout_s
    while len(got) < len(data) and time.monotonic() < end:
        w = [fd_in] if sent < len(data) else []
        r, wr, _ = select.select([fd_out], w, [], 0.05)
        if wr:
            with contextlib.suppress(BlockingIOError):
                sent += os.write(fd_in, data[sent : sent + 1024])
        if r:
            got += os.read(fd_out, 65536)
    return bytes(got), time.monotonic() - t0


@pytest.fixture
def relay_factory():
    made: list[tuple[PacedRelay, threading.Thread, list[int]]] = []

    def make(baud: int, **kw) -> tuple[PacedRelay, int, int]:
        relay = PacedRelay(baud, **kw)
        th = threading.Thread(target=relay.run, daemon=True)
        th.start()
        a, b = _open_raw(relay.a_path), _open_raw(relay.b_path)
        made.append((relay, th, [a, b]))
        return relay, a, b

    yield make
    for relay, th, fds in made:
        relay.stop_requested = True
        th.join(2.0)
        for fd in fds:
            os.close(fd)
        relay.close()


@pytest.mark.timeout(20)
def test_relay_takes_the_wire_time_of_the_baud_rate(relay_factory):
    """2304 bytes are 0.2 s of line at 115200 baud and 25 ms at 921600: the relay never delivers
    faster than the line, and the faster line is faster."""
    data = bytes(range(256)) * 9
    _, a, b = relay_factory(115200)
    got, slow_s = _push(a, b, data, 5.0)
    assert got == data
    assert slow_s >= 0.95 * len(data) * 10 / 115200
    _, a, b = relay_factory(921600)
    got, fast_s = _push(b, a, data, 5.0)  # and the other direction
    assert got == data
    assert fast_s >= 0.95 * len(data) * 10 / 921600
    assert fast_s < slow_s / 2


@pytest.mark.timeout(20)
def test_relay_noise_flips_bits_as_configured(relay_factory):
    data = bytes(range(256)) * 40  # 10240 bytes
    relay, a, b = relay_factory(921600, noise=0.01, seed=3)
    got, _ = _push(a, b, data, 10.0)
    assert len(got) == len(data)
    diffs = [(x ^ y) for x, y in zip(got, data, strict=True) if x != y]
    assert len(diffs) == relay.down.corrupted
    assert all(bin(d).count("1") == 1 for d in diffs)  # one bit per corrupted byte
    expected = 0.01 * len(data)
    assert abs(len(diffs) - expected) < 4 * math.sqrt(expected)  # binomial, 4 sigma


# ---- the bridge and a companion on the far end -----------------------------------------------


class Companion:
    """pymavlink's serial connection on the relay's B side."""

    def __init__(self, bridge: SimBridgePty) -> None:
        self.conn = mavutil.mavlink_connection(
            bridge.connection_string, source_system=255, source_component=191
        )
        self.mav = self.conn.mav
        self.texts: list[str] = []

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(18, 8, 0, 0, 4)

    def command(self, cmd: int, p1: float = 0.0, p2: float = 0.0, timeout_s: float = 3.0):
        self.mav.command_long_send(1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = self.conn.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.2)
            if m is None:
                continue
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
            elif m.command == cmd:
                return m
        raise AssertionError(f"no COMMAND_ACK for {cmd} in {timeout_s} s")

    def set_param(self, name: str, value: float, timeout_s: float = 3.0):
        """PARAM_SET; the PARAM_VALUE that answers it."""
        self.mav.param_set_send(1, 1, name.encode(), value, 9)  # MAV_PARAM_TYPE_REAL32
        m = self.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=timeout_s)
        assert m is not None, f"no PARAM_VALUE for {name}"
        return m

    def collect(self, seconds: float, answer=None) -> list:
        """ATTITUDE_QUATERNION samples for ``seconds``; ``answer(sample)`` -> controls or None."""
        out = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.conn.recv_match(
                type=["ATTITUDE_QUATERNION", "STATUSTEXT"], blocking=True, timeout=0.1
            )
            if m is None:
                continue
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
                continue
            out.append(m)
            if answer is not None:
                c = answer(m)
                if c is not None:
                    self.mav.set_actuator_control_target_send(
                        m.time_boot_ms * 1000, 0, 1, 1, [*c, 0.0, 0, 0, 0, 0]
                    )
        return out

    def close(self) -> None:
        self.conn.close()


def _rate_hz(samples: list) -> float:
    """The stream's paced rate from the vehicle's own time stamps (robust to reading hiccups):
    the mean interval, leaving out the ones over 1.5x the median, the slots the bridge lost to
    the host's scheduling (a loaded machine woke it late: 237 Hz over all intervals) rather
    than to its pacing or the link budget, which every interval shows."""
    t = [m.time_boot_ms for m in samples]
    gaps = sorted(b - a for a, b in itertools.pairwise(t))
    paced = [g for g in gaps if g <= 1.5 * gaps[len(gaps) // 2]]
    assert len(paced) >= 0.8 * len(gaps), f"{len(gaps) - len(paced)} of {len(gaps)} slots lost"
    return 1000.0 * len(paced) / sum(paced)


@pytest.mark.slow
@pytest.mark.timeout(30)
@pytest.mark.parametrize("baud", [115200, 921600])
def test_the_link_budget_as_the_companion_sees_it(baud):
    """The companion asks for 250 Hz. At 921600 it gets 250 Hz; at 115200 the bridge grants
    what fits (the downlink and the uplink with the companion's own traffic), streams at that
    rate and says so in STATUSTEXT; nothing is dropped on the way."""
    with SimBridgePty(CONFIG, baud) as bridge:
        comp = Companion(bridge)
        try:
            comp.heartbeat()
            ack = comp.command(511, 31, 4000)  # ATTITUDE_QUATERNION at 250 Hz
            assert ack.result == 0
            comp.collect(0.3)  # let the new schedule settle
            samples = comp.collect(2.0)
        finally:
            comp.close()
    rate = _rate_hz(samples)
    reduced = [t for t in comp.texts if t.startswith(f"link {baud}: ATTITUDE_QUATERNION 250->")]
    if baud == 921600:
        assert rate == pytest.approx(250.0, rel=0.05)
        assert reduced == []
    else:
        assert reduced, comp.texts
        granted = float(reduced[-1].split("->")[1].split()[0])
        assert 50.0 < granted < 150.0
        assert rate == pytest.approx(granted, rel=0.05)
        budget_line = bridge.wait_for_line("reduced to fit", 0.1)
        assert budget_line is not None and "115200" in budget_line
    assert bridge.bridge_stats["tx_dropped"] == 0
    assert bridge.relay_stats["down_overrun"] == 0
    assert bridge.bridge_rc == 0


def _ground_truth(path) -> list[dict[str, float]]:
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


# The watchdog's own exactness (the safe state at exactly watchdog_s) is tested with a fake clock
# in tests/test_bridge_vehicle.py. Here, over a real line and two processes on a loaded machine,
# the watchdog is set to PTY_WATCHDOG_S through the parameter protocol so that an ordinary pause
# of either process while the companion is answering cannot trip it, and the cut may come late
# by a scheduling delay (PTY_LATE_S), never early.
PTY_WATCHDOG_S = 0.3
PTY_LATE_S = 0.2


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_watchdog_stops_the_motors_when_the_commands_stop(tmp_path):
    """Arm, answer every sample for 1 s, then go silent: the plant's motor voltages (its own
    ground-truth log, 1 ms steps) fall to 0 V no sooner than the watchdog after the last
    command, and stay there."""
    log = tmp_path / "truth.csv"
    with SimBridgePty(CONFIG, 921600, bridge_args=["--log", str(log)]) as bridge:
        comp = Companion(bridge)
        try:
            comp.heartbeat()
            got = comp.set_param("COM_OF_LOSS_T", PTY_WATCHDOG_S)
            assert got.param_value == pytest.approx(PTY_WATCHDOG_S)
            assert comp.command(400, 1.0).result == 0
            k = [0]

            def answer(m):
                k[0] += 1
                return (0.05 * math.sin(0.1 * k[0]), 0.05, 0.0)  # a new voltage each command

            comp.collect(1.0, answer)
            comp.collect(PTY_WATCHDOG_S + PTY_LATE_S + 0.5)
        finally:
            comp.close()
        assert bridge.wait_for_line("watchdog", 2.0) is not None
    rows = _ground_truth(log)
    volts = [
        (r["t_s"], (r["v_front_v"], r["v_back_v"], r["v_left_v"], r["v_right_v"])) for r in rows
    ]
    driven = [i for i, (_, v) in enumerate(volts) if any(x != 0.0 for x in v)]
    assert driven, "the motors were never driven"
    last_driven = driven[-1]
    t_zero = volts[last_driven + 1][0]
    # The last command is the last change of voltage before the cut.
    i = last_driven
    while i > 0 and volts[i - 1][1] == volts[last_driven][1]:
        i -= 1
    t_last_cmd = volts[i][0]
    gap = t_zero - t_last_cmd
    assert PTY_WATCHDOG_S - 0.003 <= gap <= PTY_WATCHDOG_S + PTY_LATE_S
    assert all(v == (0.0, 0.0, 0.0, 0.0) for _, v in volts[last_driven + 1 :])
    assert bridge.bridge_stats["watchdog_trips"] == 1


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_line_noise_is_rejected_by_the_crc_and_the_loop_carries_on():
    """One byte in 500 corrupted each way: both ends drop the damaged frames (CRC), the good
    ones keep the motors driven, the watchdog never trips."""
    with SimBridgePty(CONFIG, 921600, noise=2e-3, seed=7) as bridge:
        comp = Companion(bridge)
        try:
            comp.heartbeat()
            for _ in range(5):  # the ARM command itself may be hit by the noise
                try:
                    if comp.command(400, 1.0, timeout_s=0.5).result == 0:
                        break
                except AssertionError:
                    continue
            sent = [0]

            def answer(m):
                sent[0] += 1
                return (0.02, 0.0, 0.0)

            samples = comp.collect(2.0, answer)
            bad_here = comp.mav.total_receive_errors
        finally:
            comp.close()
    s, r = bridge.bridge_stats, bridge.relay_stats
    assert r["down_corrupted"] > 0 and r["up_corrupted"] > 0
    assert bad_here > 0  # the companion's parser rejected damaged telemetry
    assert s["rx_bad"] > 0  # and the bridge's damaged commands
    assert s["commands_applied"] >= 0.8 * sent[0]
    assert s["watchdog_trips"] == 0 and s["commands_rejected"] == 0
    assert _rate_hz(samples) == pytest.approx(250.0, rel=0.1)
    for m in samples:  # nothing damaged got through as a sample
        assert abs(m.q1**2 + m.q2**2 + m.q3**2 + m.q4**2 - 1.0) < 1e-5


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_sigint_puts_the_motors_in_the_safe_state(tmp_path):
    log = tmp_path / "truth.csv"
    bridge = SimBridgePty(CONFIG, 921600, bridge_args=["--log", str(log)]).start()
    try:
        comp = Companion(bridge)
        try:
            comp.heartbeat()
            assert comp.command(400, 1.0).result == 0
            comp.collect(0.3, lambda m: (0.0, 0.3, 0.0))
            proc = bridge._bridge.proc  # type: ignore[union-attr]
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(5.0)
            comp.collect(0.2)
        finally:
            comp.close()
    finally:
        bridge.stop()
    assert rc == 0
    assert any("SIGINT" in t and "motors off" in t for t in comp.texts), comp.texts
    rows = _ground_truth(log)
    assert any(r["v_front_v"] != 0.0 for r in rows)
    last = rows[-1]
    assert (last["v_front_v"], last["v_back_v"], last["v_left_v"], last["v_right_v"]) == (
        0,
        0,
        0,
        0,
    )
    assert last["armed"] == 0
