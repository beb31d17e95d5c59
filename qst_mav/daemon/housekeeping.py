"""Housekeeping: what the daemon counts and writes down. The counters, the latency
histogram, ``cycles.csv`` (schema in :mod:`qst_mav.cycles_csv`), the periodic flush and
progress report, and ``summary.json``'s numbers (:data:`SUMMARY_KEYS`)."""

from __future__ import annotations

import logging
import math
import os
from array import array
from collections.abc import Callable
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from qst_mav.cycles_csv import CSV_COLUMNS, ROW_FORMAT
from qst_mav.daemon.timebase import NS
from qst_mav.link import Link, VehicleTruth
from qst_mav.quat import conj, mul, normalize

if TYPE_CHECKING:
    from qst_mav.control.reference import RefSample

log = logging.getLogger("qst_mav.daemon")

FLUSH_PERIOD_NS = NS
PROGRESS_PERIOD_NS = NS // 10
CSV_BATCH_ROWS = 25

SUMMARY_KEYS = (
    "cycles",
    "rejected_samples",
    "stale_events",
    "latency_us_p50",
    "latency_us_p99",
    "deadline_misses",
    "final_error_est_deg",
    "final_error_true_deg",
    "duration_s",
    "vehicle_time_s",
    "end_reason",
    "vehicle_lost_s",
)
"""summary.json's keys, in order. ``final_error_est_deg``: the daemon's estimate against the
reference at the last cycle; ``final_error_true_deg``: the vehicle's true attitude (SIM_STATE,
when it sends one) against that reference, else null; ``end_reason``: what ended the run
(:mod:`qst_mav.daemon.lifetime`); ``vehicle_lost_s``: how long the telemetry had been silent
at the end when that outlasted the coast time, else null."""


class LatencyHistogram:
    """Latencies in 1 us bins up to ``max_us`` (one overflow bin): exact percentiles at 1 us,
    constant memory however long the daemon runs. A negative latency (the receive stamp and
    the send stamp from clocks that disagree) counts in bin 0, never as an index error."""

    def __init__(self, max_us: int = 100_000) -> None:
        self.bins = array("Q", bytes(8 * (max_us + 1)))
        self.max_us = max_us
        self.count = 0

    def add(self, us: int) -> None:
        self.bins[(us if us < self.max_us else self.max_us) if us > 0 else 0] += 1
        self.count += 1

    def percentile(self, p: float) -> float | None:
        """The smallest latency (us) with at least ``p`` percent of the samples at or below it;
        ``None`` without samples."""
        if self.count == 0:
            return None
        need = math.ceil(self.count * p / 100.0)
        acc = 0
        for us, n in enumerate(self.bins):
            acc += n
            if n and acc >= need:
                return float(us)
        return float(self.max_us)  # pragma: no cover


class Counters:
    """The run's event counts."""

    __slots__ = (
        "cycles",
        "deadline_misses",
        "rejected",
        "rejected_by_reason",
        "slow_cycles",
        "superseded",
    )

    def __init__(self) -> None:
        self.cycles = 0  # samples answered with the controller's command
        self.rejected = 0
        self.rejected_by_reason: dict[str, int] = {}
        self.deadline_misses = 0  # slow cycles + superseded samples that waited too long
        self.slow_cycles = 0
        self.superseded = 0  # samples with a newer one behind them: estimated, not answered

    def reject(self, why: str) -> None:
        self.rejected += 1
        self.rejected_by_reason[why] = self.rejected_by_reason.get(why, 0) + 1


class CycleLog:
    """``cycles.csv``: one row per control cycle. Rows are kept as tuples and formatted
    ``CSV_BATCH_ROWS`` at a time, after the cycle's command went out."""

    def __init__(self, path: Path) -> None:
        self.f: IO[str] = open(path, "w", encoding="ascii", buffering=1 << 16)  # noqa: SIM115
        self.f.write(",".join(CSV_COLUMNS) + "\n")
        self.rows: list[tuple[Any, ...]] = []

    def add(self, row: tuple[Any, ...]) -> None:
        self.rows.append(row)
        if len(self.rows) >= CSV_BATCH_ROWS:
            self.write_pending()

    def write_pending(self) -> None:
        if self.rows:
            fmt = ROW_FORMAT
            self.f.write("".join([fmt % r for r in self.rows]))
            self.rows.clear()

    def flush(self) -> None:
        self.write_pending()
        self.f.flush()

    def close(self) -> None:
        self.flush()
        self.f.close()


class Housekeeping:
    """The logs' periodic flush and the progress report between samples."""

    def __init__(
        self,
        link: Link,
        log_dir: Path | None,
        progress: Callable[[float], None] | None,
        now_ns: int,
    ) -> None:
        self.link = link
        self.cycle_log = CycleLog(log_dir / "cycles.csv") if log_dir is not None else None
        self.progress = progress
        self.next_flush_ns = now_ns + FLUSH_PERIOD_NS
        self.next_progress_ns = now_ns

    def tick(self, now_ns: int, flown_s: float | None) -> None:
        if now_ns >= self.next_flush_ns:
            self.next_flush_ns = now_ns + FLUSH_PERIOD_NS
            self.flush()
        if self.progress is not None and now_ns >= self.next_progress_ns:
            self.next_progress_ns = now_ns + PROGRESS_PERIOD_NS
            if flown_s is not None:
                self.progress(flown_s)

    def flush(self) -> None:
        if self.cycle_log is not None:
            self.cycle_log.flush()
        self.link.flush()

    def close_log(self) -> None:
        if self.cycle_log is not None:
            self.cycle_log.close()
            self.cycle_log = None


def finite_or_none(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


def true_error_deg(truth: VehicleTruth | None, ref: RefSample | None) -> float | None:
    """The vehicle's true attitude (its latest SIM_STATE) against the last cycle's reference
    (``None`` without either, or if the truth is not a rotation)."""
    if truth is None or ref is None or not all(math.isfinite(v) for v in truth.q):
        return None
    if sum(v * v for v in truth.q) < 0.25:
        return None
    # 2 atan2(|vector|, |scalar|) of the relative rotation, not acos of a dot product: the
    # truth comes as float32, and acos near 1 would turn its 6e-8 rounding into 0.04 deg
    e = mul(conj(ref.q_d), normalize(truth.q))
    return math.degrees(2.0 * math.atan2(math.hypot(e[1], e[2], e[3]), abs(e[0])))


def log_loop_stats(c: Counters, cpu0: os.times_result, wall_s: float) -> None:
    """The loop's cycles, CPU use since ``cpu0`` and deadline misses, in one log line."""
    cpu1 = os.times()
    user = cpu1.user - cpu0.user
    system = cpu1.system - cpu0.system
    cpu_fraction = (user + system) / wall_s if wall_s > 0 else 0.0
    log.info(
        "loop: %d cycles in %.2f s, cpu %.1f %% of one core (user %.2f s, system %.2f s)"
        "; %d samples superseded before they were answered; deadline misses: %d slow "
        "cycles, %d superseded samples that waited longer",
        c.cycles,
        wall_s,
        100.0 * cpu_fraction,
        user,
        system,
        c.superseded,
        c.slow_cycles,
        c.deadline_misses - c.slow_cycles,
    )
