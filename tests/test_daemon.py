"""The daemon's loop and failsafes with a fake link and a fake clock (no sockets, no sleeps)."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from support import CONFIGS
from support import FakeNsClock as FakeClock

from qst_mav import config, quat
from qst_mav.control.factory import reference_from_config
from qst_mav.daemon import (
    CSV_COLUMNS,
    SUMMARY_KEYS,
    Daemon,
    DaemonOptions,
    LatencyHistogram,
    StaleMonitor,
    VehicleClock,
)
from qst_mav.link import (
    MAV_STATE_ACTIVE,
    MAV_STATE_BOOT,
    AttitudeTarget,
    LinkStats,
    TimesyncReply,
    VehicleHeartbeat,
)
from qst_mav.pipeline import ControlPipeline
from qst_mav.samples import AttitudeSample

CFG = config.load(str(CONFIGS / "quanser_3dof.toml"))
MS = 1_000_000
PERIOD_NS = 4 * MS  # 250 Hz


@pytest.fixture(autouse=True)
def _restore_logging():
    """``qst-mav run`` points the qst_mav logger at stdout; give it back after each test."""
    import logging

    yield
    lg = logging.getLogger("qst_mav")
    lg.handlers[:] = []
    lg.propagate = True


class FakeLink:
    """Records what the daemon sends; ``poll`` hands out scripted batches."""

    name = "fake"
    target_system = 1
    target_component = 1
    handoff_ns = 0

    def __init__(self, clock: FakeClock, send_cost_ns: int = 0) -> None:
        self.clock = clock
        self.send_cost_ns = send_cost_ns
        self.controls: list[tuple[int, tuple[float, float, float]]] = []
        self.heartbeats: list[tuple[int, int]] = []
        self.timesyncs: list[int] = []
        self.debug: list[tuple[int, int, float]] = []
        self.script: list[list[tuple[int, object]]] = []
        self.closed = False
        self.on_poll = None

    def send_controls(self, time_usec: int, controls) -> None:  # type: ignore[no-untyped-def]
        self.clock.advance(self.send_cost_ns)
        self.handoff_ns = self.clock()
        assert all(math.isfinite(c) for c in controls), "a NaN went out"
        self.controls.append((time_usec, tuple(controls)))

    def send_heartbeat(self, system_status: int) -> None:
        self.heartbeats.append((self.clock(), system_status))

    def send_timesync(self, ts1_ns: int) -> None:
        self.timesyncs.append(ts1_ns)

    def send_debug(self, time_usec, s, integral, z, sat_mask, error_deg) -> None:  # type: ignore[no-untyped-def]
        self.debug.append((time_usec, sat_mask, error_deg))

    def poll(self, timeout_s: float) -> list[tuple[int, object]]:
        if self.on_poll is not None:
            self.on_poll(self)
        if self.script:
            return self.script.pop(0)
        self.clock.advance(int(timeout_s * 1e9))
        return []

    def set_wakeup_fd(self, fd: int) -> None: ...

    def stats(self) -> LinkStats:
        return LinkStats(0, len(self.controls), 0, 0)

    def flush(self) -> None: ...

    def close(self) -> None:
        self.closed = True

    def begin_control(self, time_usec: int) -> None: ...


def _daemon(tmp_path: Path | None = None, cfg=CFG, send_cost_ns=0, **opts):  # type: ignore[no-untyped-def]
    clock = FakeClock()
    link = FakeLink(clock, send_cost_ns)
    pipe = ControlPipeline.from_config(cfg, reference_from_config("hold", cfg))
    d = Daemon(
        cfg,
        link,
        pipe,
        DaemonOptions(log_dir=tmp_path, handshake=False, **opts),
        clock_ns=clock,
    )
    d.armed = True
    return d, link, clock


Q0 = quat.normalize((0.96, 0.2, 0.2, -0.1))


def _feed(d: Daemon, clock: FakeClock, n: int, t0_s: float, q=Q0, tick=True) -> float:  # type: ignore[no-untyped-def]
    """n samples at 250 Hz of vehicle time from t0_s, one per 4 ms of our clock."""
    t = t0_s
    for _ in range(n):
        d.process([(clock(), AttitudeSample(t, q))])
        if tick:
            d.tick(clock())
        clock.advance(PERIOD_NS)
        t = round(t + 0.004, 6)
    return t


def test_each_sample_is_answered_with_its_own_vehicle_time():
    d, link, clock = _daemon()
    _feed(d, clock, 10, 5.0)
    assert [u for u, _ in link.controls] == [5_000_000 + 4000 * k for k in range(10)]
    assert d.counters.cycles == 10 and d.counters.rejected == 0
    # large error from the paper's start: the controller pushes, within -1..1
    assert all(-1.0 <= c <= 1.0 for _, cs in link.controls for c in cs)
    assert any(abs(c) > 0.1 for c in link.controls[-1][1])


def test_stale_telemetry_zero_torque_no_heartbeat_then_clean_resume():
    d, link, clock = _daemon()
    t = _feed(d, clock, 50, 1.0)
    assert d.healthy and link.heartbeats[-1][1] == MAV_STATE_ACTIVE
    n_ctl, n_hb = len(link.controls), len(link.heartbeats)
    timeout_ns = int(CFG.stale_timeout_s() * 1e9)
    assert timeout_ns == 16 * MS  # 4 periods at 250 Hz
    # silence: nothing stale until the timeout has passed
    clock.advance(timeout_ns - PERIOD_NS - MS)
    d.tick(clock())
    assert d.stale.events == 0 and len(link.controls) == n_ctl
    clock.advance(2 * MS)
    d.tick(clock())
    assert d.stale.events == 1 and not d.healthy
    assert link.controls[-1][1] == (0.0, 0.0, 0.0)
    assert link.controls[-1][0] >= round((t - 0.004) * 1e6)  # stamped in vehicle time
    # two seconds of silence: zeros repeated at 10 Hz, no heartbeat at all
    for _ in range(200):
        d.tick(clock.advance(10 * MS))
    zeros = link.controls[n_ctl:]
    assert 19 <= len(zeros) <= 22 and all(c == (0.0, 0.0, 0.0) for _, c in zeros)
    assert len(link.heartbeats) == n_hb
    assert d.pipeline.controller.integral == (0.0, 0.0, 0.0)
    # data returns: control resumes from a fresh state, heartbeat claims health again
    _feed(d, clock, 5, t + 2.0)
    assert d.stale.events == 1 and d.healthy
    assert link.controls[-1][0] == round((t + 2.0 + 4 * 0.004) * 1e6)
    assert any(abs(c) > 0.0 for c in link.controls[-1][1])
    d.tick(clock.advance(1000 * MS))
    assert link.heartbeats[-1][1] == MAV_STATE_ACTIVE and len(link.heartbeats) > n_hb


def test_heartbeat_boot_before_data_and_one_hertz():
    d, link, clock = _daemon()
    d.tick(clock())
    assert link.heartbeats == [(clock(), MAV_STATE_BOOT)]
    _feed(d, clock, 500, 1.0)  # 2 s
    states = [s for _, s in link.heartbeats]
    assert states[0] == MAV_STATE_BOOT and set(states[1:]) == {MAV_STATE_ACTIVE}
    # the first ACTIVE one as soon as the estimate is healthy, then 1 Hz
    times = [t for t, s in link.heartbeats if s == MAV_STATE_ACTIVE]
    assert times[0] - link.heartbeats[0][0] < 0.2e9
    assert len(times) == 2 and abs((times[1] - times[0]) - 1e9) <= PERIOD_NS
    assert len(link.timesyncs) in (2, 3)


@pytest.mark.parametrize(
    "bad",
    [
        (math.nan, 0.0, 0.0, 0.0),
        (1.0, math.nan, 0.0, 0.0),
        (1.05, 0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0, 0.0),
    ],
)
def test_invalid_quaternion_rejected_counted_and_last_command_repeated(bad):
    d, link, clock = _daemon()
    t = _feed(d, clock, 20, 1.0)
    last = link.controls[-1][1]
    d.process([(clock(), AttitudeSample(t, bad))])
    assert d.counters.rejected == 1 and d.counters.cycles == 20
    assert link.controls[-1] == (round(t * 1e6), last)  # finite: the last command again
    _feed(d, clock, 3, round(t + 0.004, 6))
    assert d.counters.cycles == 23 and d.counters.rejected == 1


def test_backwards_and_repeated_time():
    d, link, clock = _daemon()
    t = _feed(d, clock, 20, 1.0)
    n = len(link.controls)
    d.process([(clock(), AttitudeSample(t - 0.1, Q0))])  # backwards: nothing goes out
    assert d.counters.rejected == 1 and len(link.controls) == n
    d.process([(clock(), AttitudeSample(round(t - 0.004, 6), Q0))])  # a resent sample
    assert d.counters.rejected == 2 and len(link.controls) == n + 1
    assert link.controls[-1][0] == link.controls[-2][0]  # answered again, same stamp
    assert d.rejected_by_reason == {"backwards": 1, "duplicate": 1}


def test_nan_time_is_rejected_and_not_answered():
    d, link, clock = _daemon()
    _feed(d, clock, 5, 1.0)
    n = len(link.controls)
    d.process([(clock(), AttitudeSample(math.nan, Q0))])
    assert d.counters.rejected == 1 and len(link.controls) == n


def test_disarmed_no_commands_integral_reset_then_rearm():
    d, link, clock = _daemon()
    q_small = quat.from_euler(math.radians(2.0), math.radians(-1.0), 0.0)  # not saturated
    t = _feed(d, clock, 100, 1.0, q=q_small)
    assert any(abs(v) > 0 for v in d.pipeline.controller.integral)
    d.process([(clock(), VehicleHeartbeat(1, 1, 2, 0, armed=False))])
    assert not d.armed and d.pipeline.controller.integral == (0.0, 0.0, 0.0)
    n = len(link.controls)
    t = _feed(d, clock, 100, t)
    assert len(link.controls) == n  # no commands while disarmed
    assert d.pipeline.controller.integral == (0.0, 0.0, 0.0)
    assert d.healthy  # still estimating
    # a heartbeat from another component does not arm us
    d.process([(clock(), VehicleHeartbeat(1, 2, 2, 0, armed=True))])
    assert not d.armed
    d.process([(clock(), VehicleHeartbeat(1, 1, 2, 0, armed=True))])
    assert d.armed
    # on arming, the pending sample is answered (a lockstep vehicle waits for it) with zero
    assert link.controls[-1] == (round((t - 0.004) * 1e6), (0.0, 0.0, 0.0))
    _feed(d, clock, 1, t)
    st_ = d.pipeline.last.status
    k2 = CFG.controller.k2
    # one step of integral after the reset: at most k2 * dt per axis
    assert all(
        abs(v) <= k + 1e-9 for v, k in zip(st_.integral, (x * 0.004 for x in k2), strict=True)
    )


def test_superseded_samples_update_the_estimate_only():
    d, link, clock = _daemon()
    _feed(d, clock, 5, 1.0)
    # a burst: three samples arriving together; the newest answered at once is not a miss
    batch = [(clock(), AttitudeSample(t, Q0)) for t in (1.020, 1.024, 1.028)]
    d.process(batch)
    assert link.controls[-1][0] == 1_028_000
    assert d.counters.cycles == 6 and d.counters.superseded == 2 and d.counters.deadline_misses == 0
    assert d.counters.rejected == 0
    # a stall of ours: samples that waited longer than a period before the answer went out
    now = clock.advance(20 * MS)
    batch = [(now - 12 * MS, AttitudeSample(1.032, Q0)), (now - 8 * MS, AttitudeSample(1.036, Q0))]
    batch.append((now - 1 * MS, AttitudeSample(1.040, Q0)))
    d.process(batch)
    assert d.counters.superseded == 4 and d.counters.deadline_misses == 2


def test_slow_cycles_are_deadline_misses_and_in_the_latency_percentiles():
    d, _, clock = _daemon(send_cost_ns=5 * MS)  # a send that takes longer than a period
    _feed(d, clock, 10, 1.0)
    s = d.summary()
    assert s["deadline_misses"] == 10
    assert s["latency_us_p50"] == pytest.approx(5000.0, abs=1.0)


def test_attitude_target_takes_over_while_it_arrives():
    d, _, clock = _daemon()
    t = _feed(d, clock, 5, 1.0)
    q_d = quat.from_euler(math.radians(10), 0.0, 0.0)
    for k in range(50):
        d.process([(clock(), AttitudeTarget(q_d, (0.0, 0.0, 0.0), 0))])
        t = _feed(d, clock, 1, t)
        if k == 0:
            assert d.override.active
    assert d.pipeline.last.ref.q_d == pytest.approx(q_d)
    # silence for longer than link.attitude_target_timeout_s: back to the configured hold
    t = _feed(d, clock, int(CFG.link.attitude_target_timeout_s / 0.004) + 2, t)
    assert not d.override.active
    assert d.pipeline.last.ref.q_d == quat.IDENTITY
    # a malformed target is rejected, not used
    d.process([(clock(), AttitudeTarget((math.nan, 0, 0, 0), (0.0, 0.0, 0.0), 0))])
    assert not d.override.active and d.rejected_by_reason["attitude-target"] == 1


def test_vehicle_time_counts_vehicle_time_and_summary_is_exact(tmp_path):
    d, link, clock = _daemon(tmp_path, vehicle_time_s=1.0)
    link.on_poll = lambda lk: lk.script.append(
        [(clock(), AttitudeSample(round(2.0 + 0.004 * len(lk.controls), 6), Q0))]
    )
    summary = d.run()
    assert tuple(summary) == SUMMARY_KEYS
    assert summary["cycles"] == 251  # t = 2.000 .. 3.000 inclusive
    assert summary["vehicle_time_s"] == pytest.approx(1.0)
    assert summary["duration_s"] == 0.0  # the fake clock did not move
    assert summary["rejected_samples"] == 0 and summary["stale_events"] == 0
    json.dumps(summary, allow_nan=False)
    # shut down: a zero command answering the last sample, logs flushed, link closed
    assert link.controls[-1] == (3_000_000, (0.0, 0.0, 0.0))
    assert link.closed
    with open(tmp_path / "cycles.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) - 1 == summary["cycles"]
    first = dict(zip(CSV_COLUMNS, rows[1], strict=True))
    assert float(first["t_s"]) == pytest.approx(2.0)
    q = [float(first[k]) for k in ("q_w", "q_x", "q_y", "q_z")]
    assert quat.angle_between(tuple(q), Q0) < 1e-6
    assert float(first["error_deg"]) == pytest.approx(
        math.degrees(quat.angle_between(Q0, quat.IDENTITY)), abs=1e-3
    )
    assert summary["final_error_est_deg"] == pytest.approx(
        float(rows[-1][CSV_COLUMNS.index("error_deg")]), rel=1e-5
    )


def test_stop_request_exits_with_a_zero_command():
    d, link, clock = _daemon()

    def poll(lk: FakeLink) -> None:
        n = len(lk.controls)
        if n >= 30:
            d.stop_requested = True  # what the SIGINT/SIGTERM handler does
            lk.script.append([])  # the signal ends the wait early
            return
        lk.script.append([(clock(), AttitudeSample(round(1.0 + 0.004 * n, 6), Q0))])

    link.on_poll = poll
    summary = d.run()
    assert link.controls[-1][1] == (0.0, 0.0, 0.0)
    assert link.controls[-1][0] == link.controls[-2][0]  # answers the last sample
    assert summary["cycles"] == 30


def test_debug_outputs_at_the_configured_rate():
    d, link, clock = _daemon()
    _feed(d, clock, 250, 1.0)  # 1 s
    assert len(link.debug) == pytest.approx(CFG.link.debug_rate_hz, abs=1)
    assert all(0 <= mask <= 7 for _, mask, _ in link.debug)


def test_timesync_gives_the_vehicle_clock():
    vc = VehicleClock()
    now = 5 * 10**9
    # vehicle clock = ours + 2 s; 1 ms round trip
    vc.on_timesync(TimesyncReply(tc1_ns=now - 500_000 + 2 * 10**9, ts1_ns=now - 10**6), now)
    assert vc.now_us(now) == pytest.approx((now + 2 * 10**9) / 1000, abs=1)
    # a reply with a longer round trip does not replace a better one
    vc.on_timesync(TimesyncReply(tc1_ns=now + 3 * 10**9, ts1_ns=now - 10**8), now)
    assert vc.now_us(now) == pytest.approx((now + 2 * 10**9) / 1000, abs=1)
    # never before the last sample
    vc.on_sample(10**12, now)
    assert vc.now_us(now) == 10**12


def test_vehicle_clock_without_timesync_extrapolates_from_samples():
    vc = VehicleClock()
    vc.on_sample(3_000_000, 10**9)
    assert vc.now_us(10**9 + 50 * MS) == 3_050_000


def test_stale_monitor_edges():
    m = StaleMonitor(16 * MS)
    assert not m.check(10**9)  # nothing before the first sample
    m.on_valid(0)
    assert not m.check(16 * MS) and m.check(16 * MS + 1) and not m.check(10**9)
    assert m.events == 1 and m.on_valid(10**9) and not m.stale


def test_stale_timeout_adapts_to_the_rate_the_vehicle_delivers():
    # Asked 250 Hz (16 ms = 4 periods), granted 99 Hz: samples 10.1 ms apart must not trip it.
    m = StaleMonitor(16 * MS, adaptive=True)
    t = 0
    for _ in range(200):
        m.on_valid(t)
        assert not m.check(t + int(10.1 * MS))
        t += int(10.1 * MS)
    assert m.timeout_ns == pytest.approx(4 * 10.1 * MS, rel=0.02)
    assert m.check(t - int(10.1 * MS) + int(41 * MS))  # four delivered periods: stale
    # Never below the requested four periods, never above ten times that.
    fast = StaleMonitor(16 * MS, adaptive=True)
    slow = StaleMonitor(16 * MS, adaptive=True)
    for i in range(500):
        fast.on_valid(i * MS)
        slow.on_valid(i * 1000 * MS)
    assert fast.timeout_ns == 16 * MS and slow.timeout_ns == 160 * MS
    # A fixed timeout (configured explicitly) does not move.
    fixed = StaleMonitor(16 * MS)
    for i in range(100):
        fixed.on_valid(i * 10 * MS)
    assert fixed.timeout_ns == 16 * MS


@given(
    st.lists(st.integers(-(10**12), 200_000), min_size=1, max_size=300),
    st.sampled_from([50.0, 99.0]),
)
def test_latency_histogram_percentiles_match_numpy(values, p):
    # Negative latencies (receive and send stamped by clocks that disagree: a fuzz run's fake
    # clock against the link's monotonic one on a host up less than its 1000 s crashed here)
    # count as 0.
    h = LatencyHistogram(max_us=100_000)
    for v in values:
        h.add(v)
    want = float(np.percentile(np.clip(values, 0, 100_000), p, method="inverted_cdf"))
    assert h.percentile(p) == want


def test_summary_without_cycles_is_valid_json():
    d, _, _ = _daemon()
    s = d.summary()
    assert s["latency_us_p50"] is None and s["final_error_est_deg"] is None
    json.dumps(s, allow_nan=False)


def test_deadline_config_overrides_the_period():
    cfg = replace(CFG, failsafe=replace(CFG.failsafe, deadline_s=0.010))
    d, _, clock = _daemon(cfg=cfg, send_cost_ns=5 * MS)
    _feed(d, clock, 4, 1.0)
    assert d.counters.deadline_misses == 0


def test_systemd_unit_runs_a_valid_command_line():
    import shlex

    from qst_mav.cli import build_parser

    unit = (Path(__file__).resolve().parent.parent / "deploy" / "qst-mav.service").read_text()
    line = unit.split("ExecStart=", 1)[1].split("\n# ", 1)[0]
    cmd = line.replace("\\\n", " ")
    inner = shlex.split(cmd)[2]  # /bin/sh -c '<this>'
    argv = shlex.split(inner.replace("$(date +%%Y%%m%%d-%%H%%M%%S)", "20260101-000000"))
    assert argv[0] == "exec" and argv[1].endswith("/qst-mav") and argv[2] == "run"
    args = build_parser("run").parse_args(argv[2:])
    assert args.config == "/etc/qst-mav/qst-mav.toml" and args.rt_priority == 50
    assert args.cpu == 1 and args.log.startswith("/var/lib/qst-mav/logs/")
    assert "KillSignal=SIGTERM" in unit and "Restart=on-failure" in unit


def test_cpu_pinning_error_is_clear(capsys):
    from qst_mav.cli import main

    cfg = Path(__file__).resolve().parent.parent / "configs" / "quanser_3dof.toml"
    assert main(["run", "--config", str(cfg), "--cpu", "4096"]) == 1
    err = capsys.readouterr().err
    assert "--cpu 4096: cannot pin to that CPU" in err and "Traceback" not in err


def test_samples_from_before_arming_are_answered_but_not_timed():
    d, link, clock = _daemon()
    d.armed = False
    old_rx = clock()
    clock.advance(50 * MS)  # e.g. the --arm handshake
    d.set_armed(True, "test")
    d.process([(old_rx, AttitudeSample(1.0, Q0))])
    assert link.controls[-1][0] == 1_000_000  # answered (a lockstep vehicle waits for it)
    assert d.counters.deadline_misses == 0 and d.answerer.hist.count == 0 and d.counters.cycles == 1
    _feed(d, clock, 3, 1.004)
    assert d.answerer.hist.count == 3


def test_duration_is_the_daemons_clock_and_ends_when_the_vehicle_has_gone(tmp_path):
    d, _link, clock = _daemon(tmp_path, duration_s=1.0)
    t = _feed(d, clock, 100, 7.0)  # 0.4 s of samples, then the vehicle goes silent
    summary = d.run()  # the loop only waits now: --duration ends it on our clock
    assert summary["duration_s"] == pytest.approx(0.396)
    assert summary["vehicle_time_s"] == pytest.approx(0.396)
    assert clock() >= 1.0e9 and t > 7.0


def test_a_sample_stamped_far_ahead_is_rejected_and_does_not_end_the_run(tmp_path):
    d, link, clock = _daemon(tmp_path, vehicle_time_s=2.0)
    t = _feed(d, clock, 50, 3.0)
    n = len(link.controls)
    d.process([(clock(), AttitudeSample(t + 10_000.0, Q0))])
    assert d.rejected_by_reason == {"time-jump": 1}
    assert len(link.controls) == n  # not answered: its stamp would run ahead of the vehicle
    assert not d.stop_requested
    _feed(d, clock, 50, t)
    assert d.times.vehicle_time_s == pytest.approx(0.396, abs=1e-6) and not d.stop_requested
    assert d.answerer.last_stamp_us < (t + 1.0) * 1e6


def test_vehicle_restart_keeps_the_durations_right(tmp_path):
    d, _link, clock = _daemon(tmp_path)
    _feed(d, clock, 100, 50.0)
    clock.advance(int(0.1e9))
    d.tick(clock())  # stale: the vehicle went away
    _feed(d, clock, 100, 0.5)  # back, with its clock restarted
    s = d.summary()
    assert s["vehicle_time_s"] == pytest.approx(2 * 0.396)
    assert s["duration_s"] > 0.8


Q_NEAR = quat.from_euler(0.03, -0.02, 0.01)  # near level: the controller is not saturated


class _Spy:
    """Counts the pipeline's resets and records the torques the estimator is told."""

    def __init__(self, d: Daemon) -> None:
        self.estimator_resets = 0
        self.controller_resets = 0
        self.told: list[tuple[tuple[float, float, float], float]] = []
        est, ctl = d.pipeline.estimator, d.pipeline.controller
        est_reset, ctl_reset = est.reset, ctl.reset
        tell = d.pipeline._command_torque

        def on_est_reset() -> None:
            self.estimator_resets += 1
            est_reset()

        def on_ctl_reset() -> None:
            self.controller_resets += 1
            ctl_reset()

        def on_tell(tau, t_s) -> None:  # type: ignore[no-untyped-def]
            self.told.append((tuple(tau), t_s))
            tell(tau, t_s)

        est.reset, ctl.reset = on_est_reset, on_ctl_reset
        d.pipeline._command_torque = on_tell


