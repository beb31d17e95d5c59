"""``qst-mav run``: the companion daemon that flies a vehicle over MAVLink.

The loop is driven by the telemetry: every ATTITUDE_QUATERNION runs one cycle of the
:class:`qst_mav.pipeline.ControlPipeline` (estimator -> controller -> allocation) and answers
with a SET_ACTUATOR_CONTROL_TARGET stamped with that sample's vehicle time
(``time_usec = time_boot_ms * 1000``). Everything else is periodic housekeeping between samples:
the daemon's HEARTBEAT (1 Hz, only while healthy), TIMESYNC (1 Hz), the controller's internals
on the link (``link.debug_rate_hz``), the stale-telemetry check, log flushing.

Failsafes (each has a test):

* stale telemetry: no valid attitude for ``cfg.stale_timeout_s()`` (default 4 periods): one
  zero-torque command at once and then every 0.1 s, no HEARTBEAT (the daemon stops claiming
  health); the estimator hears that zero is applied and goes on predicting, the controller
  keeps its integral terms (a router or a loaded machine's pause of tens of ms is not a reason
  to start over). Only when the gap outlasts ``failsafe.stale_coast_s`` (0.5 s) are estimator
  and controller reset, and control resumes from a fresh state; a stream that returns on
  another time base (a restarted or jumped vehicle clock) ends the coasting at once, while a
  sample behind the last one by no more than the coast time is a late one a jittery link
  reordered (rejected, the state kept). While the
  silence lasts a warning every 2 s says for how long; after ``--give-up`` seconds (10) the
  daemon gives up on the vehicle and exits 3 (:mod:`.lifetime`). A gap the daemon did not
  run through (a starved process) is seen from the kernel's stamp on the next sample: counted
  as a stale event, logged, reset past the coast time; no zero can be sent after the fact.
* invalid samples (NaN, a quaternion norm off by more than ``failsafe.quaternion_norm_tolerance``,
  time going backwards or repeating, estimator outliers): rejected and counted; the vehicle is
  told the last command again (finite by construction, zero after a failsafe) stamped with the
  sample's time when that time is not older than the last one sent, so a lockstep vehicle is
  not left waiting. A NaN never goes out.
* vehicle disarmed (its HEARTBEAT's MAV_MODE_FLAG_SAFETY_ARMED clear): no commands, integral
  terms reset; the estimator keeps running so control starts from a good estimate.
* SIGINT / SIGTERM: a zero command answering the last sample, logs flushed, summary printed,
  exit status 0.

A ground station's SET_ATTITUDE_TARGET on the link takes over as the reference while it keeps
arriving (``link.attitude_target_timeout_s`` of vehicle time); then the configured reference
resumes. A simulator's SIM_STATE, when the vehicle sends one, gives summary.json's
``final_error_true_deg`` beside the estimate's ``final_error_est_deg``.

The package: :mod:`.core` (the loop, :class:`Daemon`), :mod:`.cycle` (cycle answering),
:mod:`.supervision` (stale telemetry, override, health), :mod:`.housekeeping` (counters, logs,
summary keys), :mod:`.timebase` (the two clocks), :mod:`.lifetime` (how a run ends, exit
status), :mod:`.wiring` (the builder from a config), :mod:`.process` (logging, real time,
signals), :mod:`.cli` (``qst-mav run``). The cycles.csv schema is :mod:`qst_mav.cycles_csv`.
The core takes its clock and its link as arguments; the unit tests drive it with a fake clock
and a fake link, the closed-loop tests with the SITL over UDP.
"""

from __future__ import annotations

from qst_mav.cycles_csv import CSV_COLUMNS
from qst_mav.daemon.cli import add_arguments, check_args, run
from qst_mav.daemon.core import Daemon, DaemonOptions
from qst_mav.daemon.housekeeping import SUMMARY_KEYS, CycleLog, LatencyHistogram
from qst_mav.daemon.lifetime import (
    DEFAULT_GIVE_UP_S,
    END_REASONS,
    EXIT_VEHICLE_LOST,
    exit_status,
)
from qst_mav.daemon.process import SignalStop, set_realtime, setup_logging
from qst_mav.daemon.supervision import StaleMonitor
from qst_mav.daemon.timebase import VehicleClock
from qst_mav.daemon.wiring import build, build_daemon, run_daemon

__all__ = [
    "CSV_COLUMNS",
    "DEFAULT_GIVE_UP_S",
    "END_REASONS",
    "EXIT_VEHICLE_LOST",
    "SUMMARY_KEYS",
    "CycleLog",
    "Daemon",
    "DaemonOptions",
    "LatencyHistogram",
    "SignalStop",
    "StaleMonitor",
    "VehicleClock",
    "add_arguments",
    "build",
    "build_daemon",
    "check_args",
    "exit_status",
    "run",
    "run_daemon",
    "set_realtime",
    "setup_logging",
]
