"""Supervision: whether and how the daemon may fly. Stale telemetry (zero torque, coasting,
reset, a periodic warning, giving up), the ground station's override, and the health the
daemon claims with its HEARTBEAT. Armed state is the daemon's own (``Daemon.set_armed``)."""

from __future__ import annotations

import logging
import math

from qst_mav.daemon.timebase import NS
from qst_mav.link import MAV_STATE_ACTIVE, MAV_STATE_BOOT, AttitudeTarget, Link
from qst_mav.pipeline import ControlPipeline
from qst_mav.quat import Vec3

log = logging.getLogger("qst_mav.daemon")

ZERO3: Vec3 = (0.0, 0.0, 0.0)
HEARTBEAT_PERIOD_NS = NS
STALE_ZERO_RESEND_NS = 100_000_000
STALE_WARNING_PERIOD_NS = 2 * NS


class StaleMonitor:
    """Stale-telemetry failsafe state: ``check(now)`` says when the last valid sample is older
    than the timeout; ``on_valid(now)`` says whether this sample ends a stale period.

    With ``adaptive`` (the config leaves ``failsafe.stale_timeout_s`` to its default of four
    periods), the period is the one the vehicle really delivers, not the one requested: a
    serial bridge that grants 99 Hz of the 250 Hz asked would otherwise trip it on every
    sample. The timeout never drops below the requested four periods nor grows past ten times
    that."""

    __slots__ = ("_avg_ns", "adaptive", "base_ns", "events", "last_valid_ns", "stale", "timeout_ns")

    def __init__(self, timeout_ns: int, adaptive: bool = False) -> None:
        self.base_ns = timeout_ns
        self.timeout_ns = timeout_ns
        self.adaptive = adaptive
        self._avg_ns = timeout_ns / 4.0  # running mean of the sample interval
        self.last_valid_ns: int | None = None
        self.stale = False
        self.events = 0

    def on_valid(self, now_ns: int) -> bool:
        last = self.last_valid_ns
        self.last_valid_ns = now_ns
        if self.stale:
            self.stale = False
            return True
        if self.adaptive and last is not None:
            self._avg_ns += 0.05 * ((now_ns - last) - self._avg_ns)
            t = int(4.0 * self._avg_ns)
            self.timeout_ns = min(max(t, self.base_ns), 10 * self.base_ns)
        return False

    def deadline_ns(self) -> int | None:
        if self.last_valid_ns is None or self.stale:
            return None
        return self.last_valid_ns + self.timeout_ns

    def check(self, now_ns: int) -> bool:
        """True exactly once when the telemetry goes stale."""
        if self.stale or self.last_valid_ns is None:
            return False
        if now_ns - self.last_valid_ns > self.timeout_ns:
            self.stale = True
            self.events += 1
            return True
        return False