def test_a_30_ms_gap_coasts_zero_torque_and_keeps_estimator_and_controller():
    """Through MAVProxy a 25.8 ms gap reset estimator and controller mid-flight. Now: zero
    torque from the stale timeout on (as before), the estimator told so and predicting, the
    integral terms kept; the flight goes on without a fresh start."""
    d, link, clock = _daemon()
    t = _feed(d, clock, 100, 1.0, q=Q_NEAR)
    spy = _Spy(d)
    integral = d.pipeline.controller.integral
    assert any(abs(v) > 0.0 for v in integral)
    n_ctl = len(link.controls)
    clock.advance(30 * MS - PERIOD_NS)  # the next sample is 30 ms after the last
    d.tick(clock())
    assert d.stale.events == 1 and d.failsafe.coasting and not d.healthy
    assert link.controls[-1][1] == (0.0, 0.0, 0.0) and len(link.controls) == n_ctl + 1
    tau, t_told = spy.told[-1]
    assert tau == (0.0, 0.0, 0.0)  # the estimator hears that zero is applied, in vehicle time
    assert t - 0.004 < t_told < t + 0.03
    assert d.pipeline.controller.integral == integral  # not reset
    _feed(d, clock, 5, round(t + 0.026, 6), q=Q_NEAR)
    assert spy.estimator_resets == 0 and spy.controller_resets == 0
    assert not d.failsafe.coasting and d.healthy and d.stale.events == 1
    est = d.pipeline.last.estimate
    assert est is not None and est.healthy
    assert any(abs(c) > 0.0 for c in link.controls[-1][1])  # control goes on
    assert d.pipeline.controller.integral != (0.0, 0.0, 0.0)


