"""The estimator built from a :class:`~qst_mav.config.Config` (the wiring: the estimator
itself never sees the configuration)."""

from __future__ import annotations

import math

from qst_mav.config import Config, actuator_torque_authority
from qst_mav.estimation.kalman import RateEstimator


def estimator_from_config(cfg: Config) -> RateEstimator:
    """Build from ``cfg.estimator``; noise defaults come from the sensor section.

    Attitude noise: :meth:`Config.estimator_attitude_noise_rad` (one encoder count over
    sqrt(12) on the rig). Gyro noise per sample: ``gyro_noise_rad_s`` if set, else
    ``gyro_noise_density * sqrt(sensors.imu_rate_hz)`` (white noise sampled at that rate).
    """
    e = cfg.estimator
    gyro_sigma = e.gyro_noise_rad_s
    if gyro_sigma is None:
        gyro_sigma = e.gyro_noise_density * math.sqrt(cfg.sensors.imu_rate_hz)
    return RateEstimator(
        inertia_kg_m2=cfg.plant.inertia_kg_m2,
        actuator_time_constant_s=cfg.actuators.time_constant_s,
        torque_limit_nm=actuator_torque_authority(cfg.actuators),
        disturbance_jerk_psd=e.disturbance_jerk_psd,
        mode=e.mode,
        attitude_noise_rad=cfg.estimator_attitude_noise_rad(),
        gyro_noise_rad_s=gyro_sigma,
        gyro_bias_random_walk=e.gyro_bias_random_walk,
        angular_jerk_psd=e.angular_jerk_psd,
        gate_sigma=e.gate_sigma,
        max_gap_s=e.max_gap_s,
        initial_rate_std_rad_s=e.initial_rate_std_rad_s,
        initial_accel_std_rad_s2=e.initial_accel_std_rad_s2,
        initial_bias_std_rad_s=e.initial_bias_std_rad_s,
        outlier_reset_count=e.outlier_reset_count,
    )