class StaleFailsafe:
    """What the daemon does while the telemetry is stale (see the package docstring).

    From the stale timeout: zero torque at once and every 0.1 s (:meth:`zero_due`), the
    estimator told so and predicting, the controller's state kept (``coasting``). Past
    ``coast_ns`` both are reset. While the silence lasts, a warning every 2 s says for how
    long; past ``give_up_ns`` (``None``: never) ``gave_up`` is set and the run ends. Before the
    first valid sample the silence counts from :meth:`start` (the end of the handshake)."""

    def __init__(
        self,
        monitor: StaleMonitor,
        pipeline: ControlPipeline,
        coast_ns: int,
        give_up_ns: int | None,
    ) -> None:
        self.monitor = monitor
        self.pipeline = pipeline
        self.coast_ns = coast_ns
        self.give_up_ns = give_up_ns
        self.coasting = False  # stale, with the estimator's and controller's state kept
        self.gave_up = False
        self.started_ns: int | None = None  # when the loop began waiting for samples
        self.next_zero_ns = 0
        self.next_warning_ns: int | None = None

    def start(self, now_ns: int) -> None:
        self.started_ns = now_ns

    def silent_since_ns(self) -> int | None:
        """Since when no valid sample has come (stale, or none yet after :meth:`start`)."""
        m = self.monitor
        if m.stale:
            return m.last_valid_ns
        if m.last_valid_ns is None:
            return self.started_ns
        return None

    def lost_s(self, now_ns: int) -> float | None:
        """Seconds of silence if it has outlasted the coast time (the vehicle is lost)."""
        since = self.silent_since_ns()
        if since is None or now_ns - since <= self.coast_ns:
            return None
        return (now_ns - since) / NS

    def gap_seen_late(self, rx_ns: int) -> None:
        """A sample arrived (``rx_ns``, the kernel's stamp) past the stale deadline, but the
        daemon had not run in between (a starved process, a handshake still waiting for an
        ACK): the gap is counted as a stale event all the same. No zero went out, so the
        vehicle held the last command and the estimator is not told otherwise; a gap longer
        than the coast time resets estimator and controller, as a silence seen in time
        would have. A valid sample then ends the stale period at once; an invalid one leaves
        it stale, with a zero due at the next tick."""
        m = self.monitor
        last = m.last_valid_ns
        if last is None or not m.check(rx_ns):
            return
        gap_ms = (rx_ns - last) / 1e6
        self.next_zero_ns = rx_ns
        log.warning(
            "stale telemetry: no valid attitude for %.1f ms, seen only when a sample came "
            "(the daemon did not run in between): no zero torque was sent",
            gap_ms,
        )
        if rx_ns - last > self.coast_ns:
            self._end_coast(
                f"no valid attitude for {gap_ms:.1f} ms, longer than "
                f"failsafe.stale_coast_s = {self.coast_ns / NS:g} s"
            )
        else:
            self.coasting = True

    def on_valid(self, rx_ns: int, t_s: float) -> None:
        since = self.monitor.last_valid_ns
        if self.monitor.on_valid(rx_ns):
            kept = " (coasted: estimator and controller state kept)" if self.coasting else ""
            gap = (rx_ns - since) / NS if since is not None else 0.0
            log.info("telemetry back at t=%.3f s after %.2f s: control resumes%s", t_s, gap, kept)
            self.coasting = False
        self.next_warning_ns = None

    def new_time_base(
        self, why: str | None, time_reasons: tuple[str, ...], behind_s: float = math.inf
    ) -> bool:
        """A sample rejected for its time while coasting: the vehicle came back with another
        clock (a restart, a jump), so the kept state belongs to the old one: reset now (the
        caller runs the sample again). A sample behind the last valid one by no more than
        the coast time (``behind_s``; inf when not behind) is a late one of this clock that a
        jittery link reordered: it stays rejected and the state is kept."""
        if not (self.coasting and why in time_reasons):
            return False
        if behind_s * NS <= self.coast_ns:
            return False
        self._end_coast("telemetry back on another time base")
        return True

    def _end_coast(self, why: str) -> None:
        log.warning("%s: estimator and controller reset", why)
        self.coasting = False
        self.pipeline.reset()

    def check(self, now_ns: int, vehicle_now_s: float | None) -> None:
        """The stale timeout (coasting), the coast time (reset), the warning, the give-up."""
        m = self.monitor
        last = m.last_valid_ns
        if m.check(now_ns):
            log.warning(
                "stale telemetry: no valid attitude for %.1f ms: zero torque, not healthy; "
                "state kept for up to %.3g s (failsafe.stale_coast_s)",
                (now_ns - (last or now_ns)) / 1e6,
                self.coast_ns / NS,
            )
            self.coasting = True
            self.pipeline.hold_zero(vehicle_now_s)
            self.next_zero_ns = now_ns
        if self.coasting and last is not None and now_ns - last > self.coast_ns:
            self._end_coast(
                f"no valid attitude for {(now_ns - last) / 1e6:.1f} ms, longer than "
                f"failsafe.stale_coast_s = {self.coast_ns / NS:g} s"
            )
        self._warn_or_give_up(now_ns)

    def _warn_or_give_up(self, now_ns: int) -> None:
        since = self.silent_since_ns()
        if since is None or self.gave_up:
            return
        silent_s = (now_ns - since) / NS
        if self.give_up_ns is not None and now_ns - since >= self.give_up_ns:
            self.gave_up = True
            log.error(
                "vehicle lost: no valid attitude for %.1f s (give-up time %g s): stopping",
                silent_s,
                self.give_up_ns / NS,
            )
            return
        if self.next_warning_ns is None:
            self.next_warning_ns = since + STALE_WARNING_PERIOD_NS
        if now_ns >= self.next_warning_ns:
            self.next_warning_ns += STALE_WARNING_PERIOD_NS
            then = f"; giving up after {self.give_up_ns / NS:g} s" if self.give_up_ns else ""
            what = "stale" if self.monitor.stale else "not yet received"
            log.warning("telemetry %s: no valid attitude for %.1f s%s", what, silent_s, then)

    def zero_due(self, now_ns: int, armed: bool) -> bool:
        """Time for a zero command (stale and armed: at once, then every 0.1 s)."""
        if not (self.monitor.stale and armed and now_ns >= self.next_zero_ns):
            return False
        self.next_zero_ns = now_ns + STALE_ZERO_RESEND_NS
        return True

    def next_due_ns(self, armed: bool) -> int:
        """The next time :meth:`check` or :meth:`zero_due` has something to do."""
        m = self.monitor
        due = [d + 1 for d in (m.deadline_ns(),) if d is not None]
        if m.stale and armed:
            due.append(self.next_zero_ns)
        if self.coasting and m.last_valid_ns is not None:
            due.append(m.last_valid_ns + self.coast_ns + 1)
        since = self.silent_since_ns()
        if since is not None and not self.gave_up:
            due.append(self.next_warning_ns or since + STALE_WARNING_PERIOD_NS)
            if self.give_up_ns is not None:
                due.append(since + self.give_up_ns)
        return min(due) if due else 1 << 62