def test_a_2_s_gap_resets_estimator_and_controller_after_the_coast_time():
    d, link, clock = _daemon()
    t = _feed(d, clock, 100, 1.0, q=Q_NEAR)
    assert any(abs(v) > 0.0 for v in d.pipeline.controller.integral)
    spy = _Spy(d)
    coast_ns = int(CFG.failsafe.stale_coast_s * 1e9)
    assert coast_ns == 500 * MS
    last_rx = d.stale.last_valid_ns
    assert last_rx is not None
    while clock() < last_rx + coast_ns - 10 * MS:  # coasting: zeros at 10 Hz, state kept
        d.tick(clock.advance(10 * MS))
    assert d.failsafe.coasting and spy.estimator_resets == 0 and spy.controller_resets == 0
    assert d.next_wakeup_ns() <= last_rx + coast_ns + 1  # the loop wakes for the coast end
    while clock() < last_rx + 2000 * MS:
        d.tick(clock.advance(10 * MS))
    assert not d.failsafe.coasting and spy.estimator_resets == 1 and spy.controller_resets >= 1
    assert d.pipeline.controller.integral == (0.0, 0.0, 0.0)
    assert all(c == (0.0, 0.0, 0.0) for _, c in link.controls[-15:])
    _feed(d, clock, 5, t + 2.0)  # back: a fresh start
    assert d.healthy and spy.estimator_resets == 1 and d.stale.events == 1


