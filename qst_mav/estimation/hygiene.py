"""The rate estimator's sample hygiene: which samples the filter may see, and the counts.

Time comes only from the samples, so their times are checked first: within a stream a
duplicate or backwards (or NaN) time is rejected and counted; against the filter's time a
sample after a gap longer than ``max_gap_s`` restarts the filter (counted in ``resets``) and
one that far behind the other stream is stale (counted as backwards). A sample the filter's
gate keeps out counts as an outlier; ``outlier_reset_count`` attitude outliers in a row mean
the measurements agree with each other, not with the filter, and restart it.
"""

from __future__ import annotations

import math

__all__ = ["FRESH", "GAP", "STALE", "SampleHygiene"]

# What a sample's time says about the filter (SampleHygiene.against_filter).
FRESH, GAP, STALE = 0, 1, 2


class SampleHygiene:
    """Per-stream last times, the gap rule, the outlier run, and the rejection counters."""

    def __init__(self, max_gap_s: float, outlier_reset_count: int) -> None:
        self.max_gap_s = max_gap_s
        self.outlier_reset_count = outlier_reset_count
        self.reset()

    def reset(self) -> None:
        """Counters zero, no stream heard."""
        self.rejected_duplicate = 0
        self.rejected_backwards = 0
        self.rejected_outlier = 0
        self.resets = 0
        self.t_att = -math.inf
        self.t_gyro = -math.inf
        self.outlier_run = 0

    def _ordered(self, t: float, last: float) -> bool:
        if t == last:
            self.rejected_duplicate += 1
            return False
        if not t > last:  # backwards, or NaN
            self.rejected_backwards += 1
            return False
        return True

    def admit_attitude(self, t: float) -> float | None:
        """The previous attitude time if t is newer than it (t becomes the stream's time),
        else None (counted)."""
        last = self.t_att
        if not self._ordered(t, last):
            return None
        self.t_att = t
        return last

    def admit_gyro(self, t: float) -> float | None:
        """As :meth:`admit_attitude`, for the gyro stream."""
        last = self.t_gyro
        if not self._ordered(t, last):
            return None
        self.t_gyro = t
        return last

    def against_filter(self, t: float, t_filter: float) -> int:
        """FRESH, GAP (more than ``max_gap_s`` after the filter: counted as a reset) or STALE
        (that far behind it: counted as backwards)."""
        if t - t_filter > self.max_gap_s:
            self.resets += 1
            return GAP
        if t_filter - t > self.max_gap_s:
            self.rejected_backwards += 1
            return STALE
        return FRESH

    def outlier(self) -> bool:
        """Count a rejected sample; True when the attitude outlier run calls for a restart
        (counted as a reset)."""
        self.rejected_outlier += 1
        self.outlier_run += 1
        if self.outlier_run >= self.outlier_reset_count:
            self.resets += 1
            return True
        return False
