"""Cycle answering: one control cycle's way out. The controller's command for a sample goes out
stamped with that sample's vehicle time; then (after the send, off the latency) its latency,
deadline, counters, ``cycles.csv`` row and the controller's internals on the link."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from qst_mav.daemon.housekeeping import Counters, CycleLog, LatencyHistogram
from qst_mav.link import Link
from qst_mav.pipeline import ControlPipeline, CycleResult
from qst_mav.quat import Vec3, angle_between
from qst_mav.samples import AttitudeSample

if TYPE_CHECKING:
    from qst_mav.control.reference import RefSample

ZERO3: Vec3 = (0.0, 0.0, 0.0)
NAN3: Vec3 = (math.nan, math.nan, math.nan)


class CycleAnswerer:
    """Sends the commands that answer samples and records each cycle.

    A sample that arrived before ``armed_since_ns`` (e.g. during ``--arm``'s handshake) is
    answered but not timed: nobody waited for its command. Of a batch's superseded samples
    (:meth:`superseded`), each is a deadline miss if the batch's command went out more than a
    deadline after it arrived (:meth:`end_batch`): a burst from the vehicle is not a miss, a
    stall of ours is."""

    def __init__(
        self,
        link: Link,
        pipeline: ControlPipeline,
        counters: Counters,
        cycle_log: CycleLog | None,
        deadline_ns: int,
        debug_period_ns: int,
        clock_ns: Callable[[], int],
    ) -> None:
        self.link = link
        self.pipeline = pipeline
        self.counters = counters
        self.cycle_log = cycle_log
        self.deadline_ns = deadline_ns
        self.debug_period_ns = debug_period_ns  # 0: no controller internals on the link
        self.clock_ns = clock_ns
        self.hist = LatencyHistogram()
        self.last_stamp_us = -1  # the newest stamp sent (never send an older one)
        self.last_sample: AttitudeSample | None = None  # the newest valid sample
        self.final_error_est_deg: float | None = None
        self.last_ref: RefSample | None = None  # the reference of the last answered cycle
        self.next_debug_ns = 0
        self._superseded_rx: list[int] = []
        self._batch_sent_ns: int | None = None

    def begin_batch(self) -> None:
        self._superseded_rx.clear()
        self._batch_sent_ns = None

    def end_batch(self) -> None:
        if self._superseded_rx:
            sent = self._batch_sent_ns
            for rx in self._superseded_rx:
                if sent is None or sent - rx > self.deadline_ns:
                    self.counters.deadline_misses += 1

    def answer(
        self, rx_ns: int, sample: AttitudeSample, res: CycleResult, stamp: int, armed_since_ns: int
    ) -> None:
        """The cycle's command out, then its bookkeeping."""
        link = self.link
        link.send_controls(stamp, res.controls)
        sent_ns = link.handoff_ns
        self._batch_sent_ns = sent_ns
        self.last_stamp_us = stamp
        lat_ns = sent_ns - rx_ns
        lat_us = lat_ns // 1000
        c = self.counters
        if rx_ns >= armed_since_ns:
            self.hist.add(lat_us)
            if lat_ns > self.deadline_ns:
                c.deadline_misses += 1
                c.slow_cycles += 1
        c.cycles += 1
        self.last_ref = res.ref
        st = res.status
        if st is not None:
            self.final_error_est_deg = st.error_deg
        if self.cycle_log is not None and res.ref is not None:
            self._log_row(sample, res, lat_us)
        if self.debug_period_ns and st is not None and sent_ns >= self.next_debug_ns:
            self.next_debug_ns = sent_ns + self.debug_period_ns
            link.send_debug(stamp, st.s, st.integral, st.z, res.sat_mask, st.error_deg)

    def _log_row(self, sample: AttitudeSample, res: CycleResult, lat_us: int) -> None:
        assert self.cycle_log is not None and res.ref is not None
        e, r, st = res.estimate, res.ref, res.status
        if st is not None:
            err, s, it = st.error_deg, st.s, st.integral
        else:  # no controller step (estimator warming up): zero was sent
            err, s, it = math.degrees(angle_between(e.q, r.q_d)), NAN3, NAN3
        self.cycle_log.add(
            (
                sample.t_s,
                *e.q,
                *r.q_d,
                *e.omega_rad_s,
                *r.omega_d_rad_s,
                *res.tau_cmd_nm,
                *s,
                *it,
                res.sat_mask,
                err,
                lat_us,
            )
        )

    def answer_rejected(self, sample: AttitudeSample, controls: Vec3) -> None:
        """A rejected sample: ``controls`` (the last command, or zero after a failsafe) again,
        stamped with its time if that is finite and not older than the last stamp sent, so a
        lockstep vehicle is not left waiting."""
        t = sample.t_s
        if not math.isfinite(t):
            return
        stamp = round(t * 1e6)
        if stamp < self.last_stamp_us or stamp < 0:
            return
        self.link.send_controls(stamp, controls)
        self._batch_sent_ns = self.clock_ns()
        self.last_stamp_us = stamp

    def answer_pending_with_zero(self) -> None:
        """Just armed: a lockstep vehicle that armed after our last sample waits for its answer."""
        s = self.last_sample
        if s is not None:
            stamp = round(s.t_s * 1e6)
            if stamp >= self.last_stamp_us:
                self.link.send_controls(stamp, ZERO3)
                self.last_stamp_us = stamp

    def superseded(self, rx_ns: int, armed_since_ns: int) -> None:
        """An armed sample with a newer one behind it in the batch: estimated, not answered."""
        self.counters.superseded += 1
        if rx_ns >= armed_since_ns:
            self._superseded_rx.append(rx_ns)

    def zero_for_the_last_sample(self) -> int | None:
        """At shutdown: a zero command answering the last sample; its stamp (None: none)."""
        if self.last_sample is None:
            return None
        stamp = max(round(self.last_sample.t_s * 1e6), self.last_stamp_us)
        self.link.send_controls(stamp, ZERO3)
        return stamp