def test_a_gap_the_daemon_slept_through_is_a_stale_event_seen_late(caplog):
    """The daemon did not run during a 30 ms gap (no tick): the sample after it, stamped by
    the kernel at its arrival, shows the gap. It counts as a stale event, says that no zero
    went out, keeps the state (shorter than the coast time) and flies the sample at once."""
    d, link, clock = _daemon()
    t = _feed(d, clock, 100, 1.0, q=Q_NEAR)
    spy = _Spy(d)
    integral = d.pipeline.controller.integral
    n_ctl = len(link.controls)
    clock.advance(30 * MS)
    with caplog.at_level("WARNING", logger="qst_mav.daemon"):
        d.process([(clock(), AttitudeSample(round(t + 0.03, 6), Q_NEAR))])
    assert d.stale.events == 1 and not d.stale.stale
    assert "seen only when a sample came" in caplog.text and "34.0 ms" in caplog.text
    assert len(link.controls) == n_ctl + 1 and any(abs(c) > 0.0 for c in link.controls[-1][1])
    assert spy.estimator_resets == 0 and spy.controller_resets == 0
    assert not d.failsafe.coasting and d.pipeline.controller.integral != (0.0, 0.0, 0.0)
    assert all(tau != (0.0, 0.0, 0.0) for tau, _ in spy.told)  # no zero was sent: none told
    d.tick(clock())
    assert len(link.controls) == n_ctl + 1  # and none is sent after the fact
    _feed(d, clock, 5, round(t + 0.034, 6), q=Q_NEAR)
    assert d.healthy and d.stale.events == 1 and spy.estimator_resets == 0
    assert d.pipeline.controller.integral != integral  # the law went on from its state


