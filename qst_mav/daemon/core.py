"""The daemon's loop: link events in, one control cycle per sample, periodic work between
samples. It wires three parts, each from plain numbers taken from the config here:

* cycle answering (:class:`~qst_mav.daemon.cycle.CycleAnswerer`): a sample's command out, then
  its latency, counters and log row;
* supervision (:mod:`qst_mav.daemon.supervision`): stale telemetry, the ground station's
  override, the health the HEARTBEAT claims; armed state (:meth:`Daemon.set_armed`);
* housekeeping (:mod:`qst_mav.daemon.housekeeping`): counters, ``cycles.csv``, flushing,
  progress, the summary.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qst_mav.daemon.cycle import ZERO3, CycleAnswerer
from qst_mav.daemon.housekeeping import (
    Counters,
    Housekeeping,
    finite_or_none,
    log_loop_stats,
    true_error_deg,
)
from qst_mav.daemon.lifetime import (
    DEFAULT_GIVE_UP_S,
    END_SIGNAL,
    END_TIMEOUT,
    END_VEHICLE_LOST,
)
from qst_mav.daemon.supervision import (
    GroundStationOverride,
    HealthBeacon,
    StaleFailsafe,
    StaleMonitor,
)
from qst_mav.daemon.timebase import END_DURATION, NS, RunTimes, VehicleClock
from qst_mav.link import (
    AttitudeTarget,
    Link,
    TimesyncReply,
    VehicleHeartbeat,
    VehicleTruth,
)
from qst_mav.pipeline import (
    GATE_REASONS,
    REJECT_BACKWARDS,
    REJECT_JUMP,
    ControlPipeline,
    CycleResult,
)
from qst_mav.samples import AttitudeSample, GyroSample

if TYPE_CHECKING:
    from qst_mav.config import Config
    from qst_mav.control.reference import RefSample

log = logging.getLogger("qst_mav.daemon")

TIMESYNC_PERIOD_NS = NS
_TIME_REASONS = (REJECT_BACKWARDS, REJECT_JUMP)


@dataclass
class DaemonOptions:
    """What ``qst-mav run`` passes besides the config, the link and the pipeline."""

    duration_s: float | None = None  # the daemon's monotonic time since the first valid sample
    vehicle_time_s: float | None = None  # vehicle time flown (lockstep tools: exact sim time)
    arm: bool = False
    log_dir: Path | None = None
    handshake: bool = True
    progress: Callable[[float], None] | None = None
    wall_timeout_s: float | None = None  # --timeout: wall time from the start, handshake too
    give_up_s: float | None = DEFAULT_GIVE_UP_S  # silence that ends the run (None: never)


class Daemon:
    """The loop (see the package docstring). ``clock_ns`` is a monotonic clock in ns; the
    link's events must carry times from the same clock."""

    def __init__(
        self,
        cfg: Config,
        link: Link,
        pipeline: ControlPipeline,
        options: DaemonOptions | None = None,
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.cfg = cfg
        self.link = link
        self.pipeline = pipeline
        self.options = opt = options or DaemonOptions()
        self.clock_ns = clock_ns
        now = clock_ns()
        self.armed = False
        self.armed_since_ns = 0
        self.stop_requested = False
        self.end_reason: str | None = None
        self.truth: VehicleTruth | None = None  # the vehicle's latest ground truth, if any
        self.truth_ref: RefSample | None = None  # the reference of the cycle it came after
        self.lost_at_end_s: float | None = None  # silence at shutdown beyond the coast time
        self.times = RunTimes(opt.duration_s, opt.vehicle_time_s, cfg.failsafe.max_time_jump_s)
        self.vclock = VehicleClock()
        self.next_timesync_ns = now
        self.counters = Counters()
        self.housekeeping = Housekeeping(link, opt.log_dir, opt.progress, now)
        self._wire_supervision(cfg, now)
        period_ns = int(NS / cfg.link.attitude_rate_hz)
        deadline_s = cfg.failsafe.deadline_s
        self.answerer = CycleAnswerer(
            link,
            pipeline,
            self.counters,
            self.housekeeping.cycle_log,
            int(deadline_s * NS) if deadline_s is not None else period_ns,
            int(NS / cfg.link.debug_rate_hz) if cfg.link.debug_rate_hz > 0 else 0,
            clock_ns,
        )

    def _wire_supervision(self, cfg: Config, now_ns: int) -> None:
        self.stale = StaleMonitor(
            int(cfg.stale_timeout_s() * NS), adaptive=cfg.failsafe.stale_timeout_s is None
        )
        give_up = self.options.give_up_s
        self.failsafe = StaleFailsafe(
            self.stale,
            self.pipeline,
            int(cfg.failsafe.stale_coast_s * NS),
            int(give_up * NS) if give_up is not None else None,
        )
        self.override = GroundStationOverride(self.pipeline, cfg.link.attitude_target_timeout_s)
        self.beacon = HealthBeacon(self.link, now_ns)

    # ---- state seen from outside ----

    @property
    def healthy(self) -> bool:
        """Receiving valid telemetry with a trusted estimate."""
        if not self.times.started or self.stale.stale:
            return False
        est = self.pipeline.last.estimate
        return est is None or bool(est.healthy)

    @property
    def rejected_by_reason(self) -> dict[str, int]:
        return self.counters.rejected_by_reason

    @property
    def final_error_est_deg(self) -> float | None:
        return self.answerer.final_error_est_deg

    def stop(self, reason: str) -> None:
        if not self.stop_requested:
            self.stop_requested = True
            self.end_reason = reason

    # ---- events ----

    def process(self, events: list[tuple[int, object]]) -> None:
        """Handle one batch of link events in order. Of several attitude samples in one batch
        only the newest is controlled; the older ones update the estimate only."""
        self.answerer.begin_batch()
        last_att = -1
        for i in range(len(events) - 1, -1, -1):
            if type(events[i][1]) is AttitudeSample:
                last_att = i
                break
        stale = self.stale
        for i, (rx_ns, ev) in enumerate(events):
            cls = type(ev)
            if cls is AttitudeSample:
                assert isinstance(ev, AttitudeSample)
                last_ns = stale.last_valid_ns
                if last_ns is not None and rx_ns - last_ns > stale.timeout_ns and not stale.stale:
                    self.failsafe.gap_seen_late(rx_ns)
                if i == last_att:
                    self.on_attitude(rx_ns, ev)
                else:
                    self.on_superseded(rx_ns, ev)
            elif cls is GyroSample:
                assert isinstance(ev, GyroSample)
                why = self.pipeline.on_gyro(ev)
                if why is not None:
                    self.counters.reject(why)
            else:
                self._on_other(rx_ns, ev)
        self.answerer.end_batch()

    def _on_other(self, rx_ns: int, ev: object) -> None:
        """The events that are not samples (rare: no dispatch cost on the hot path)."""
        cls = type(ev)
        if cls is VehicleHeartbeat:
            assert isinstance(ev, VehicleHeartbeat)
            if ev.system == self.link.target_system and ev.component == (
                self.link.target_component
            ):
                self.set_armed(ev.armed, "heartbeat")
        elif cls is TimesyncReply:
            assert isinstance(ev, TimesyncReply)
            self.vclock.on_timesync(ev, rx_ns)
        elif cls is AttitudeTarget:
            assert isinstance(ev, AttitudeTarget)
            if not self.override.on_target(ev, self.times.last_t_s):
                self.counters.reject("attitude-target")
        elif cls is VehicleTruth:
            assert isinstance(ev, VehicleTruth)
            # Kept as it came with the reference of the cycle it follows (the SITL sends it
            # after the step's attitude sample): the error is computed once, at the end.
            self.truth, self.truth_ref = ev, self.answerer.last_ref

    def _cycle(self, sample: AttitudeSample) -> CycleResult:
        """The pipeline's cycle (armed) or estimator update (disarmed), run again after a
        reset when the sample shows the vehicle's clock changed while coasting."""
        pl = self.pipeline
        res = pl.on_attitude(sample) if self.armed else pl.observe(sample)
        if res.rejected is not None and self.failsafe.new_time_base(
            res.rejected, _TIME_REASONS, self._behind_s(res, sample)
        ):
            res = pl.on_attitude(sample) if self.armed else pl.observe(sample)
        return res

    def _behind_s(self, res: CycleResult, sample: AttitudeSample) -> float:
        """How far a sample rejected as backwards is behind the last valid one (inf else)."""
        if res.rejected != REJECT_BACKWARDS:
            return math.inf
        return self.pipeline.gate.last_attitude_t_s - sample.t_s

    def on_attitude(self, rx_ns: int, sample: AttitudeSample) -> None:
        """One control cycle (armed) or one estimator update (disarmed)."""
        if self.override.active:  # (the check inline: most cycles have no override)
            self.override.on_sample(sample.t_s)
        res = self._cycle(sample)
        why = res.rejected
        if why is not None:
            self.counters.reject(why)
            if why in GATE_REASONS:
                # (a time far ahead must not become the stamp sent)
                if self.armed and why != REJECT_JUMP:
                    last = self.pipeline.last.controls if not self.stale.stale else ZERO3
                    self.answerer.answer_rejected(sample, last)
                return
        stamp = round(sample.t_s * 1e6)
        self._valid(rx_ns, sample, stamp)
        if self.armed:
            self.answerer.answer(rx_ns, sample, res, stamp, self.armed_since_ns)

    def _valid(self, rx_ns: int, sample: AttitudeSample, stamp: int) -> None:
        self.answerer.last_sample = sample
        self.vclock.on_sample(stamp, rx_ns)
        end = self.times.on_valid(rx_ns, sample.t_s)
        self.failsafe.on_valid(rx_ns, sample.t_s)
        if end is not None:
            self.stop(end)

    def on_superseded(self, rx_ns: int, sample: AttitudeSample) -> None:
        """An attitude sample with a newer one already queued behind it: too late to answer."""
        res = self.pipeline.observe(sample)
        if self.failsafe.new_time_base(res.rejected, _TIME_REASONS, self._behind_s(res, sample)):
            res = self.pipeline.observe(sample)
        if res.rejected is not None:
            self.counters.reject(res.rejected)
            if res.rejected in GATE_REASONS:
                return
        self._valid(rx_ns, sample, round(sample.t_s * 1e6))
        if self.armed:
            self.answerer.superseded(rx_ns, self.armed_since_ns)

    def set_armed(self, armed: bool, why: str) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        self.pipeline.reset_controller()
        if armed:
            self.armed_since_ns = self.clock_ns()
            log.info("vehicle armed (%s): control starts", why)
            if not self.stale.stale:
                self.answerer.answer_pending_with_zero()
        else:
            log.warning("vehicle disarmed (%s): no commands, integral terms reset", why)

    # ---- periodic ----

    def next_wakeup_ns(self) -> int:
        h = self.housekeeping
        nxt = min(self.beacon.next_ns, self.next_timesync_ns, h.next_flush_ns)
        nxt = min(nxt, self.failsafe.next_due_ns(self.armed))
        if self.times.end_ns is not None:
            nxt = min(nxt, self.times.end_ns)
        return nxt

    def tick(self, now_ns: int) -> None:
        """Everything that is due at ``now_ns`` besides answering samples."""
        times = self.times
        if times.duration_over(now_ns):
            self.stop(END_DURATION)  # whether or not samples come
        fs = self.failsafe
        fs.check(now_ns, self.vclock.now_us(now_ns) / 1e6 if times.started else None)
        if fs.gave_up:
            self.stop(END_VEHICLE_LOST)
        if fs.zero_due(now_ns, self.armed):
            self.link.send_controls(self.vclock.now_us(now_ns), ZERO3)
        self.beacon.tick(now_ns, self.healthy, times.started)
        if now_ns >= self.next_timesync_ns:
            self.next_timesync_ns = now_ns + TIMESYNC_PERIOD_NS
            self.link.send_timesync(now_ns)
        self.housekeeping.tick(now_ns, times.flown_s())

    def flush(self) -> None:
        self.housekeeping.flush()

    # ---- lifecycle ----

    def handshake(self) -> None:
        """Wait for the vehicle, ask for the streams, arm if asked. Raises LinkError."""
        cfg = self.cfg.link
        hb = self.link.wait_vehicle(cfg.heartbeat_timeout_s)
        for w in getattr(self.link, "handshake_warnings", ()):
            log.warning("%s", w)
        log.info(
            "vehicle: system %d component %d (type %d, autopilot %d), %s",
            hb.system,
            hb.component,
            hb.type,
            hb.autopilot,
            "armed" if hb.armed else "disarmed",
        )
        self.armed = hb.armed
        if hb.armed:
            self.armed_since_ns = self.clock_ns()
        for w in self.link.request_streams(cfg.attitude_rate_hz, cfg.imu_rate_hz):
            log.warning("%s", w)
        if self.options.arm:
            if self.link.arm(3.0):
                self.set_armed(True, "--arm accepted")
            else:
                log.warning("--arm: the vehicle did not accept MAV_CMD_COMPONENT_ARM_DISARM")
        self.link.begin_control(self.vclock.now_us(self.clock_ns()))

    def run(self) -> dict[str, Any]:
        """Handshake, loop until stopped (see :mod:`~qst_mav.daemon.lifetime`), shut down;
        the summary."""
        t_start = self.clock_ns()
        # Everything allocated so far (modules, filter, parser) lives as long as the process:
        # exempt it from the collector, whose full passes otherwise cost ~20 ms (84k objects,
        # measured) at random cycles. Done before the handshake: a vehicle armed by --arm
        # streams at once, and a 20 ms pause then would be 20 missed samples at 1 kHz.
        gc.collect()
        gc.freeze()
        try:
            if self.options.handshake:
                self.handshake()
            self._loop(t_start)
        finally:
            self.shutdown()
        log.info("ran %.1f s of wall time", (self.clock_ns() - t_start) / NS)
        return self.summary()

    def _loop(self, t_start: int) -> None:
        cpu0, wall0 = os.times(), self.clock_ns()
        link = self.link
        clock = self.clock_ns
        timeout_s = self.options.wall_timeout_s
        wall_end = t_start + int(timeout_s * NS) if timeout_s is not None else 1 << 62
        self.failsafe.start(wall0)
        while not self.stop_requested:
            now = clock()
            if now > wall_end:
                log.warning("stopping after %.1f s of wall time (--timeout)", timeout_s)
                self.stop(END_TIMEOUT)
                break
            wait_ns = min(self.next_wakeup_ns(), wall_end + 1) - now
            events = link.poll(wait_ns / NS if wait_ns > 0 else 0.0)
            if events:
                self.process(events)
            self.tick(clock())
        if self.end_reason is None:
            self.end_reason = END_SIGNAL
        log_loop_stats(self.counters, cpu0, (self.clock_ns() - wall0) / NS)

    def shutdown(self) -> None:
        """A zero command answering the last sample (if armed), logs flushed, link closed."""
        self.lost_at_end_s = self.failsafe.lost_s(self.clock_ns())
        try:
            if self.armed:
                stamp = self.answerer.zero_for_the_last_sample()
                if stamp is not None:
                    log.info("zero command sent (t=%.3f s)", stamp / 1e6)
        finally:
            self.answerer.cycle_log = None
            self.housekeeping.close_log()
            st = self.link.stats()
            if st.rejected_unsigned:
                log.warning(
                    "rejected %d unsigned, badly signed or replayed packets", st.rejected_unsigned
                )
            self.link.flush()
            self.link.close()
            signing = getattr(self.link, "signing", None)
            if signing is not None and signing.save_error:
                log.warning("%s: a restarted daemon may accept a replay", signing.save_error)

    def summary(self) -> dict[str, Any]:
        """The run's numbers, with exactly :data:`~qst_mav.daemon.housekeeping.SUMMARY_KEYS`."""
        c, hist = self.counters, self.answerer.hist
        lost = self.lost_at_end_s
        return {
            "cycles": c.cycles,
            "rejected_samples": c.rejected,
            "stale_events": self.stale.events,
            "latency_us_p50": hist.percentile(50.0),
            "latency_us_p99": hist.percentile(99.0),
            "deadline_misses": c.deadline_misses,
            "final_error_est_deg": finite_or_none(self.answerer.final_error_est_deg),
            "final_error_true_deg": finite_or_none(true_error_deg(self.truth, self.truth_ref)),
            "duration_s": round(self.times.received_s(), 6),
            "vehicle_time_s": round(self.times.vehicle_time_s, 6),
            "end_reason": self.end_reason,
            "vehicle_lost_s": round(lost, 3) if lost is not None else None,
        }
