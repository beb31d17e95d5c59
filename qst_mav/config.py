"""Typed, validated configuration from TOML.

Inside the program everything is SI (rad, rad/s, s, N m, V). A TOML key may use a human unit
only if the unit is in its name (``hard_stop_pitch_deg``); it is converted once, here, into
the SI field (``hard_stop_pitch_rad``). Every value is type- and range-checked; an unknown key,
a missing required key, a wrong type or an out-of-range value raises :class:`ConfigError`
naming the file, the key and what was expected.

Each section is a frozen dataclass whose fields carry their TOML key, unit, range and scale in
``metadata``; ``load`` walks them, so adding a setting is adding one field.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

from qst_mav.errors import QstMavError

DEG = math.pi / 180.0
MAX_RUN_S = 3600.0  # longest experiment or demo flight (config and --duration), s


class ConfigError(QstMavError, ValueError):
    """A configuration file that cannot be used; the message names the file and key."""


_REQUIRED: Any = MISSING


def opt(
    default: Any = _REQUIRED,
    *,
    key: str | None = None,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    scale: float = 1.0,
    choices: tuple[str, ...] | None = None,
    length: int | None = None,
    doc: str = "",
) -> Any:
    """A config field. ``key`` is its TOML name (default: the field name), ``scale`` converts
    the TOML value into the SI field, ``lo``/``hi`` bound the TOML value (inclusive, or
    exclusive at lo with ``lo_open``), ``unit`` is the SI unit shown by ``config show``."""
    md = {
        "key": key,
        "unit": unit,
        "lo": lo,
        "hi": hi,
        "lo_open": lo_open,
        "scale": scale,
        "choices": choices,
        "length": length,
        "doc": doc,
    }
    if isinstance(default, list | dict):
        raise TypeError("mutable config defaults are not allowed; use a tuple")
    if default is _REQUIRED:
        return field(metadata=md)
    return field(default=default, metadata=md)


V3 = tuple[float, float, float]
V4 = tuple[float, float, float, float]


# ---- sections --------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class PlantConfig:
    """The rigid body (eq 3, 6, 7) and its mechanical limits."""

    kind: str = opt(choices=("quanser", "paper", "free_body"), doc="which plant model")
    inertia_kg_m2: V3 = opt(
        unit="kg m^2",
        lo=0.0,
        lo_open=True,
        hi=1e3,
        length=3,
        doc="principal inertia Jx, Jy, Jz (roll, pitch, yaw)",
    )
    mass_kg: float = opt(2.85, unit="kg", lo=0.0, lo_open=True, hi=1e3)
    hard_stop_roll_rad: float | None = opt(
        None,
        key="hard_stop_roll_deg",
        unit="rad",
        lo=0.0,
        lo_open=True,
        hi=90.0,
        scale=DEG,
        doc="roll mechanical limit; absent = free",
    )
    hard_stop_pitch_rad: float | None = opt(
        None,
        key="hard_stop_pitch_deg",
        unit="rad",
        lo=0.0,
        lo_open=True,
        hi=90.0,
        scale=DEG,
        doc="pitch mechanical limit; absent = free",
    )
    step_s: float = opt(0.001, unit="s", lo=1e-5, hi=0.001, doc="integration step (<= 1 ms)")
    initial_attitude: V4 = opt(
        (1.0, 0.0, 0.0, 0.0),
        length=4,
        lo=-1.0,
        hi=1.0,
        doc="initial q (w, x, y, z), normalized at load",
    )
    initial_rate_rad_s: V3 = opt((0.0, 0.0, 0.0), unit="rad/s", length=3, lo=-50.0, hi=50.0)


@dataclass(frozen=True, kw_only=True)
class ActuatorConfig:
    """Motors and mixing: the Quanser model (linear in voltage), the paper's rotor model
    (eq 10-16), or ideal torque sources."""

    kind: str = opt(choices=("quanser", "rotor", "ideal"))
    time_constant_s: float = opt(
        0.0048, unit="s", lo=0.0, hi=1.0, doc="first-order motor lag (eq 16); 0 = none"
    )
    # Quanser 3-DOF Hover (user manual): thrust Kf*V per propeller, drag torque Kt*V.
    kf_n_per_v: float = opt(0.1188, unit="N/V", lo=0.0, lo_open=True, hi=100.0)
    kt_nm_per_v: float = opt(0.0036, unit="N m/V", lo=0.0, lo_open=True, hi=10.0)
    arm_length_m: float = opt(0.19685, unit="m", lo=0.0, lo_open=True, hi=10.0)
    voltage_limit_v: float = opt(24.0, unit="V", lo=0.0, lo_open=True, hi=100.0)
    bias_voltage_v: float = opt(2.0, unit="V", lo=0.0, hi=100.0)
    # The paper's rotor model (Table I); b and rho-bar are per (rad/s)^2 of rotor speed.
    thrust_factor: float = opt(
        2.98e-6,
        unit="N s^2",
        lo=0.0,
        lo_open=True,
        hi=1.0,
        doc="b of eq 10-12 (Table I prints N/V; it is N s^2)",
    )
    drag_factor: float = opt(1.14e-7, unit="N m s^2", lo=0.0, lo_open=True, hi=1.0)
    motor_resistance_ohm: float = opt(0.83, unit="ohm", lo=0.0, lo_open=True, hi=1e3)
    motor_ke_v_s: float = opt(0.0182, unit="V s/rad", lo=0.0, lo_open=True, hi=10.0)
    motor_km_nm_a: float = opt(0.0182, unit="N m/A", lo=0.0, lo_open=True, hi=10.0)
    rotor_inertia_kg_m2: float = opt(1.91e-6, unit="kg m^2", lo=0.0, lo_open=True, hi=1.0)
    max_rotor_speed_rad_s: float = opt(1200.0, unit="rad/s", lo=0.0, lo_open=True, hi=1e5)
    # Ideal torque sources.
    torque_limit_nm: V3 = opt(
        (1.0, 1.0, 1.0),
        unit="N m",
        length=3,
        lo=0.0,
        lo_open=True,
        hi=1e4,
        doc="ideal actuators only",
    )


@dataclass(frozen=True, kw_only=True)
class PulseConfig:
    """One scheduled disturbance torque pulse."""

    t_s: float = opt(unit="s", lo=0.0, hi=1e6)
    axis: str = opt(choices=("roll", "pitch", "yaw", "roll+pitch"))
    magnitude_nm: float = opt(unit="N m", lo=-1e3, hi=1e3)
    duration_s: float = opt(0.5, unit="s", lo=0.0, lo_open=True, hi=1e3)


@dataclass(frozen=True, kw_only=True)
class DisturbanceConfig:
    """External torques d of eq 7."""

    constant_nm: V3 = opt((0.0, 0.0, 0.0), unit="N m", length=3, lo=-1e3, hi=1e3)
    pulses: tuple[PulseConfig, ...] = opt(())
    random_std_nm: float = opt(0.0, unit="N m", lo=0.0, hi=1e3)
    random_bandwidth_hz: float = opt(2.0, unit="Hz", lo=0.0, lo_open=True, hi=1e3)
    sine_amplitude_nm: V3 = opt(
        (0.0, 0.0, 0.0),
        unit="N m",
        length=3,
        lo=0.0,
        hi=1e3,
        doc="A of d = A sin(2 pi f t + phase) per axis; |d'| <= 2 pi f A",
    )
    sine_frequency_hz: float = opt(0.5, unit="Hz", lo=0.0, hi=1e3)
    sine_phase_rad: V3 = opt(
        (0.0, 0.0, 0.0), key="sine_phase_deg", unit="rad", length=3, lo=-360.0, hi=360.0, scale=DEG
    )


@dataclass(frozen=True, kw_only=True)
class SensorConfig:
    """What the vehicle measures and streams."""

    attitude_rate_hz: float = opt(250.0, unit="Hz", lo=0.0, lo_open=True, hi=2000.0)
    imu_rate_hz: float = opt(250.0, unit="Hz", lo=0.0, lo_open=True, hi=2000.0)
    gyro: bool = opt(True, doc="HIGHRES_IMU with gyro (the rig has none)")
    gyro_noise_density: float = opt(
        0.01 * DEG,
        unit="rad/s/sqrt(Hz)",
        lo=0.0,
        hi=1.0,
        doc="white rate noise; MEMS: 0.004-0.015 deg/s/sqrt(Hz)",
    )
    gyro_bias_random_walk: float = opt(1e-4, unit="rad/s^2/sqrt(Hz)", lo=0.0, hi=1.0)
    gyro_initial_bias_rad_s: V3 = opt((0.0, 0.0, 0.0), unit="rad/s", length=3, lo=-1.0, hi=1.0)
    encoder_counts_per_rev: int = opt(
        0, lo=0, hi=1 << 24, doc="quadrature counts per rev; 0 = no quantization"
    )
    attitude_noise_rad: float = opt(
        0.0, unit="rad", lo=0.0, hi=1.0, doc="white attitude noise per axis (free body)"
    )
    transport_delay_s: float = opt(0.0, unit="s", lo=0.0, hi=1.0)


CONTROLLER_KINDS = ("sta", "euler-sta", "px4-cascade", "lqr", "geometric")
"""``controller.kind``: the law ``qst_mav.control.factory.controller_from_config`` builds."""


@dataclass(frozen=True, kw_only=True)
class Px4CascadeConfig:
    """``[controller.px4_cascade]``: PX4's attitude P and rate PID (AttitudeControl.cpp,
    RateControl.cpp), gains in rig units: the rate loop's output is an angular acceleration,
    ``tau = J (rate_p e + rate_i int e - rate_d domega/dt) + omega x J omega``, so one set of
    gains means the same bandwidth on every axis whatever its inertia (PX4's gains act on
    normalized torque instead; see :mod:`qst_mav.control.px4_cascade` for the conversion)."""

    attitude_p: V3 = opt(
        unit="1/s", length=3, lo=0.0, lo_open=True, hi=100.0, doc="MC_*_P: rate setpoint per rad"
    )
    yaw_weight: float = opt(
        lo=0.0, lo_open=True, hi=1.0, doc="MC_YAW_WEIGHT: yaw's share against tilt (PX4 0.4)"
    )
    rate_limit_rad_s: V3 = opt(
        key="rate_limit_deg_s",
        unit="rad/s",
        length=3,
        lo=0.0,
        lo_open=True,
        hi=2000.0,
        scale=DEG,
        doc="MC_*RATE_MAX: the rate setpoint is clamped to this",
    )
    rate_p: V3 = opt(unit="1/s", length=3, lo=0.0, lo_open=True, hi=1e3, doc="rate P, J-scaled")
    rate_i: V3 = opt(unit="1/s^2", length=3, lo=0.0, hi=1e4, doc="rate I, J-scaled")
    rate_d: V3 = opt(unit="", length=3, lo=0.0, hi=10.0, doc="rate D on the measurement, J-scaled")
    integral_limit: float = opt(
        lo=0.0, hi=1.0, doc="MC_*R_INT_LIM: integral torque as a fraction of the torque limit"
    )
    d_cutoff_hz: float = opt(
        30.0, unit="Hz", lo=0.0, lo_open=True, hi=1e3, doc="D-term low-pass (IMU_DGYRO_CUTOFF)"
    )


@dataclass(frozen=True, kw_only=True)
class LqrConfig:
    """``[controller.lqr]``: LQR with integral action, per axis on the rig linearized about
    level (double integrator ``J e'' = tau``), states (integral of e, e, e'), e = 2 vec(q_e);
    cost ``int x^T Q x + tau^T R tau`` with ``Q = diag(q_integral, q_attitude, q_rate)`` and
    ``R = torque_weight / tau_max^2`` (Bryson: a unit of cost for a torque at the limit)."""

    q_integral: V3 = opt(
        unit="1/(rad^2 s^2)", length=3, lo=0.0, lo_open=True, hi=1e9, doc="Q on int e"
    )
    q_attitude: V3 = opt(unit="1/rad^2", length=3, lo=0.0, lo_open=True, hi=1e9, doc="Q on e")
    q_rate: V3 = opt(unit="s^2/rad^2", length=3, lo=0.0, hi=1e9, doc="Q on the rate error")
    torque_weight: float = opt(
        lo=0.0, lo_open=True, hi=1e6, doc="R = torque_weight / tau_max^2 per axis"
    )
    integral_limit: float = opt(
        lo=0.0, hi=1.0, doc="integral torque as a fraction of the torque limit (anti-windup)"
    )


@dataclass(frozen=True, kw_only=True)
class GeometricConfig:
    """``[controller.geometric]``: Lee, Leok and McClamroch 2010 on SO(3); the gains are
    J-scaled, ``kR = J k_r``, ``kW = J k_w`` per axis (torque in N m)."""

    k_r: V3 = opt(unit="1/s^2", length=3, lo=0.0, lo_open=True, hi=1e5, doc="kR / J")
    k_w: V3 = opt(unit="1/s", length=3, lo=0.0, lo_open=True, hi=1e4, doc="kW / J")


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    """The attitude controller: which law (``kind``), the super-twisting gains (eq 17-24,
    Table II; also the Euler baseline's) and a sub-table for each other law."""

    kind: str = opt(
        "sta",
        choices=CONTROLLER_KINDS,
        doc="sta (default), euler-sta, px4-cascade, lqr or geometric",
    )
    error: str = opt(
        "multiplicative",
        choices=("multiplicative", "paper"),
        doc="multiplicative q_d^-1 q (default) or the paper's additive eq 18",
    )
    discretization: str = opt(
        "proper",
        choices=("proper", "implicit", "explicit"),
        doc="proper (default; Seeber-Andritsch 2025, qst_mav/control/sta.py), implicit or explicit",
    )
    lambda_: V3 = opt(key="lambda", unit="1/s", length=3, lo=0.0, lo_open=True, hi=1e3)
    k1: V3 = opt(unit="rad^0.5/s^1.5", length=3, lo=0.0, lo_open=True, hi=1e5)
    k2: V3 = opt(unit="rad/s^3", length=3, lo=0.0, lo_open=True, hi=1e6)
    k3: V3 = opt(
        (0.0, 0.0, 0.0),
        unit="1/s",
        length=3,
        lo=0.0,
        hi=1e4,
        doc="generalized STA linear term z = ... - k3 s (Moreno-Osorio 2012); proper only",
    )
    k4: V3 = opt(
        (0.0, 0.0, 0.0),
        unit="1/s^2",
        length=3,
        lo=0.0,
        hi=1e6,
        doc="generalized STA linear term nu' = ... - k4 s (Moreno-Osorio 2012); proper only",
    )
    perturbation_filter_s: float = opt(
        0.0,
        unit="s",
        lo=0.0,
        hi=10.0,
        doc="time constant of the low-pass on the perturbation estimate (eq P3f); proper only",
    )
    surface: str = opt(
        "linear",
        choices=("linear", "limited"),
        doc="linear s = e_w + lambda e_q (eq 17) or limited: slope lambda near 0, the braking "
        "curve of surface_accel_fraction of the authority far away (multiplicative only)",
    )
    decoupled: bool = opt(
        False,
        doc="apply the law to sigma = (I + [e_q x] / eta) s, which decouples the axes' error "
        "kinematics off the surface (multiplicative only; not in the paper)",
    )
    surface_accel_fraction: float = opt(
        0.5,
        lo=0.0,
        lo_open=True,
        hi=1.0,
        doc="limited surface: the deceleration it asks for, as a fraction of tau_max / J",
    )
    torque_limit_nm: V3 | None = opt(
        None,
        unit="N m",
        length=3,
        lo=0.0,
        lo_open=True,
        hi=1e4,
        doc="absent = derived from the actuators",
    )
    anti_windup: bool = opt(True)
    perturbation_bound: V3 = opt(
        (1.0, 1.0, 1.0),
        unit="rad/s^3",
        length=3,
        lo=0.0,
        hi=1e6,
        doc="h_max of eq 35 per axis, for the gain analysis",
    )
    rate_hz: float = opt(250.0, unit="Hz", lo=1.0, hi=10000.0, doc="nominal control rate")
    px4_cascade: Px4CascadeConfig | None = opt(
        None, doc="gains of kind = px4-cascade (required for it)"
    )
    lqr: LqrConfig | None = opt(None, doc="weights of kind = lqr (required for it)")
    geometric: GeometricConfig | None = opt(None, doc="gains of kind = geometric (required for it)")


@dataclass(frozen=True, kw_only=True)
class EstimatorConfig:
    """Body-rate estimation (filterpy Kalman filters)."""

    mode: str = opt(
        "auto",
        choices=("auto", "gyro", "attitude-only"),
        doc="auto = gyro when HIGHRES_IMU arrives, else attitude-only",
    )
    attitude_noise_rad: float | None = opt(
        None,
        unit="rad",
        lo=0.0,
        lo_open=True,
        hi=1.0,
        doc="absent = derived from encoder resolution",
    )
    gyro_noise_density: float = opt(0.01 * DEG, unit="rad/s/sqrt(Hz)", lo=0.0, lo_open=True, hi=1.0)
    gyro_bias_random_walk: float = opt(1e-4, unit="rad/s^2/sqrt(Hz)", lo=0.0, lo_open=True, hi=1.0)
    angular_jerk_psd: float = opt(
        300.0,
        unit="rad^2/s^5",
        lo=0.0,
        lo_open=True,
        hi=1e12,
        doc="white angular-jerk PSD, the rate model's process noise (BENCHMARKS.md)",
    )
    disturbance_jerk_psd: float = opt(
        3.0,
        unit="rad^2/s^5",
        lo=0.0,
        lo_open=True,
        hi=1e12,
        doc="the same for the unexplained part once torque commands are fed in",
    )
    gate_sigma: float = opt(5.0, lo=1.0, hi=100.0, doc="innovation gate (std devs)")
    max_gap_s: float = opt(
        0.1, unit="s", lo=0.0, lo_open=True, hi=10.0, doc="longer gaps reinitialise the filter"
    )
    gyro_noise_rad_s: float | None = opt(
        None,
        unit="rad/s",
        lo=0.0,
        lo_open=True,
        hi=1.0,
        doc="gyro noise per sample; absent = density * sqrt(sensors.imu_rate_hz)",
    )
    initial_rate_std_rad_s: float = opt(
        2.0, unit="rad/s", lo=0.0, lo_open=True, hi=100.0, doc="rate uncertainty at start"
    )
    initial_accel_std_rad_s2: float = opt(
        20.0, unit="rad/s^2", lo=0.0, lo_open=True, hi=1e4, doc="acceleration uncertainty at start"
    )
    initial_bias_std_rad_s: float = opt(
        0.05, unit="rad/s", lo=0.0, lo_open=True, hi=10.0, doc="gyro turn-on bias uncertainty"
    )
    outlier_reset_count: int = opt(
        5, lo=1, hi=1000, doc="this many attitude outliers in a row reinitialise the filter"
    )


@dataclass(frozen=True, kw_only=True)
class LinkConfig:
    """The MAVLink link."""

    connect: str = opt("udpout:127.0.0.1:14560", doc="pymavlink connection string")
    baud: int = opt(921600, lo=1200, hi=20_000_000)
    source_system: int = opt(1, lo=1, hi=255)
    source_component: int = opt(191, lo=1, hi=255, doc="MAV_COMP_ID_ONBOARD_COMPUTER")
    target_system: int = opt(
        0, lo=0, hi=255, doc="0 = the vehicle streaming attitude (warned if several)"
    )
    gcs_systems: tuple[int, ...] = opt(
        (255,),
        lo=1,
        hi=255,
        doc="system ids whose SET_ATTITUDE_TARGET may set the reference",
    )
    attitude_rate_hz: float = opt(250.0, unit="Hz", lo=0.0, lo_open=True, hi=2000.0)
    imu_rate_hz: float = opt(250.0, unit="Hz", lo=0.0, hi=2000.0, doc="0 = do not request")
    debug_rate_hz: float = opt(20.0, unit="Hz", lo=0.0, hi=100.0)
    heartbeat_timeout_s: float = opt(10.0, unit="s", lo=0.1, hi=600.0)
    attitude_target_timeout_s: float = opt(
        0.5,
        unit="s",
        lo=0.0,
        lo_open=True,
        hi=60.0,
        doc="a ground station's SET_ATTITUDE_TARGET is the reference until this long silent",
    )


@dataclass(frozen=True, kw_only=True)
class FailsafeConfig:
    """Timeouts and sample checks, on both sides of the link."""

    stale_timeout_s: float | None = opt(
        None, unit="s", lo=0.0, lo_open=True, hi=10.0, doc="absent = 4 attitude periods"
    )
    # 0.5 s: a router in the path (MAVProxy, mavlink-router) delivers in bursts tens of ms apart
    # (25.8 ms measured through MAVProxy 1.8) and an ordinary loaded machine pauses a Python
    # process for up to a few hundred ms; it stays under PX4's COM_OF_LOSS_T (1.0 s), so the
    # vehicle has not yet given up offboard. The estimator still restarts itself on gaps over
    # estimator.max_gap_s (0.1 s): between that and this, only the integral terms are kept.
    stale_coast_s: float = opt(
        0.5,
        unit="s",
        lo=0.0,
        hi=60.0,
        doc="a stale gap shorter than this keeps estimator and controller state (zero torque "
        "from the stale timeout on); a longer one resets both; 0 = reset at the stale timeout",
    )
    quaternion_norm_tolerance: float = opt(0.01, lo=0.0, lo_open=True, hi=0.5)
    max_time_jump_s: float = opt(
        1.0,
        unit="s",
        lo=0.0,
        lo_open=True,
        hi=3600.0,
        doc="a sample stamped further ahead of the last is rejected",
    )
    offboard_loss_timeout_s: float = opt(
        0.1,
        unit="s",
        lo=0.0,
        lo_open=True,
        hi=60.0,
        doc="vehicle side: zero torque without commands",
    )
    watchdog_s: float = opt(
        0.1,
        unit="s",
        lo=0.0,
        lo_open=True,
        hi=10.0,
        doc="rig bridge: motors safe without a valid command",
    )
    deadline_s: float | None = opt(
        None,
        unit="s",
        lo=0.0,
        lo_open=True,
        hi=1.0,
        doc="daemon: telemetry-to-command time counted as a miss; absent = 1 attitude period",
    )


@dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    """Defaults for ``qst-mav experiment`` and ``demo``."""

    duration_s: float = opt(20.0, unit="s", lo=0.1, hi=MAX_RUN_S)
    initial_attitude: V4 = opt(
        (0.96, 0.2, 0.2, -0.1),
        length=4,
        lo=-1.0,
        hi=1.0,
        doc="the paper's stabilisation start, normalized at load",
    )
    track_amplitude_rad: V3 = opt(
        (10.0 * DEG, 10.0 * DEG, 20.0 * DEG),
        key="track_amplitude_deg",
        unit="rad",
        length=3,
        lo=0.0,
        hi=180.0,
        scale=DEG,
    )
    track_frequency_hz: V3 = opt((0.1, 0.1, 0.05), unit="Hz", length=3, lo=0.0, hi=10.0)
    track_duration_s: float = opt(
        40.0, unit="s", lo=0.1, hi=MAX_RUN_S, doc="tracking run: two periods of the 0.05 Hz yaw"
    )
    robust_duration_s: float = opt(
        60.0, unit="s", lo=0.1, hi=MAX_RUN_S, doc="robustness run: pulses at 15, 30, 45 s"
    )
    stabilize_max_final_error_deg: float = opt(
        0.5, unit="deg", lo=0.0, lo_open=True, hi=180.0, doc="stabilize threshold"
    )
    track_max_rmse_deg: float = opt(
        1.0, unit="deg", lo=0.0, lo_open=True, hi=180.0, doc="track threshold (after settling)"
    )
    recovery_band_deg: float = opt(
        1.0, unit="deg", lo=0.0, lo_open=True, hi=180.0, doc="robust: recovered = error below"
    )
    max_recovery_time_s: float = opt(
        3.0, unit="s", lo=0.0, lo_open=True, hi=600.0, doc="robust threshold, from pulse start"
    )


@dataclass(frozen=True, kw_only=True)
class BridgeConfig:
    """The Quanser rig bridge (``qst-mav bridge``): board, channels, safety margins, link use."""

    board_type: str = opt("q8_usb", doc="Quanser HIL board type")
    board_identifier: str = opt("0", doc="which board of that type")
    encoder_yaw_channel: int = opt(0, lo=0, hi=63)
    encoder_pitch_channel: int = opt(1, lo=0, hi=63)
    encoder_roll_channel: int = opt(2, lo=0, hi=63)
    encoder_sign: V3 = opt(
        (1.0, 1.0, 1.0), length=3, lo=-1.0, hi=1.0, doc="+1 or -1 per encoder (yaw, pitch, roll)"
    )
    motor_front_channel: int = opt(0, lo=0, hi=63, doc="analog output to the front amplifier")
    motor_back_channel: int = opt(1, lo=0, hi=63)
    motor_left_channel: int = opt(2, lo=0, hi=63)
    motor_right_channel: int = opt(3, lo=0, hi=63)
    amplifier_gain: float = opt(
        3.0, lo=0.0, lo_open=True, hi=100.0, doc="motor volts per DAC volt (VoltPAQ: 3)"
    )
    amplifier_enable_channel: int = opt(
        -1, lo=-1, hi=63, doc="digital output enabling the amplifier; -1 = none (wired on)"
    )
    range_margin_rad: float = opt(
        2.0 * DEG,
        key="range_margin_deg",
        unit="rad",
        lo=0.0,
        hi=30.0,
        scale=DEG,
        doc="encoder beyond the hard stop by this much = fault, motors safe",
    )
    hil_watchdog_s: float = opt(
        0.1, unit="s", lo=0.0, lo_open=True, hi=10.0, doc="the board's own output watchdog"
    )
    read_rate_hz: float = opt(
        500.0, unit="Hz", lo=10.0, hi=5000.0, doc="encoder reads for the range check"
    )
    link_usage: float = opt(
        0.8, lo=0.1, hi=1.0, doc="fraction of the serial line the streams may fill"
    )


@dataclass(frozen=True, kw_only=True)
class Config:
    """A whole qst-mav configuration."""

    plant: PlantConfig
    actuators: ActuatorConfig
    controller: ControllerConfig
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    bridge: BridgeConfig = field(default_factory=BridgeConfig)
    source: str = field(default="<defaults>", metadata={"internal": True})

    # Derived quantities, computed here once so every consumer agrees.

    def torque_limits_nm(self) -> V3:
        """Per-axis torque limits: the controller's if set, else the actuators' authority."""
        if self.controller.torque_limit_nm is not None:
            return self.controller.torque_limit_nm
        return actuator_torque_authority(self.actuators)

    def stale_timeout_s(self) -> float:
        if self.failsafe.stale_timeout_s is not None:
            return self.failsafe.stale_timeout_s
        return 4.0 / self.link.attitude_rate_hz

    def estimator_attitude_noise_rad(self) -> float:
        """Attitude measurement noise: configured, else one encoder count / sqrt(12)."""
        if self.estimator.attitude_noise_rad is not None:
            return self.estimator.attitude_noise_rad
        n = self.sensors.encoder_counts_per_rev
        if n > 0:
            return 2.0 * math.pi / n / math.sqrt(12.0)
        return max(self.sensors.attitude_noise_rad, 1e-4)


def actuator_torque_authority(a: ActuatorConfig) -> V3:
    """Largest torque per axis the actuators can make alone (N m).

    Quanser: roll/pitch from opposite motors at +/-V_max, ``L Kf 2 V_max``; yaw from all four,
    ``Kt 4 V_max`` (1.12, 1.12, 0.35 N m for the rig). Rotor model: one rotor pair at full
    speed, eq 10-12.
    """
    if a.kind == "quanser":
        rp = a.arm_length_m * a.kf_n_per_v * 2.0 * a.voltage_limit_v
        return (rp, rp, a.kt_nm_per_v * 4.0 * a.voltage_limit_v)
    if a.kind == "rotor":
        w2 = a.max_rotor_speed_rad_s**2
        rp = a.arm_length_m * a.thrust_factor * w2
        return (rp, rp, 2.0 * a.drag_factor * w2)
    return a.torque_limit_nm


# ---- loading ---------------------------------------------------------------------------------

T = TypeVar("T")


def _check_euler(path: str, c: ControllerConfig) -> None:
    """The Euler-angle law reads lambda, k1, k2 only: a quaternion-law term in its config would
    silently fly other gains than the file says."""
    if c.kind != "euler-sta":
        return
    extra = [
        key
        for key, on in (
            ("k3", any(c.k3)),
            ("k4", any(c.k4)),
            ("perturbation_filter_s", c.perturbation_filter_s > 0.0),
            ("decoupled", c.decoupled),
            ("surface", c.surface != "linear"),
        )
        if on
    ]
    if extra:
        raise _fail(
            path,
            f"controller.{extra[0]}",
            f'kind = "euler-sta" takes lambda, k1 and k2 only; {", ".join(extra)} '
            f'belong{"s" if len(extra) == 1 else ""} to the quaternion law (kind = "sta")',
        )


def _fail(path: str, key: str, msg: str) -> ConfigError:
    return ConfigError(f"{path}: [{key}] {msg}")


def _describe(f: Any) -> str:
    md = f.metadata
    parts = []
    if md.get("choices"):
        parts.append("one of " + ", ".join(repr(c) for c in md["choices"]))
    lo, hi = md.get("lo"), md.get("hi")
    if lo is not None and hi is not None:
        parts.append(f"in {'(' if md.get('lo_open') else '['}{lo}, {hi}]")
    return "; ".join(parts)


def _check_number(v: Any, f: Any, where: str, path: str, integer: bool) -> float:
    md = f.metadata
    if (
        isinstance(v, bool)
        or not isinstance(v, int | float)
        or (integer and not isinstance(v, int))
    ):
        want = "an integer" if integer else "a number"
        raise _fail(path, where, f"expected {want}, got {type(v).__name__} {v!r}")
    if isinstance(v, float) and not math.isfinite(v):
        raise _fail(path, where, f"expected a finite number, got {v!r}")
    lo, hi = md.get("lo"), md.get("hi")
    if lo is not None and (v < lo or (md.get("lo_open") and v == lo)):
        raise _fail(path, where, f"value {v!r} is out of range: expected {_describe(f)}")
    if hi is not None and v > hi:
        raise _fail(path, where, f"value {v!r} is out of range: expected {_describe(f)}")
    return v


def _convert(v: Any, f: Any, tp: Any, where: str, path: str) -> Any:
    md = f.metadata
    origin = get_origin(tp)
    args = get_args(tp)
    if origin is not None and type(None) in args:  # Optional[X]
        inner = [a for a in args if a is not type(None)]
        return _convert(v, f, inner[0], where, path)
    if tp is bool:
        if not isinstance(v, bool):
            raise _fail(path, where, f"expected true or false, got {v!r}")
        return v
    if tp is int:
        return int(_check_number(v, f, where, path, integer=True))
    if tp is float:
        return float(_check_number(v, f, where, path, integer=False)) * md.get("scale", 1.0)
    if tp is str:
        if not isinstance(v, str):
            raise _fail(path, where, f"expected a string, got {type(v).__name__} {v!r}")
        if md.get("choices") and v not in md["choices"]:
            raise _fail(path, where, f"{v!r} is not allowed: expected {_describe(f)}")
        return v
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis and is_dataclass(args[0]):
            if not isinstance(v, list):
                raise _fail(path, where, "expected an array of tables")
            item_cls: Any = args[0]
            return tuple(_section(item_cls, it, f"{where}[{i}]", path) for i, it in enumerate(v))
        if len(args) == 2 and args[1] is Ellipsis and args[0] is int:
            if not isinstance(v, list):
                raise _fail(path, where, f"expected an array of integers, got {v!r}")
            return tuple(int(_check_number(x, f, where, path, integer=True)) for x in v)
        n = md.get("length") or len(args)
        if not isinstance(v, list) or len(v) != n:
            raise _fail(path, where, f"expected an array of {n} numbers, got {v!r}")
        scale = md.get("scale", 1.0)
        return tuple(float(_check_number(x, f, where, path, integer=False)) * scale for x in v)
    raise TypeError(f"unsupported config type {tp!r}")  # pragma: no cover


def _table_type(tp: Any) -> Any:
    """``X`` for an optional table ``X | None`` whose X is a dataclass, else ``tp``."""
    args = [a for a in get_args(tp) if a is not type(None)]
    if get_origin(tp) is not None and len(args) == 1 and is_dataclass(args[0]):
        return args[0]
    return tp


def _section(cls: type[T], data: Any, where: str, path: str) -> T:
    if not isinstance(data, Mapping):
        raise _fail(path, where, f"expected a table, got {type(data).__name__}")
    hints = get_type_hints(cls)
    by_key: dict[str, Any] = {}
    for f in fields(cls):  # type: ignore[arg-type]
        if f.metadata.get("internal"):
            continue
        by_key[f.metadata.get("key") or f.name] = f
    unknown = [k for k in data if k not in by_key]
    if unknown:
        known = ", ".join(sorted(by_key))
        raise _fail(
            path,
            f"{where}.{unknown[0]}" if where else unknown[0],
            f"unknown key {unknown[0]!r}; known keys here: {known}",
        )
    kwargs: dict[str, Any] = {}
    for key, f in by_key.items():
        full = f"{where}.{key}" if where else key
        if key in data:
            tp = _table_type(hints[f.name])
            if is_dataclass(tp):
                kwargs[f.name] = _section(tp, data[key], full, path)  # type: ignore[arg-type]
            else:
                kwargs[f.name] = _convert(data[key], f, tp, full, path)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise _fail(
                path,
                full,
                "missing required key"
                + (
                    " (a table)"
                    if is_dataclass(hints[f.name])
                    else f" ({_describe(f) or hints[f.name]})"
                ),
            )
    return cls(**kwargs)


def _post_checks(cfg: Config, path: str) -> Config:
    for name, q in (
        ("plant", cfg.plant.initial_attitude),
        ("experiment", cfg.experiment.initial_attitude),
    ):
        n = math.sqrt(sum(x * x for x in q))
        if n < 0.5:
            raise _fail(
                path, f"{name}.initial_attitude", f"quaternion {q} is far from unit norm ({n:.3f})"
            )
        unit: V4 = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
        if name == "plant":
            cfg = replace(cfg, plant=replace(cfg.plant, initial_attitude=unit))
        else:
            cfg = replace(cfg, experiment=replace(cfg.experiment, initial_attitude=unit))
    c = cfg.controller
    table = c.kind.replace("-", "_")
    if c.kind in ("px4-cascade", "lqr", "geometric") and getattr(c, table) is None:
        raise _fail(
            path,
            f"controller.{table}",
            f"missing required table: controller.kind = {c.kind!r} takes its gains from it",
        )
    _check_euler(path, c)  # first: its terms are refused whatever the discretization
    if c.discretization != "proper" and any(c.k3 + c.k4):
        raise _fail(path, "controller.k3", 'k3 and k4 need discretization = "proper"')
    if c.discretization != "proper" and c.perturbation_filter_s > 0.0:
        raise _fail(path, "controller.perturbation_filter_s", 'it needs discretization = "proper"')
    if c.decoupled and c.error != "multiplicative":
        raise _fail(path, "controller.decoupled", 'it needs error = "multiplicative"')
    if c.decoupled and c.discretization == "explicit":
        raise _fail(
            path, "controller.decoupled", 'it needs discretization = "implicit" or "proper"'
        )
    if c.surface == "limited" and c.error != "multiplicative":
        raise _fail(
            path, "controller.surface", 'surface = "limited" needs error = "multiplicative"'
        )
    a = cfg.actuators
    if a.kind == "quanser" and a.bias_voltage_v >= a.voltage_limit_v:
        raise _fail(
            path,
            "actuators.bias_voltage_v",
            f"bias {a.bias_voltage_v} V must be below the limit {a.voltage_limit_v} V",
        )
    return cfg


def load_dict(data: Mapping[str, Any], source: str = "<dict>") -> Config:
    """Build a Config from already-parsed TOML data (source names it in errors)."""
    cfg = _section(Config, data, "", source)
    return _post_checks(replace(cfg, source=source), source)


# ---- shipped configurations ------------------------------------------------------------------

SHIPPED_DIR = Path(__file__).resolve().parent / "data"  # in a checkout a symlink to configs/


def shipped_names() -> list[str]:
    """Names of the configurations shipped with the package (``quanser_3dof``, ...)."""
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.toml"))


def is_name(text: str) -> bool:
    """A bare configuration name (no path separator, no ``.toml``), not a path."""
    return bool(text) and not any(c in text for c in "/\\") and not text.endswith(".toml")


def resolve_path(path: str | Path) -> Path:
    """The file a ``--config`` value means: a bare name (``quanser_3dof``) is the shipped
    configuration of that name, anything else is a path (relative to the working folder).
    An unknown name is a ConfigError that lists the shipped ones."""
    text = str(path)
    if not is_name(text):
        return Path(path)
    p = SHIPPED_DIR / f"{text}.toml"
    if not p.is_file():
        names = ", ".join(shipped_names()) or "none found in " + str(SHIPPED_DIR)
        raise ConfigError(
            f"{text!r} is not a shipped configuration (shipped: {names}); "
            "a file needs a path (./NAME.toml)"
        )
    return p.resolve()


def header_line(path: Path) -> str:
    """The first line of a configuration file's leading comment, without the ``#``."""
    with open(path, encoding="utf-8") as fh:
        first = fh.readline().strip()
    return first.lstrip("#").strip() if first.startswith("#") else ""


def load(path: str | Path) -> Config:
    """Load and validate a TOML configuration file (or a shipped one by name, see
    :func:`resolve_path`)."""
    p = resolve_path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        bad = exc.object[exc.start : exc.start + 1].hex()
        raise ConfigError(
            f"{p}: not UTF-8 text (TOML must be): byte 0x{bad} at offset {exc.start}"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return load_dict(data, str(p))


# ---- display ---------------------------------------------------------------------------------


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, tuple):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return repr(v) if isinstance(v, str) else str(v)


def describe(cfg: Config) -> list[tuple[str, str, str, str]]:
    """Rows (key, value, unit, note) of the resolved configuration, SI units."""
    rows: list[tuple[str, str, str, str]] = []

    def walk(obj: Any, prefix: str) -> None:
        for f in fields(obj):
            if f.metadata.get("internal"):
                continue
            v = getattr(obj, f.name)
            name = f"{prefix}.{f.name.rstrip('_')}" if prefix else f.name
            if is_dataclass(v):
                walk(v, name)
            elif isinstance(v, tuple) and v and is_dataclass(v[0]):
                for i, item in enumerate(v):
                    walk(item, f"{name}[{i}]")
            else:
                rows.append(
                    (
                        name,
                        "absent" if v is None else _fmt(v),
                        f.metadata.get("unit", ""),
                        f.metadata.get("doc", ""),
                    )
                )

    walk(cfg, "")
    tl = cfg.torque_limits_nm()
    rows.append(("derived.torque_limits", _fmt(tl), "N m", "controller saturation"))
    rows.append(("derived.stale_timeout", _fmt(cfg.stale_timeout_s()), "s", ""))
    rows.append(
        ("derived.estimator_attitude_noise", _fmt(cfg.estimator_attitude_noise_rad()), "rad", "")
    )
    return rows


def to_jsonable(cfg: Config) -> dict[str, Any]:
    """Nested dict of the resolved configuration (SI), for logs and metrics files."""

    def conv(obj: Any) -> Any:
        if is_dataclass(obj):
            return {f.name.rstrip("_"): conv(getattr(obj, f.name)) for f in fields(obj)}
        if isinstance(obj, tuple):
            return [conv(x) for x in obj]
        return obj

    out: dict[str, Any] = conv(cfg)
    return out