def test_a_slept_through_gap_longer_than_the_coast_time_resets():
    d, _link, clock = _daemon()
    t = _feed(d, clock, 100, 1.0, q=Q_NEAR)
    spy = _Spy(d)
    clock.advance(700 * MS)
    d.process([(clock(), AttitudeSample(round(t + 0.7, 6), Q_NEAR))])
    assert d.stale.events == 1 and not d.stale.stale
    assert spy.estimator_resets == 1 and spy.controller_resets >= 1


def test_an_invalid_sample_after_a_slept_through_gap_leaves_it_stale_with_zero_due():
    d, link, clock = _daemon()
    t = _feed(d, clock, 100, 1.0, q=Q_NEAR)
    clock.advance(100 * MS)
    d.process([(clock(), AttitudeSample(round(t + 0.1, 6), (math.nan, 0.0, 0.0, 1.0)))])
    assert d.stale.events == 1 and d.stale.stale and not d.healthy
    assert link.controls[-1][1] == (0.0, 0.0, 0.0)  # the rejected sample answered with zero
    n_ctl = len(link.controls)
    d.tick(clock())
    assert len(link.controls) == n_ctl + 1 and link.controls[-1][1] == (0.0, 0.0, 0.0)


def test_coast_zero_resets_at_the_stale_timeout():
    from dataclasses import replace

    cfg = replace(CFG, failsafe=replace(CFG.failsafe, stale_coast_s=0.0))
    d, _link, clock = _daemon(cfg=cfg)
    _feed(d, clock, 50, 1.0)
    spy = _Spy(d)
    clock.advance(20 * MS)
    d.tick(clock())
    assert d.stale.events == 1 and not d.failsafe.coasting and spy.estimator_resets == 1