class GroundStationOverride:
    """A ground station's SET_ATTITUDE_TARGET is the reference while it keeps arriving: it
    lapses when ``timeout_s`` of vehicle time passes without one. Vehicle time, not ours: a
    lockstep vehicle or a loaded machine that pauses the stream does not end it; a clock that
    goes back (a restarted vehicle) does."""

    def __init__(self, pipeline: ControlPipeline, timeout_s: float) -> None:
        self.pipeline = pipeline
        self.timeout_s = timeout_s
        self.active = False
        self.since_t_s: float | None = None  # vehicle time of the last target (None: next)
        self.until_t_s = math.inf

    def on_target(self, ev: AttitudeTarget, last_t_s: float | None) -> bool:
        """Take a target as the reference; False (not used) if it is malformed."""
        from qst_mav import quat
        from qst_mav.control.reference import RefSample

        w, x, y, z = ev.q
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if not (math.isfinite(n) and abs(n - 1.0) <= 0.1) or not all(
            math.isfinite(v) for v in ev.omega_rad_s
        ):
            return False
        self.pipeline.override = RefSample(quat.normalize(ev.q), ev.omega_rad_s, ZERO3)
        self.since_t_s = last_t_s
        self.until_t_s = last_t_s + self.timeout_s if last_t_s is not None else math.inf
        if not self.active:
            self.active = True
            log.info("SET_ATTITUDE_TARGET on the link: it is the reference while it arrives")
        return True

    def on_sample(self, t_s: float) -> None:
        """Before each sample's cycle: has the override lapsed by this sample's time?"""
        if not self.active:
            return
        if self.since_t_s is None:  # a target before any sample: count from this one
            self.since_t_s, self.until_t_s = t_s, t_s + self.timeout_s
        elif t_s > self.until_t_s or t_s < self.since_t_s:
            self.active = False
            self.pipeline.override = None
            log.info("SET_ATTITUDE_TARGET stopped arriving: back to the configured reference")


class HealthBeacon:
    """The daemon's HEARTBEAT: 1 Hz while healthy and at once when health returns; nothing
    while unhealthy (the daemon stops claiming health), except MAV_STATE_BOOT at 1 Hz before
    the first sample (a UDP vehicle streams only to peers it hears from; BOOT claims nothing)."""

    def __init__(self, link: Link, now_ns: int) -> None:
        self.link = link
        self.next_ns = now_ns
        self.was_healthy = False

    def tick(self, now_ns: int, healthy: bool, started: bool) -> None:
        if healthy and (now_ns >= self.next_ns or not self.was_healthy):
            self.next_ns = now_ns + HEARTBEAT_PERIOD_NS
            self.link.send_heartbeat(MAV_STATE_ACTIVE)
        elif now_ns >= self.next_ns:
            self.next_ns = now_ns + HEARTBEAT_PERIOD_NS
            if not started:
                self.link.send_heartbeat(MAV_STATE_BOOT)
        self.was_healthy = healthy
