"""Estimator -> controller -> allocation, wired once.

The daemon runs a :class:`ControlPipeline` on every attitude sample from the link; the in-process
experiments run the very same object against the SITL plant. It does no I/O and reads no clock:
time comes only from the samples' own (vehicle) timestamps, so a run is deterministic given its
inputs.

One cycle (:meth:`ControlPipeline.on_attitude`):

1. :class:`SampleGate` rejects an unusable sample: a NaN or infinite component, a quaternion
   whose norm is further than ``failsafe.quaternion_norm_tolerance`` from 1, a timestamp that
   goes backwards (or repeats). A rejected sample changes no state; the result carries the last
   command (finite by construction) and the reason.
2. The rate estimator turns the sample into ``RateEstimate`` (rates, bias, attitude). If it
   gates the sample out as an outlier, the cycle still runs on its prediction to that time and
   the result says ``rejected="estimator"``; an estimate the estimator calls unhealthy gives a
   zero command and a reset controller.
3. The reference is sampled at mission time ``t - t0`` (``t0`` = the first controlled sample),
   unless an override (a ground station's SET_ATTITUDE_TARGET, set by the daemon) is active.
4. The controller (``controller.kind``: the super-twisting law of eq 17-24 by default, or a
   baseline) computes the torque, with ``dt`` the vehicle-time step between controlled samples.
5. The allocation normalizes by the actuators' authority and saturates to -1..1.
6. If the estimator takes torque commands (``RateEstimator.command_torque``), it is told the
   torque the controls stand for, from this sample's time on, so it predicts the angular
   acceleration from Euler's equation (eq 7) and estimates only the unexplained part: on the
   rig's encoders this is what keeps the rate estimate, and with it the loop, quiet.

A non-finite torque is never passed on: the controller is reset and the command is zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from qst_mav.allocation import from_controls, to_controls
from qst_mav.control.interface import AttitudeController as Controller
from qst_mav.estimation.factory import estimator_from_config
from qst_mav.quat import Vec3
from qst_mav.records import fast_init
from qst_mav.samples import AttitudeSample, GyroSample

if TYPE_CHECKING:
    from qst_mav.config import Config
    from qst_mav.control.reference import RefSample

ZERO3: Vec3 = (0.0, 0.0, 0.0)
NO_SAT = (False, False, False)

# Reasons a sample is rejected (counted per reason by the daemon).
REJECT_NAN = "nan"
REJECT_NORM = "norm"
REJECT_BACKWARDS = "backwards"
REJECT_DUPLICATE = "duplicate"
REJECT_ESTIMATOR = "estimator"
REJECT_OUTPUT = "nonfinite-output"
REJECT_JUMP = "time-jump"
GATE_REASONS = frozenset((REJECT_NAN, REJECT_NORM, REJECT_BACKWARDS, REJECT_DUPLICATE, REJECT_JUMP))
"""Reasons for which the sample was not used at all (the result repeats the last command)."""


class Estimator(Protocol):
    """``qst_mav.estimation.RateEstimator``'s interface."""

    def update(self, sample: Any, t_s: float) -> Any: ...

    def reset(self) -> None: ...


class Reference(Protocol):
    def sample(self, t_s: float) -> RefSample: ...


@fast_init
@dataclass(frozen=True, slots=True)
class CycleResult:
    """One cycle's outcome.

    ``controls`` are the normalized group-0 controls (roll, pitch, yaw in -1..1) to send;
    ``tau_nm`` the controller's torque before the allocation's saturation;
    ``tau_cmd_nm`` the torque the controls stand for (after saturation);
    ``status`` the controller's ``ControlStatus`` and ``estimate`` the estimator's
    ``RateEstimate`` (both ``None`` until the first accepted sample); ``ref`` the reference
    used; ``sat_mask`` roll 1, pitch 2, yaw 4 (controller or allocation saturated);
    ``rejected`` the reason the sample was not used, or ``None``.
    """

    controls: Vec3
    tau_nm: Vec3
    status: Any
    estimate: Any
    ref: RefSample | None = None
    tau_cmd_nm: Vec3 = ZERO3
    sat_mask: int = 0
    rejected: str | None = None
    controlled: bool = True