def test_a_vehicle_clock_restart_while_coasting_resets_at_once():
    """A restarted vehicle (time going back) comes back within the coast time: what was kept
    belongs to the old clock, so the first new sample resets and is flown, not rejected."""
    d, link, clock = _daemon()
    _feed(d, clock, 50, 40.0)
    spy = _Spy(d)
    clock.advance(40 * MS)
    d.tick(clock())
    assert d.failsafe.coasting
    _feed(d, clock, 5, 0.2)
    assert spy.estimator_resets == 1 and d.counters.rejected == 0 and not d.failsafe.coasting
    assert link.controls[-1][0] == round((0.2 + 4 * 0.004) * 1e6)


def test_a_reordered_late_sample_while_coasting_is_not_a_new_time_base():
    """A jittery link delivers, after a gap that made the daemon coast, a sample older than
    the last one by a few periods: a late sample of the same clock, rejected as backwards,
    with the estimator's and the law's state kept (it once reset them, integral and all,
    measured through a 0-30 ms jitter relay); the next fresh sample resumes from that state."""
    d, _link, clock = _daemon()
    t = _feed(d, clock, 100, 1.0, q=Q_NEAR)  # t: the next sample's time
    spy = _Spy(d)
    integral = d.pipeline.controller.integral
    clock.advance(40 * MS)
    d.tick(clock())
    assert d.failsafe.coasting
    n_rejected = d.counters.rejected
    d.process([(clock(), AttitudeSample(round(t - 0.012, 6), Q_NEAR))])  # 3 periods late
    assert d.counters.rejected == n_rejected + 1 and d.failsafe.coasting
    assert spy.estimator_resets == 0 and spy.controller_resets == 0
    assert d.pipeline.controller.integral == integral
    _feed(d, clock, 5, round(t + 0.044, 6), q=Q_NEAR)
    assert not d.failsafe.coasting and spy.estimator_resets == 0 and spy.controller_resets == 0
    assert d.pipeline.controller.integral != (0.0, 0.0, 0.0)


