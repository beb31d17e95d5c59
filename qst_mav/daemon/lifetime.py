"""How a ``qst-mav run`` ends, and its exit status.

The loop ends on the first of: a signal (SIGINT/SIGTERM), ``--duration`` (our clock, from the
first valid sample), ``--vehicle-time`` (vehicle time flown), ``--timeout`` (wall time from the
start, handshake included) and giving up on a vehicle whose telemetry stopped and did not come
back within ``--give-up`` seconds (default :data:`DEFAULT_GIVE_UP_S`). ``summary.json`` says
which (``end_reason``) and, when the telemetry had been silent for longer than
``failsafe.stale_coast_s`` at the end, for how long (``vehicle_lost_s``).

Exit status: 0 the run ended as asked; 1 an error (no vehicle, the link, a file); 2 a bad
argument or configuration; :data:`EXIT_VEHICLE_LOST` (3) the vehicle was lost: it gave up, or
``--duration``/``--timeout`` ended the run while the vehicle was silent (a signal is an
operator's stop and exits 0 whatever the vehicle does).
"""

from __future__ import annotations

from typing import Any

from qst_mav.daemon.timebase import END_DURATION, END_VEHICLE_TIME

END_SIGNAL = "signal"
END_TIMEOUT = "timeout"
END_VEHICLE_LOST = "vehicle-lost"
END_REASONS = (END_SIGNAL, END_DURATION, END_VEHICLE_TIME, END_TIMEOUT, END_VEHICLE_LOST)

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_VEHICLE_LOST = 3

DEFAULT_GIVE_UP_S = 10.0
"""Silence after which the daemon gives up on the vehicle: time for a vehicle to reboot and
stream again (PX4's data-link loss timeout is 10 s too)."""


def exit_status(summary: dict[str, Any]) -> int:
    """The exit status of a finished run from its summary (see the module docstring)."""
    if summary.get("vehicle_lost_s") is not None and summary.get("end_reason") != END_SIGNAL:
        return EXIT_VEHICLE_LOST
    return EXIT_OK


def lost_message(summary: dict[str, Any]) -> str | None:
    """One line for stderr when the run ends with the vehicle lost, else ``None``."""
    if exit_status(summary) != EXIT_VEHICLE_LOST:
        return None
    lost = summary["vehicle_lost_s"]
    if summary["end_reason"] == END_VEHICLE_LOST:
        how = f"gave up after {lost:.1f} s without valid telemetry"
    else:
        how = f"{summary['end_reason']} over with the vehicle silent for {lost:.1f} s"
    return f"vehicle lost: {how} (exit {EXIT_VEHICLE_LOST})"