class SampleGate:
    """Checks a sample before it reaches the estimator: finite, unit norm within ``tol``,
    time strictly increasing per sample kind and by no more than ``max_jump_s`` (a sample
    stamped far ahead would otherwise end runs and poison the time base; a vehicle whose
    clock really jumped goes stale, and the reset that follows takes its new time). Pure: the
    caller passes samples in order."""

    __slots__ = ("last_attitude_t_s", "last_gyro_t_s", "max_jump_s", "tol")

    def __init__(self, norm_tolerance: float, max_jump_s: float = math.inf) -> None:
        self.tol = norm_tolerance
        self.max_jump_s = max_jump_s
        self.last_attitude_t_s = -math.inf
        self.last_gyro_t_s = -math.inf

    def check_attitude(self, s: AttitudeSample) -> str | None:
        """The reason to reject ``s``, or ``None``; on ``None`` the sample's time is taken."""
        t = s.t_s
        w, x, y, z = s.q
        n2 = w * w + x * x + y * y + z * z
        # n2 is NaN or inf if any component is; NaN fails every comparison, so test finiteness.
        if not (math.isfinite(t) and math.isfinite(n2)):
            return REJECT_NAN
        if abs(math.sqrt(n2) - 1.0) > self.tol:
            return REJECT_NORM
        if t < self.last_attitude_t_s:
            return REJECT_BACKWARDS
        if t == self.last_attitude_t_s:
            return REJECT_DUPLICATE
        if t - self.last_attitude_t_s > self.max_jump_s and self.last_attitude_t_s > -math.inf:
            return REJECT_JUMP
        self.last_attitude_t_s = t
        return None

    def check_gyro(self, s: GyroSample) -> str | None:
        t = s.t_s
        a, b, c = s.omega_rad_s
        if not (math.isfinite(t) and math.isfinite(a + b + c)):
            return REJECT_NAN
        if t < self.last_gyro_t_s:
            return REJECT_BACKWARDS
        if t == self.last_gyro_t_s:
            return REJECT_DUPLICATE
        if t - self.last_gyro_t_s > self.max_jump_s and self.last_gyro_t_s > -math.inf:
            return REJECT_JUMP
        self.last_gyro_t_s = t
        return None

    def reset(self) -> None:
        self.last_attitude_t_s = -math.inf
        self.last_gyro_t_s = -math.inf


def _estimator_rejections(e: Any) -> int:
    return int(e.rejected_duplicate + e.rejected_backwards + e.rejected_outlier)