# ---- the run's lifetime (issue 16) -----------------------------------------------------------


def _stream_then_stop(d: Daemon, link: FakeLink, clock: FakeClock, n: int, t0_s: float = 1.0):
    """The vehicle streams n samples at 250 Hz (one per poll, 4 ms apart), then nothing."""

    def poll(lk: FakeLink) -> None:
        k = len(lk.controls)
        if k < n:
            clock.advance(PERIOD_NS)
            lk.script.append([(clock(), AttitudeSample(round(t0_s + 0.004 * k, 6), Q0))])

    link.on_poll = poll


def test_a_vehicle_that_never_comes_back_ends_the_run_with_exit_3(caplog):
    from qst_mav.daemon import EXIT_VEHICLE_LOST, exit_status

    d, link, clock = _daemon(give_up_s=7.0)
    _stream_then_stop(d, link, clock, 250)  # 1 s of samples
    t_start = clock()
    with caplog.at_level("WARNING", logger="qst_mav.daemon"):
        summary = d.run()
    assert summary["end_reason"] == "vehicle-lost"
    assert exit_status(summary) == EXIT_VEHICLE_LOST == 3
    last_rx = t_start + 250 * PERIOD_NS
    assert clock() - last_rx == pytest.approx(7e9, abs=5 * MS)  # gave up on time
    assert summary["vehicle_lost_s"] == pytest.approx(7.0, abs=0.01)
    # a warning every 2 s while it lasted, saying for how long
    lines = [r.getMessage() for r in caplog.records if "telemetry stale" in r.getMessage()]
    assert [ln.split("for ")[1].split(" s")[0] for ln in lines] == ["2.0", "4.0", "6.0"]
    assert all("giving up after 7 s" in ln for ln in lines)
    assert any("vehicle lost" in r.getMessage() for r in caplog.records)
    assert link.controls[-1][1] == (0.0, 0.0, 0.0)


def test_no_sample_at_all_gives_up_too():
    d, _link, clock = _daemon(give_up_s=3.0)
    t0 = clock()
    summary = d.run()
    assert summary["end_reason"] == "vehicle-lost" and summary["cycles"] == 0
    assert clock() - t0 == pytest.approx(3e9, abs=5 * MS)


