"""The daemon's two clocks: its own (monotonic ns; ``--duration``) and the vehicle's (the
samples' time; ``--vehicle-time``, the stamps of the zero commands sent between samples)."""

from __future__ import annotations

from qst_mav.link import TimesyncReply

NS = 1_000_000_000
END_DURATION = "duration"
END_VEHICLE_TIME = "vehicle-time"


class VehicleClock:
    """The vehicle's clock seen from ours: TIMESYNC (the reply with the shortest round trip of
    the last 8 wins), else the last sample's time plus the time since it arrived."""

    def __init__(self) -> None:
        self.offset_ns: int | None = None
        self._recent: list[tuple[int, int]] = []  # (rtt, offset)
        self.last_sample_us: int | None = None
        self.last_sample_rx_ns = 0

    def on_timesync(self, reply: TimesyncReply, now_ns: int) -> None:
        rtt = now_ns - reply.ts1_ns
        if rtt < 0 or rtt > NS:
            return  # not our request, or a stale answer
        self._recent.append((rtt, reply.tc1_ns - (reply.ts1_ns + now_ns) // 2))
        del self._recent[:-8]
        self.offset_ns = min(self._recent)[1]

    def on_sample(self, t_us: int, rx_ns: int) -> None:
        self.last_sample_us = t_us
        self.last_sample_rx_ns = rx_ns

    def now_us(self, now_ns: int) -> int:
        """Vehicle time now (us), never before the last sample."""
        last = self.last_sample_us or 0
        if self.offset_ns is not None:
            est = (now_ns + self.offset_ns) // 1000
        else:
            est = last + (now_ns - self.last_sample_rx_ns) // 1000
        return max(est, last)


class RunTimes:
    """How long the run has flown on both clocks, and whether ``--duration`` (ours, from the
    first valid sample) or ``--vehicle-time`` (the vehicle's, summed step by step so that a
    restart or a rejected jump adds nothing) is over."""

    __slots__ = (
        "duration_s",
        "end_ns",
        "first_t_s",
        "first_valid_ns",
        "last_t_s",
        "last_valid_ns",
        "max_step_s",
        "vehicle_time_goal_s",
        "vehicle_time_s",
    )

    def __init__(
        self, duration_s: float | None, vehicle_time_goal_s: float | None, max_step_s: float
    ) -> None:
        self.duration_s = duration_s
        self.vehicle_time_goal_s = vehicle_time_goal_s
        self.max_step_s = max_step_s
        self.first_t_s: float | None = None
        self.last_t_s: float | None = None
        self.first_valid_ns: int | None = None
        self.last_valid_ns: int | None = None
        self.end_ns: int | None = None  # --duration's end on our clock
        self.vehicle_time_s = 0.0

    @property
    def started(self) -> bool:
        """A valid sample has arrived."""
        return self.first_t_s is not None

    def on_valid(self, rx_ns: int, t_s: float) -> str | None:
        """Count a valid sample; the end reached with it (``END_*``), if any."""
        if self.first_t_s is None:
            self.first_t_s = t_s
            self.first_valid_ns = rx_ns
            if self.duration_s is not None:
                self.end_ns = rx_ns + int(self.duration_s * NS)
        elif self.last_t_s is not None and 0.0 < t_s - self.last_t_s <= self.max_step_s:
            self.vehicle_time_s += t_s - self.last_t_s
        self.last_t_s = t_s
        self.last_valid_ns = rx_ns
        if self.end_ns is not None and rx_ns >= self.end_ns:
            return END_DURATION
        goal = self.vehicle_time_goal_s
        if goal is not None and self.vehicle_time_s >= goal - 1e-9:
            return END_VEHICLE_TIME
        return None

    def duration_over(self, now_ns: int) -> bool:
        """``--duration`` is over on our clock, whether or not samples come."""
        return self.end_ns is not None and now_ns >= self.end_ns

    def flown_s(self) -> float | None:
        """Vehicle time from the first valid sample to the last (for a progress display)."""
        if self.first_t_s is None or self.last_t_s is None:
            return None
        return self.last_t_s - self.first_t_s

    def received_s(self) -> float:
        """Our time from the first valid sample to the last (summary's ``duration_s``)."""
        if self.first_valid_ns is None or self.last_valid_ns is None:
            return 0.0
        return (self.last_valid_ns - self.first_valid_ns) / NS