class ControlPipeline:
    """The control chain of one vehicle; see the module docstring for one cycle."""

    def __init__(
        self,
        estimator: Estimator,
        controller: Controller,
        authority_nm: Vec3,
        reference: Reference,
        *,
        nominal_dt_s: float,
        max_dt_s: float,
        norm_tolerance: float,
        max_jump_s: float = math.inf,
    ) -> None:
        self.estimator = estimator
        self.controller = controller
        self.authority_nm = authority_nm
        self.reference = reference
        self.override: RefSample | None = None
        self.nominal_dt_s = nominal_dt_s
        self.max_dt_s = max_dt_s
        self.gate = SampleGate(norm_tolerance, max_jump_s)
        self.t0_s: float | None = None
        self._last_control_t_s: float | None = None
        self._est_rejected: int | None = None
        self._command_torque = getattr(estimator, "command_torque", None)
        self._commanding = False  # the estimator has been told of a torque
        self._off_pending = False  # ... and must hear that none is applied now
        self._last: CycleResult = CycleResult(ZERO3, ZERO3, None, None, controlled=False)

    @classmethod
    def from_config(cls, cfg: Config, reference: Reference) -> ControlPipeline:
        """The project's estimator and the controller ``controller.kind`` names
        (:func:`qst_mav.control.factory.controller_from_config`) built from ``cfg``, the
        actuators' authority from :func:`qst_mav.config.actuator_torque_authority`."""
        from qst_mav.config import actuator_torque_authority
        from qst_mav.control.factory import controller_from_config

        return cls(
            estimator_from_config(cfg),
            controller_from_config(cfg),
            actuator_torque_authority(cfg.actuators),
            reference,
            nominal_dt_s=1.0 / cfg.link.attitude_rate_hz,
            max_dt_s=cfg.estimator.max_gap_s,
            norm_tolerance=cfg.failsafe.quaternion_norm_tolerance,
            max_jump_s=cfg.failsafe.max_time_jump_s,
        )

    @property
    def last(self) -> CycleResult:
        """The last result returned (its controls are what the vehicle was last told)."""
        return self._last

    def on_gyro(self, sample: GyroSample) -> str | None:
        """Feed one gyro sample to the estimator; returns the rejection reason or ``None``."""
        why = self.gate.check_gyro(sample)
        if why is not None:
            return why
        return REJECT_ESTIMATOR if self._estimate(sample)[1] else None

    def _estimate(self, sample: AttitudeSample | GyroSample) -> tuple[Any, bool]:
        """The estimator's update and whether it rejected the sample (one of its rejection
        counters went up). A rejecting estimator still returns its prediction to that time,
        which is what the controller then flies on."""
        est = self.estimator.update(sample, sample.t_s)
        n = _estimator_rejections(est)
        before = self._est_rejected
        self._est_rejected = n
        return est, before is not None and n > before

    def observe(self, sample: AttitudeSample) -> CycleResult:
        """Update the estimate without controlling (vehicle disarmed, or a sample superseded by
        a newer one): the controller is held reset and the result's controls are zero."""
        why = self.gate.check_attitude(sample)
        if why is not None:
            return self._reject(why)
        est, est_rejected = self._estimate(sample)
        if self._off_pending:
            self._feed_estimator_torque(ZERO3, sample.t_s)
        return CycleResult(
            ZERO3,
            ZERO3,
            self._last.status,
            est,
            rejected=REJECT_ESTIMATOR if est_rejected else None,
            controlled=False,
        )

    def on_attitude(self, sample: AttitudeSample) -> CycleResult:
        """One control cycle for one attitude sample (see the module docstring)."""
        why = self.gate.check_attitude(sample)
        if why is not None:
            return self._reject(why)
        t = sample.t_s
        est, est_rejected = self._estimate(sample)
        flag = REJECT_ESTIMATOR if est_rejected else None
        if self.t0_s is None:
            self.t0_s = t
        last_t = self._last_control_t_s
        if last_t is None:
            dt = self.nominal_dt_s
        else:
            dt = t - last_t
            if dt > self.max_dt_s:
                dt = self.max_dt_s
        self._last_control_t_s = t
        ref = self.override if self.override is not None else self.reference.sample(t - self.t0_s)
        if not est.healthy:
            # An estimate the estimator itself does not trust is not flown on.
            self.controller.reset()
            res = CycleResult(ZERO3, ZERO3, self._last.status, est, ref, rejected=flag)
            self._last = res
            if self._commanding:
                self._feed_estimator_torque(ZERO3, t)
            return res
        try:
            tau, status = self.controller.update(est.q, est.omega_rad_s, ref, dt)
        except ValueError:  # the controller refuses non-finite input
            tau, status = (math.nan, math.nan, math.nan), self._last.status
        if not (math.isfinite(tau[0]) and math.isfinite(tau[1]) and math.isfinite(tau[2])):
            self.controller.reset()
            res = CycleResult(ZERO3, ZERO3, status, est, ref, rejected=REJECT_OUTPUT)
            self._last = res
            if self._commanding:
                self._feed_estimator_torque(ZERO3, t)
            return res
        controls, asat = to_controls(tau, self.authority_nm)
        csat = status.saturated
        mask = (
            (1 if (asat[0] or csat[0]) else 0)
            | (2 if (asat[1] or csat[1]) else 0)
            | (4 if (asat[2] or csat[2]) else 0)
        )
        tau_cmd = from_controls(controls, self.authority_nm)
        res = CycleResult(controls, tau, status, est, ref, tau_cmd, mask, flag)
        self._last = res
        command_torque = self._command_torque
        if command_torque is not None:  # _feed_estimator_torque, inline (every cycle)
            command_torque(tau_cmd, t)
            self._commanding = True
            self._off_pending = False
        return res

    def _feed_estimator_torque(self, tau_nm: Vec3, t_s: float) -> None:
        """The estimator's optional torque input (step 6 of the module docstring)."""
        if self._command_torque is None:
            return
        self._command_torque(tau_nm, t_s)
        self._commanding = True
        self._off_pending = False

    def _reject(self, why: str) -> CycleResult:
        last = self._last
        return CycleResult(
            last.controls,
            last.tau_nm,
            last.status,
            last.estimate,
            last.ref,
            last.tau_cmd_nm,
            last.sat_mask,
            rejected=why,
            controlled=False,
        )

    def hold_zero(self, t_s: float | None) -> None:
        """Zero torque is applied from now on, but the controller's state is kept (stale
        telemetry shorter than ``failsafe.stale_coast_s``): the estimator hears the zero at
        ``t_s`` (the vehicle time now, if known; else with the next sample's time) and goes
        on predicting; the integral terms and the last control time stay, so the cycle after
        the gap continues the law with the gap as its dt (capped at ``max_dt_s``)."""
        last = self._last
        self._last = CycleResult(
            ZERO3, ZERO3, last.status, last.estimate, last.ref, controlled=False
        )
        if not self._commanding:
            return
        if t_s is not None and math.isfinite(t_s):
            self._feed_estimator_torque(ZERO3, t_s)
        else:
            self._off_pending = True

    def reset_controller(self) -> None:
        """Clear the controller's integral terms and the command; the next cycle starts with
        the nominal dt (vehicle disarmed, stale telemetry)."""
        self.controller.reset()
        self._last_control_t_s = None
        self._last = CycleResult(ZERO3, ZERO3, None, self._last.estimate, controlled=False)
        # no command is applied now (disarmed, failsafe): the estimator hears it with the
        # next sample's time
        self._off_pending = self._commanding

    def reset(self) -> None:
        """Reset estimator, controller and sample gate; the reference's clock ``t0`` is kept
        (a reference is a function of mission time, which goes on through a failsafe)."""
        self.estimator.reset()
        self.gate.reset()
        self._est_rejected = None
        self.reset_controller()
        self._commanding = self._off_pending = False  # a reset estimator knows no torque
        self._last = CycleResult(ZERO3, ZERO3, None, None, controlled=False)