def test_duration_over_with_the_vehicle_gone_is_vehicle_lost_and_not_with_it_back():
    from qst_mav.daemon import exit_status

    d, link, clock = _daemon(duration_s=5.0)
    _stream_then_stop(d, link, clock, 250)
    s = d.run()
    assert s["end_reason"] == "duration" and exit_status(s) == 3
    assert s["vehicle_lost_s"] == pytest.approx(4.0, abs=0.01)
    d, link, clock = _daemon(duration_s=2.0)
    _stream_then_stop(d, link, clock, 10_000)  # streaming to the end
    s = d.run()
    assert s["end_reason"] == "duration" and s["vehicle_lost_s"] is None and exit_status(s) == 0
    # a gap shorter than the coast time at the end is not a lost vehicle
    d, link, clock = _daemon(duration_s=1.1)
    _stream_then_stop(d, link, clock, 250)
    s = d.run()
    assert s["stale_events"] == 1 and s["vehicle_lost_s"] is None and exit_status(s) == 0


def test_timeout_bounds_the_wall_time_and_a_signal_stop_exits_zero():
    from qst_mav.daemon import exit_status

    d, link, clock = _daemon(wall_timeout_s=2.5, vehicle_time_s=100.0)
    _stream_then_stop(d, link, clock, 10_000)
    t0 = clock()
    s = d.run()
    assert s["end_reason"] == "timeout" and exit_status(s) == 0
    assert clock() - t0 == pytest.approx(2.5e9, abs=PERIOD_NS + MS)
    d, link, clock = _daemon(give_up_s=None)
    _stream_then_stop(d, link, clock, 100)

    def stop_later(lk: FakeLink, poll=link.on_poll) -> None:
        poll(lk)
        if clock() > 10**12 + 30 * 10**9:  # 30 s of silence: never gives up, a signal ends it
            d.stop_requested = True

    link.on_poll = stop_later
    s = d.run()
    assert s["end_reason"] == "signal" and s["vehicle_lost_s"] > 29.0 and exit_status(s) == 0


def test_true_error_from_the_vehicles_sim_state_beside_the_estimate():
    from qst_mav.link import VehicleTruth

    d, _link, clock = _daemon()
    assert d.summary()["final_error_true_deg"] is None
    _feed(d, clock, 50, 1.0, q=Q_NEAR)
    s = d.summary()
    assert s["final_error_true_deg"] is None and s["final_error_est_deg"] is not None
    # the truth 3 deg of roll off the hold reference (identity), whatever the estimate says
    q_true = quat.from_euler(math.radians(3.0), 0.0, 0.0)
    d.process([(clock(), VehicleTruth(q_true, (0.0, 0.0, 0.0)))])
    _feed(d, clock, 1, 1.2, q=Q_NEAR)
    s = d.summary()
    assert s["final_error_true_deg"] == pytest.approx(3.0, abs=1e-9)
    assert s["final_error_est_deg"] == pytest.approx(
        math.degrees(quat.angle_between(Q_NEAR, quat.IDENTITY)), abs=0.5
    )
    d.process([(clock(), VehicleTruth((math.nan, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))])
    assert d.summary()["final_error_true_deg"] is None  # a bad truth is not reported
    json.dumps(d.summary(), allow_nan=False)


def test_the_override_lapses_on_vehicle_time_not_on_a_pause_of_ours():
    """A lockstep vehicle (or a loaded machine) pausing the stream for longer than the
    timeout does not end the ground station's override; vehicle time passing does."""
    d, _, clock = _daemon()
    t = _feed(d, clock, 5, 1.0)
    q_d = quat.from_euler(math.radians(10), 0.0, 0.0)
    d.process([(clock(), AttitudeTarget(q_d, (0.0, 0.0, 0.0), 0))])
    timeout_ns = int(CFG.link.attitude_target_timeout_s * 1e9)
    d.tick(clock.advance(3 * timeout_ns))  # our clock runs on, the vehicle's does not
    t = _feed(d, clock, 1, t)
    assert d.override.active and d.pipeline.last.ref.q_d == pytest.approx(q_d)
    n = int(CFG.link.attitude_target_timeout_s / 0.004)
    _feed(d, clock, n - 2, t)  # just under the timeout of vehicle time since the target
    assert d.override.active
    _feed(d, clock, 4, round(t + 0.004 * (n - 2), 6))
    assert not d.override.active and d.pipeline.last.ref.q_d == quat.IDENTITY


@given(
    st.tuples(*[st.floats(-1.0, 1.0) for _ in range(4)]).filter(lambda q: quat.norm(q) > 0.5),
    st.floats(1e-4, math.pi),
)
def test_true_error_is_the_rotation_angle_even_from_float32_truth(q_d, angle):
    import struct

    from qst_mav.control.reference import RefSample
    from qst_mav.daemon.housekeeping import true_error_deg
    from qst_mav.link import VehicleTruth

    q_d = quat.normalize(q_d)
    q = quat.mul(q_d, quat.from_rotvec((angle, 0.0, 0.0)))  # angle off the reference
    as_f32 = struct.unpack("4f", struct.pack("4f", *q))  # as SIM_STATE carries it
    ref = RefSample(q_d, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    got = true_error_deg(VehicleTruth(as_f32, (0.0, 0.0, 0.0)), ref)
    assert got == pytest.approx(math.degrees(angle), abs=1e-4)
