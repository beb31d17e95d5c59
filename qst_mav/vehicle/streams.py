"""Message intervals and the stream schedule on one clock.

MAV_CMD_SET_MESSAGE_INTERVAL: -1 switches a stream off, 0 restores its default, any other
value is the period in microseconds (no shorter than the clock's step). A stream keeps its
phase: a late message is followed by an early one so the rate holds; more than a period behind,
it restarts from now rather than sending a burst. ``eps`` (half a step) absorbs the float
rounding of vehicle time, so a stream due at 0.004 s goes out at the step stamped 0.004 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink


@dataclass
class Stream:
    default_s: float | None  # None: off by default
    interval_s: float | None
    next_due: float = 0.0

    @classmethod
    def of(cls, default_s: float | None) -> Stream:
        return cls(default_s, default_s)


class StreamSchedule:
    """Streams in their send order within one step (the dict's order), due every interval."""

    def __init__(self, streams: dict[int, Stream], step_s: float, eps: float | None = None) -> None:
        self.streams = streams
        self._pairs = tuple(streams.items())  # due()'s loop, without a lookup per stream
        self.step_s = step_s
        self.eps = 0.5 * step_s if eps is None else eps
        # Read-only for callers: no stream is due at a ``t`` with ``t + eps < soonest``, so a
        # caller may skip :meth:`due` then (most steps); every change to a stream lowers it.
        self.soonest = 0.0

    def due(self, t: float) -> list[int]:
        """The streams due at ``t``, in send order; each is rescheduled."""
        eps = self.eps
        if t + eps < self.soonest:
            return []
        out = []
        soonest = math.inf
        te = t + eps
        for mid, st in self._pairs:
            step = st.interval_s
            if step is None:
                continue
            if te >= st.next_due:
                st.next_due += step
                if st.next_due <= te:
                    st.next_due = t + step
                out.append(mid)
            if st.next_due < soonest:
                soonest = st.next_due
        self.soonest = soonest
        return out

    def next_due(self, default: float) -> float:
        return min(self.due_times(), default=default)

    def interval_us(self, mid: int) -> int:
        """GET_MESSAGE_INTERVAL's answer: 0 not available, -1 off, else the period."""
        st = self.streams.get(mid)
        if st is None:
            return 0
        return -1 if st.interval_s is None else round(st.interval_s * 1e6)

    def set_interval(self, mid: int, interval_us: float, now: float) -> int:
        """SET_MESSAGE_INTERVAL for a stream of this schedule (the caller checked the id)."""
        st = self.streams[mid]
        if not math.isfinite(interval_us) or interval_us < -1:
            return int(mavlink.MAV_RESULT_DENIED)
        if interval_us == -1:
            st.interval_s = None
        elif interval_us == 0:
            st.interval_s = st.default_s
        else:
            st.interval_s = max(interval_us * 1e-6, self.step_s)
        if st.interval_s is not None:
            st.next_due = min(st.next_due, now + st.interval_s) if st.next_due > now else now
        self.soonest = -math.inf
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def set_period(self, mid: int, period_s: float | None, now: float) -> None:
        """A stream's period set from outside (the bridge's link budget grants the rates):
        ``None`` off; a stream switched on is due ``now``, one already on keeps its phase."""
        st = self.streams[mid]
        if period_s is not None and st.interval_s is None:
            st.next_due = now
        st.interval_s = period_s
        self.soonest = -math.inf

    def hold(self, mid: int, next_due: float) -> None:
        """Put a stream's slot back to ``next_due`` (a sample that could not go out yet)."""
        self.streams[mid].next_due = next_due
        self.soonest = -math.inf

    def due_times(self) -> list[float]:
        """When each stream that is on is next due."""
        return [s.next_due for s in self.streams.values() if s.interval_s is not None]
