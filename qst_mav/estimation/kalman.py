"""Body-rate estimation with a multiplicative (error-state) Kalman filter built on filterpy.

This module is the estimator's face (:class:`RateEstimator`, :class:`RateEstimate`); its
parts live beside it: the filter kernels (the covariance, its predict and gated updates) in
:mod:`qst_mav.estimation.kernels`, the torque model in :mod:`qst_mav.estimation.torque_model`,
the sample hygiene (ordering, gaps, NaN, outlier runs and their counters) in
:mod:`qst_mav.estimation.hygiene`, the nominal state's quaternion algebra on floats in
:mod:`qst_mav.estimation.nominal`.

Why this formulation
--------------------
Attitude lives on the unit quaternions, so the filter keeps a *nominal* attitude ``q_hat``
outside the linear filter and propagates it with the quaternion kinematics of eq 6
(``q_hat <- q_hat * exp(dtheta / 2)``, as :func:`qst_mav.quat.integrate`); the Kalman filter
(P held in a ``filterpy.kalman.KalmanFilter``, its predict ``F P F^T + Q`` and update
filterpy's forms written out, :mod:`qst_mav.estimation.kernels`) carries
only a small-angle error ``delta_theta`` (body frame of ``q_hat``) beside the body rate, its
derivative and the gyro bias::

    x = [delta_theta (3), omega (3), omegadot (3), bias (3)]  (12 states, SI, body FRD)
    q = q_hat * exp(delta_theta / 2)

No Euler angles appear anywhere, so it works at every attitude (the paper's singularity test
starts at theta = phi = 90 deg). The rate model is constant angular acceleration driven by
white angular jerk (``angular_jerk_psd``), per axis in the body frame; ``delta_theta`` couples
to the rate through ``d/dt delta_theta = -[omega x] delta_theta + delta_omega``, kept exactly as
the rotation ``exp(-[omega x] dt)`` in F. The filter's mean error is folded into the nominal
state after every accepted measurement (the usual error-state reset), so the error state is
zero between updates and the nominal values are plain floats. The per-axis alternative (three
filters on the body-frame rotation increments) drops exactly that coupling, and costs no less:
at these sizes numpy's per-call overhead, not the dimension, sets the time (a 12-state
filterpy predict + update costs about what a 3-state one does).

Torque commands (optional, :meth:`RateEstimator.command_torque`): the companion knows the
torque it asked for. Given it, the nominal adds Euler's equation (eq 7, ``J^-1 (tau - omega x
J omega)`` through the actuators' first-order lag, eq 16) to the rate model, F gets its
gyroscopic Jacobian, and ``omegadot`` in the filter becomes the unexplained part (disturbance,
model error) with the much smaller ``disturbance_jerk_psd``. On the rig this is what brings the
encoder-only error to a quarter of Quanser's filter's (BENCHMARKS.md).

Measurements:

- attitude ``q_m`` (ATTITUDE_QUATERNION or the rig's encoders):
  ``z = to_rotvec(q_hat^-1 * q_m)``, ``H = [I 0 0 0]``: the body-frame rotation increment
  from the nominal to the measurement, sign-safe (q and -q are one attitude);
- gyro ``g`` (HIGHRES_IMU): ``z = g - (omega_hat + bias_hat)``, ``H = [0 I 0 I]``.

A sample older than the filter's time by ``tau`` (the other stream ran ahead) is fused
against the state at the filter's time with the constant-acceleration model's ``H(tau)``
instead of being dropped. Every update is gated on the Mahalanobis distance (``gate_sigma``);
a sample outside the gate widens the covariance (``MANEUVER_BOOST``) and gets one retry, so a
manoeuvre sharper than the model gets in on the retry and a glitch stays out (counted in
``rejected_outlier``). An attitude innovation within 1.5 resolution steps on every axis
(``RESOLUTION_STEPS``; the step q = sqrt(12) attitude_noise_rad is the count whose uniform
quantization error has the configured variance: q / 2 for the sample's rounding, q for where
the filter sits inside a cell it cannot resolve) is never a manoeuvre: it is fused with the
filter's own gain, no widening. At rest the filter's angle std is 0.2 q (the quantized samples
look like averaging), so two axes flipping a count at once (1.25 q each) came to d = 5.0-5.2
against the gate's 5: the widened retry then took the count at gain ~1 into the rate
estimate, a torque kick of 0.15-0.3 N m at rest, about once per 20 s run, in every law
(measured on the rig).

Cost: the update is :func:`gated_update`, the same numbers as filterpy's
``KalmanFilter.update`` to rounding (tested) without its copies; the attitude sample at the
filter's time (the in-process loop's and the daemon's every cycle) goes through
:func:`gated_update_blocks` with ``P H^T`` and ``H P H^T`` as slices of P (``H = [I 0 0
0]``), ``S^-1 z`` and the Mahalanobis distance on plain floats, and the gain and the correction
from one product. F and Q are filled in place from closed forms (:func:`q_chain`, tested
against filterpy's ``Q_continuous_white_noise``, which alone costs 20 us a call); F's dt
entries, the actuator lag's factors and Q are reused while dt repeats. ``qst-mav bench
estimator`` measures the whole update, BENCHMARKS.md the in-process loop.

Time comes only from the samples: duplicate or backwards timestamps within a stream are
rejected and counted, and a gap longer than ``max_gap_s`` reinitialises the filter (counted in
``resets``), as do ``outlier_reset_count`` attitude outliers in a row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from qst_mav import quat
from qst_mav.estimation.hygiene import FRESH, GAP, SampleHygiene
from qst_mav.estimation.kernels import (
    DIM_X,
    TH,
    A,
    B,
    ErrorCovariance,
    W,
    gated_update,
    gated_update_blocks,
    inv3,
    inv3_rows,
    q_chain,
)
from qst_mav.estimation.nominal import attitude_innovation, fold_rotation, propagate_attitude
from qst_mav.estimation.torque_model import TorqueModel
from qst_mav.records import fast_init
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.types import FloatArray, Quat, Vec3

__all__ = [
    "DIM_X",
    "MODES",
    "EstimatorSettings",
    "RateEstimate",
    "RateEstimator",
    "gated_update",
    "gated_update_blocks",
    "inv3",
    "inv3_rows",
    "q_chain",
]

MODES = ("auto", "gyro", "attitude-only")

# Accepted attitude samples after (re)initialisation before the estimate is called healthy: the
# rate needs two, the angular acceleration three; two more for margin.
WARMUP_SAMPLES = 5

# When an attitude sample fails the gate, the covariance grows by this many times the
# interval's process noise before one retry (a manoeuvre detector of the simplest kind,
# adjustable process noise: Bar-Shalom, Li, Kirubarajan, sec. 11.2).
MANEUVER_BOOST = 1000.0

# An attitude innovation no larger than this many standard deviations of the attitude noise
# on every axis is explained by the sensor's resolution (uniform quantization: a step q =
# sqrt(12) sigma): half a step for the sample's own rounding, one step for where the filter
# sits inside a cell it cannot resolve at rest. Fused without the gate (module docstring).
RESOLUTION_STEPS = 1.5 * math.sqrt(12.0)

_ZERO3: Vec3 = (0.0, 0.0, 0.0)
_AO = "attitude-only"


@fast_init
@dataclass(frozen=True, slots=True)
class RateEstimate:
    """The estimator's output after one sample (body FRD, SI).

    ``q`` is the filter's attitude (``q_ned_frd``, the nominal after the last correction),
    ``t_s`` the filter's time (the newest accepted sample time). ``mode`` is the mode in use:
    ``"gyro"``, ``"attitude-only"``, or ``"none"`` before the first attitude sample.
    """

    t_s: float
    q: Quat
    omega_rad_s: Vec3
    omegadot_rad_s2: Vec3
    bias_rad_s: Vec3
    healthy: bool
    mode: str
    rejected_duplicate: int
    rejected_backwards: int
    rejected_outlier: int
    resets: int


def _finite3(v: Vec3) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


def _positive(name: str, v: float) -> None:
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"estimator {name} must be a positive number, got {v!r}")


@dataclass(frozen=True, slots=True)
class EstimatorSettings:
    """The filter's noise model, gate and start-up uncertainty (SI); checked when made."""

    mode: str
    attitude_noise_rad: float
    gyro_noise_rad_s: float
    gyro_bias_random_walk: float
    angular_jerk_psd: float
    disturbance_jerk_psd: float
    gate_sigma: float
    initial_rate_std_rad_s: float
    initial_accel_std_rad_s2: float
    initial_bias_std_rad_s: float

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"estimator mode {self.mode!r} is not one of {', '.join(MODES)}")
        for name in (
            "attitude_noise_rad",
            "gyro_noise_rad_s",
            "angular_jerk_psd",
            "gate_sigma",
            "initial_rate_std_rad_s",
            "initial_accel_std_rad_s2",
            "initial_bias_std_rad_s",
        ):
            _positive(name, getattr(self, name))
        rw = self.gyro_bias_random_walk
        if not (math.isfinite(rw) and rw >= 0.0):
            raise ValueError(f"estimator gyro_bias_random_walk must be >= 0, got {rw!r}")
        psd = self.disturbance_jerk_psd
        if not (math.isfinite(psd) and psd > 0.0):
            raise ValueError("estimator disturbance_jerk_psd must be a positive number")


def _torque_model(
    inertia_kg_m2: Vec3 | None, time_constant_s: float, limit_nm: Vec3 | None
) -> TorqueModel:
    if inertia_kg_m2 is not None and not all(math.isfinite(j) and j > 0 for j in inertia_kg_m2):
        raise ValueError(f"estimator inertia_kg_m2 must be positive, got {inertia_kg_m2!r}")
    if not (math.isfinite(time_constant_s) and time_constant_s >= 0.0):
        raise ValueError("estimator actuator_time_constant_s must be >= 0")
    return TorqueModel(inertia_kg_m2, time_constant_s, limit_nm)


def _hygiene(max_gap_s: float, outlier_reset_count: int) -> SampleHygiene:
    _positive("max_gap_s", max_gap_s)
    if outlier_reset_count < 1:
        raise ValueError("estimator outlier_reset_count must be at least 1")
    return SampleHygiene(max_gap_s, outlier_reset_count)


def _read(part: str, name: str) -> Any:
    """A read-only property showing ``self.<part>.<name>`` (the settings the constructor took,
    kept readable under their constructor names)."""
    return property(lambda self: getattr(getattr(self, part), name), doc=f"``{part}.{name}``")


def _h_attitude(tau: float) -> FloatArray:
    """H of an attitude sample tau older than the filter (constant acceleration back)."""
    H = np.zeros((3, DIM_X))
    H[:, TH] = np.eye(3)
    H[:, W] = -tau * np.eye(3)
    H[:, A] = 0.5 * tau * tau * np.eye(3)
    return H


def _h_gyro(tau: float) -> FloatArray:
    """H of a gyro sample tau older than the filter: rate then, plus the bias."""
    H = np.zeros((3, DIM_X))
    H[:, W] = np.eye(3)
    H[:, B] = np.eye(3)
    if tau > 0.0:
        H[:, A] = -tau * np.eye(3)
    return H


class RateEstimator:
    """Samples in, body rates out: see the module docstring for the filter.

    ``update(sample, t_s)`` takes an :class:`~qst_mav.samples.AttitudeSample` or a
    :class:`~qst_mav.samples.GyroSample`; ``t_s`` is the time of that sample (vehicle time,
    normally ``sample.t_s``; the argument is used, so a caller may re-time a sample). No I/O,
    no clock: everything follows the sample times.
    """

    attitude_noise_rad = _read("settings", "attitude_noise_rad")
    gyro_noise_rad_s = _read("settings", "gyro_noise_rad_s")
    gyro_bias_random_walk = _read("settings", "gyro_bias_random_walk")
    angular_jerk_psd = _read("settings", "angular_jerk_psd")
    disturbance_jerk_psd = _read("settings", "disturbance_jerk_psd")
    gate_sigma = _read("settings", "gate_sigma")
    initial_rate_std_rad_s = _read("settings", "initial_rate_std_rad_s")
    initial_accel_std_rad_s2 = _read("settings", "initial_accel_std_rad_s2")
    initial_bias_std_rad_s = _read("settings", "initial_bias_std_rad_s")
    max_gap_s = _read("_hyg", "max_gap_s")
    outlier_reset_count = _read("_hyg", "outlier_reset_count")
    inertia_kg_m2 = _read("_torque", "inertia_kg_m2")
    actuator_time_constant_s = _read("_torque", "time_constant_s")
    torque_limit_nm = _read("_torque", "limit_nm")

    def __init__(
        self,
        *,
        mode: str = "auto",
        attitude_noise_rad: float,
        gyro_noise_rad_s: float,
        gyro_bias_random_walk: float,
        angular_jerk_psd: float,
        gate_sigma: float = 5.0,
        max_gap_s: float = 0.1,
        initial_rate_std_rad_s: float = 2.0,
        initial_accel_std_rad_s2: float = 20.0,
        initial_bias_std_rad_s: float = 0.05,
        outlier_reset_count: int = 5,
        inertia_kg_m2: Vec3 | None = None,
        actuator_time_constant_s: float = 0.0,
        torque_limit_nm: Vec3 | None = None,
        disturbance_jerk_psd: float | None = None,
    ) -> None:
        self.settings = EstimatorSettings(
            mode=mode,
            attitude_noise_rad=attitude_noise_rad,
            gyro_noise_rad_s=gyro_noise_rad_s,
            gyro_bias_random_walk=gyro_bias_random_walk,
            angular_jerk_psd=angular_jerk_psd,
            disturbance_jerk_psd=(
                angular_jerk_psd if disturbance_jerk_psd is None else disturbance_jerk_psd
            ),
            gate_sigma=gate_sigma,
            initial_rate_std_rad_s=initial_rate_std_rad_s,
            initial_accel_std_rad_s2=initial_accel_std_rad_s2,
            initial_bias_std_rad_s=initial_bias_std_rad_s,
        )
        self._hyg = _hygiene(max_gap_s, outlier_reset_count)
        self._torque = _torque_model(inertia_kg_m2, actuator_time_constant_s, torque_limit_nm)
        self._cov = ErrorCovariance()
        self._r_att = attitude_noise_rad**2
        self._R_att = np.eye(3) * self._r_att
        self._R_gyro = np.eye(3) * gyro_noise_rad_s**2
        self._H_gyro = _h_gyro(0.0)
        self.reset()

    # ---- state --------------------------------------------------------------------------------

    def _clear(self) -> None:
        """Forget the attitude and rates (not the counters, not the bias estimate)."""
        self._initialized = False
        self._t = -math.inf
        self._q: Quat = quat.IDENTITY
        self._w: Vec3 = _ZERO3
        self._a: Vec3 = _ZERO3
        self._n_att = 0
        self._hyg.outlier_run = 0
        self._t_att_ok = -math.inf
        self._estimate: RateEstimate | None = self._make_estimate()

    def reset(self) -> None:
        """Start again: no attitude, no rates, bias zero, counters zero, mode per config."""
        self._hyg.reset()
        self._bias: Vec3 = _ZERO3
        self._bias_var = self.settings.initial_bias_std_rad_s**2
        self._gyro_seen = False
        self._last_gyro: tuple[float, Vec3] | None = None
        self._torque.reset()  # off until the first command_torque()
        self._cov.reset_transition()
        self._clear()

    @property
    def mode(self) -> str:
        """The configured mode (:data:`MODES`)."""
        return self.settings.mode

    @property
    def active_mode(self) -> str:
        """``"gyro"`` or ``"attitude-only"``: what the filter fuses now."""
        return "gyro" if self._gyro_active() else _AO

    @property
    def estimate(self) -> RateEstimate:
        """The estimate after the last sample (or torque command)."""
        est = self._estimate
        if est is None:
            est = self._estimate = self._make_estimate()
        return est

    @property
    def initialized(self) -> bool:
        return self._initialized

    @property
    def last_mahalanobis(self) -> float:
        """The Mahalanobis distance of the last gated update (diagnostics)."""
        return self._cov.last_mahalanobis

    @property
    def rejected_duplicate(self) -> int:
        return self._hyg.rejected_duplicate

    @property
    def rejected_backwards(self) -> int:
        return self._hyg.rejected_backwards

    @property
    def rejected_outlier(self) -> int:
        return self._hyg.rejected_outlier

    @property
    def resets(self) -> int:
        return self._hyg.resets

    def covariance(self) -> FloatArray:
        """A copy of the error covariance, 12x12 in the order of the module docstring."""
        return np.array(self._cov.P, dtype=np.float64)

    def _gyro_active(self) -> bool:
        mode = self.settings.mode
        return mode == "gyro" or (mode == "auto" and self._gyro_seen)

    def _init(self, q: Quat, t: float) -> None:
        """(Re)start the filter at an attitude measurement; the bias mean is kept."""
        s = self.settings
        self._initialized = True
        self._t = t
        self._q = quat.normalize(q)
        self._w = _ZERO3
        self._a = _ZERO3
        self._n_att = 1
        self._hyg.outlier_run = 0
        self._t_att_ok = t
        self._cov.start(
            (
                s.attitude_noise_rad**2,
                s.initial_rate_std_rad_s**2,
                s.initial_accel_std_rad_s2**2,
                max(self._bias_var, s.initial_bias_std_rad_s**2),
            )
        )
        # A gyro sample that came just before the first attitude is not wasted.
        if self._gyro_active() and self._last_gyro is not None:
            tg, g = self._last_gyro
            if 0.0 <= t - tg <= self._hyg.max_gap_s:
                self._correct_gyro(g, t - tg)

    # ---- the filter ---------------------------------------------------------------------------

    def _accel_total(self) -> Vec3:
        """Angular acceleration now: the filter's, plus the torque model's when it is on."""
        a = self._a
        if not self._torque.on:
            return a
        au = self._torque.accel_now(self._w)
        return (a[0] + au[0], a[1] + au[1], a[2] + au[2])

    def _predict(self, dt: float) -> None:
        """Propagate nominal and covariance by dt > 0.

        Without torque commands the rate model is constant angular acceleration (the filter's
        ``omegadot``). With them, ``omegadot`` is the unexplained (disturbance) part and the
        commanded torque, through the actuators' first-order lag, adds ``J^-1 (tau - omega x
        J omega)`` (eq 7) to the nominal; its mean over the interval is used.
        """
        w, a = self._w, self._a
        tm = self._torque
        if tm.on:
            au = tm.accel(w, tm.advance(dt))
            a = (a[0] + au[0], a[1] + au[1], a[2] + au[2])
        # Nominal attitude, eq 6 integrated at the mid-step rate omega + a dt / 2.
        self._q, r = propagate_attitude(self._q, w, a, dt)
        self._w = (w[0] + a[0] * dt, w[1] + a[1] * dt, w[2] + a[2] * dt)
        # Error dynamics: delta_theta is carried into the new nominal frame by exp(-[step x])
        # (r); with the torque model, the rate error feels the gyroscopic term's Jacobian.
        s = self.settings
        self._cov.predict(
            r,
            tm.gyro_jacobian(w, dt) if tm.on else None,
            dt,
            (
                self._gyro_active(),
                s.disturbance_jerk_psd if tm.on else s.angular_jerk_psd,
                s.gyro_bias_random_walk,
            ),
        )

    def _inflate(self, dt: float) -> None:
        """Add MANEUVER_BOOST times the process noise of dt to the covariance."""
        dt = min(max(dt, 0.0), self._hyg.max_gap_s)
        # Scaled from the manoeuvring model's PSD even when the torque model is on: a surprise
        # is a manoeuvre nobody commanded.
        self._cov.inflate(dt, self.settings.angular_jerk_psd * MANEUVER_BOOST)

    def _fold(self, dx: list[float]) -> None:
        """The error-state reset: fold an accepted correction into the nominal state."""
        d0, d1, d2, d3, d4, d5, d6, d7, d8, d9, d10, d11 = dx
        self._q = fold_rotation(self._q, d0, d1, d2)
        w, a, b = self._w, self._a, self._bias
        self._w = (w[0] + d3, w[1] + d4, w[2] + d5)
        self._a = (a[0] + d6, a[1] + d7, a[2] + d8)
        self._bias = (b[0] + d9, b[1] + d10, b[2] + d11)

    def _attitude_z(self, q_m: Quat, tau: float) -> Vec3:
        """The attitude innovation against the nominal at the measurement's time (tau old)."""
        if tau <= 0.0:
            return attitude_innovation(self._q, q_m)
        w, a = self._w, self._accel_total()
        h = 0.5 * tau * tau
        back = (-w[0] * tau + a[0] * h, -w[1] * tau + a[1] * h, -w[2] * tau + a[2] * h)
        return attitude_innovation(quat.mul(self._q, quat.from_rotvec(back)), q_m)

    def _correct_attitude(self, q_m: Quat, tau: float, gate: float | None = None) -> bool:
        """One gated attitude update; at the filter's time (tau 0) by slices of P."""
        if gate is None:
            gate = self.settings.gate_sigma
        if tau <= 0.0:  # (every cycle: the innovation inline)
            z = attitude_innovation(self._q, q_m)
            dx = self._cov.update_attitude(z, self._r_att, gate)
        else:
            # The measurement is tau older than the filter: compare with the nominal then.
            z = self._attitude_z(q_m, tau)
            dx = self._cov.update(z, _h_attitude(tau), self._R_att, gate)
        if dx is None:
            return False
        self._fold(dx)
        return True

    def _within_resolution(self, q_m: Quat, tau: float) -> bool:
        """Every axis of the attitude innovation within ``RESOLUTION_STEPS`` noise std."""
        step = RESOLUTION_STEPS * math.sqrt(self._r_att)
        z = self._attitude_z(q_m, tau)
        return abs(z[0]) <= step and abs(z[1]) <= step and abs(z[2]) <= step

    def _correct_gyro(self, g: Vec3, tau: float) -> bool:
        """One gated gyro update of a sample tau older than the filter."""
        w, a, b = self._w, self._accel_total(), self._bias
        if tau > 0.0:
            z = (
                g[0] - (w[0] - a[0] * tau + b[0]),
                g[1] - (w[1] - a[1] * tau + b[1]),
                g[2] - (w[2] - a[2] * tau + b[2]),
            )
            H = _h_gyro(tau)
        else:
            z = (g[0] - (w[0] + b[0]), g[1] - (w[1] + b[1]), g[2] - (w[2] + b[2]))
            H = self._H_gyro
        dx = self._cov.update(z, H, self._R_gyro, self.settings.gate_sigma)
        if dx is None:
            return False
        self._fold(dx)
        return True

    def _advance(self, t: float) -> float:
        """Predict up to t if it is ahead; return how far t lies behind the filter (>= 0)."""
        dt = t - self._t
        if dt > 0.0:
            self._predict(dt)
            self._t = t
            return 0.0
        return -dt

    # ---- torque commands ----------------------------------------------------------------------

    def command_torque(self, tau_nm: Vec3, t_s: float) -> None:
        """The body torque (N m) the controller commanded at time ``t_s``, applied from then on.

        Optional: the companion knows what it asked for, and with it the filter predicts the
        angular acceleration from Euler's equation (eq 7, the inertia and the actuators' lag
        from the configuration) and estimates only the unexplained part (``omegadot`` then
        carries disturbances and model error, with ``disturbance_jerk_psd``). Call it after
        each control cycle with the attitude sample's time. Clipped to the actuators'
        authority, as the vehicle clips it. Raises ValueError without an inertia or on a
        non-finite torque.
        """
        tm = self._torque
        t = tm.checked(tau_nm)
        advanced = self._initialized and t_s > self._t and t_s - self._t <= self._hyg.max_gap_s
        if advanced:
            self._advance(float(t_s))  # the old command held until now
        if not tm.on:
            tm.on = True
            # From now on omegadot is the unexplained part: restart its uncertainty there.
            if self._initialized:
                au = tm.accel_now(self._w)
                a = self._a
                self._a = (a[0] - au[0], a[1] - au[1], a[2] - au[2])
        tm.tau_cmd = t
        if advanced:
            self._estimate = None  # made when asked for (the next update usually comes first)

    # ---- samples ------------------------------------------------------------------------------

    def update(self, sample: AttitudeSample | GyroSample, t_s: float) -> RateEstimate:
        """Fuse one sample taken at time ``t_s`` (s) and return the estimate after it."""
        t = float(t_s)
        if isinstance(sample, AttitudeSample):
            self._on_attitude(sample.q, t)
        elif isinstance(sample, GyroSample):
            self._on_gyro(sample.omega_rad_s, t)
        else:
            raise TypeError(
                f"RateEstimator.update takes an AttitudeSample or GyroSample, "
                f"not {type(sample).__name__}"
            )
        est = self._estimate = self._make_estimate()
        return est

    def _on_attitude(self, q: Quat, t: float) -> None:
        hyg = self._hyg
        t_prev_att = hyg.admit_attitude(t)
        if t_prev_att is None:
            return
        try:
            q_m = quat.normalize(q)
        except quat.QuaternionError:
            hyg.rejected_outlier += 1
            return
        if not self._initialized:
            self._init(q_m, t)
            return
        timing = hyg.against_filter(t, self._t)
        if timing != FRESH:
            if timing == GAP:
                self._init(q_m, t)
            return
        tau = self._advance(t)
        accepted = self._correct_attitude(q_m, tau)
        if not accepted and self._within_resolution(q_m, tau):
            # A count flip the filter's small P makes look large: not a manoeuvre.
            accepted = self._correct_attitude(q_m, tau, math.inf)
        if not accepted:
            # Outside the gate: a glitch, or a manoeuvre sharper than the jerk model expects.
            # Widen the rate and acceleration uncertainty and try once more: a manoeuvre then
            # fits, a glitch (degrees off) still does not and costs a few noisier samples.
            self._inflate(t - t_prev_att)
            accepted = self._correct_attitude(q_m, tau)
        if accepted:
            self._n_att += 1
            hyg.outlier_run = 0
            self._t_att_ok = max(self._t_att_ok, t)
        elif hyg.outlier():
            # The measurements agree with each other, not with the filter: trust them.
            self._bias_var = self.settings.initial_bias_std_rad_s**2
            self._init(q_m, t)

    def _on_gyro(self, g: Vec3, t: float) -> None:
        if self.settings.mode == "attitude-only":
            return
        hyg = self._hyg
        t_prev_gyro = hyg.admit_gyro(t)
        if t_prev_gyro is None:
            return
        if not _finite3(g):
            hyg.rejected_outlier += 1
            return
        self._gyro_seen = True
        self._last_gyro = (t, g)
        if not self._initialized:
            return
        timing = hyg.against_filter(t, self._t)
        if timing != FRESH:
            if timing == GAP:
                # Nothing heard for too long: wait for an attitude sample to start again.
                self._bias_var = float(self._cov.P[9, 9])
                self._clear()
            return
        tau = self._advance(t)
        if self._correct_gyro(g, tau):
            return
        # As for attitude: a spike stays out, a real change in rate gets in on the retry.
        self._inflate(t - t_prev_gyro)
        if not self._correct_gyro(g, tau):
            hyg.rejected_outlier += 1

    def _make_estimate(self) -> RateEstimate:
        hyg = self._hyg
        init = self._initialized
        healthy = (
            init
            and self._n_att >= WARMUP_SAMPLES
            and self._t - self._t_att_ok <= hyg.max_gap_s
            and _finite3(self._w)
        )
        if init:
            mode = self.settings.mode  # active_mode, inline (once per sample)
            active = "gyro" if mode == "gyro" or (mode == "auto" and self._gyro_seen) else _AO
        else:
            active = "none"
        # Positional: a frozen dataclass's keyword construction costs a third more here.
        return RateEstimate(
            self._t if init else math.nan,
            self._q,
            self._w,
            self._accel_total(),
            self._bias,
            healthy,
            active,
            hyg.rejected_duplicate,
            hyg.rejected_backwards,
            hyg.rejected_outlier,
            hyg.resets,
        )
