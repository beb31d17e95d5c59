"""The comparison's scenarios: each a named, documented entry of :data:`SCENARIOS`.

A scenario says what one run flies, given the run's seed: the shipped configuration it starts
from, the changes both sides see (``changes``: the companion's configuration *and* the
vehicle's), the changes only the vehicle sees (``plant_changes``: a plant that differs from
what the controller was told), the start attitude, the reference, and the link between them.
Every run is judged on the plant's ground truth, never on the estimate.

Random draws (start attitudes, disturbance phases) come from a generator seeded with
``[seed, SCENARIO_STREAM]``, independent of the plant's own sensor and disturbance streams
(seeded with ``seed``). Where a scenario draws nothing and the plant has no noise (the rig's
encoders are deterministic), every seed flies the same run; the scenario's doc says so.

All scenarios run in process (:func:`qst_mav.experiments.inprocess.run`), including the three
link scenarios: their loss, delay and jitter are modelled at the message level by
:mod:`qst_mav.experiments.netem` (every ATTITUDE_QUATERNION down and every
SET_ACTUATOR_CONTROL_TARGET up), not flown through the UDP relay; docs/COMPARISON.md says why.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from qst_mav import quat
from qst_mav.experiments.netem import LinkModel
from qst_mav.quat import Quat

# The recommended rig config (the gain designer's output); `sta` flies its [controller].
RIG = "quanser_3dof_designed"
FREE_BODY = "free_body"
SCENARIO_STREAM = 0x5CE7
PAPER_START: Quat = quat.normalize((0.96, 0.2, 0.2, -0.1))
TILT_DEG = 20.0  # random rig starts: roll and pitch in +/-TILT_DEG (the stops are at 37.5)
YAW_DEG = 30.0  # ... and yaw in +/-YAW_DEG
RIG_INERTIA = (0.0552, 0.0552, 0.110)
RIG_MOTOR_LAG_S = 0.0048
RIG_ENCODER_COUNTS = 8192
PULSE_NM = 0.3
CONSTANT_NM = 0.1
SINE_NM = 0.1
SINE_HZ = 0.5


@dataclass(frozen=True)
class Spec:
    """What one run of a scenario flies."""

    initial_q: Quat
    base: str = RIG
    changes: Mapping[str, Any] = field(default_factory=dict)
    plant_changes: Mapping[str, Any] = field(default_factory=dict)
    reference: str = "hold"
    link: LinkModel | None = None
    rmse_after_settle: bool = False
    settle_end_s: float | None = None


Build = Callable[[np.random.Generator, float], Spec]


@dataclass(frozen=True)
class Scenario:
    """A registry entry: ``build(rng, duration_s)`` gives the run's :class:`Spec`;
    ``metrics`` are the columns the summary shows for it (besides the common ones)."""

    name: str
    doc: str
    build: Build
    metrics: tuple[str, ...]


def random_tilt(rng: np.random.Generator, tilt_deg: float = TILT_DEG) -> Quat:
    """A rig start: ZYX roll and pitch uniform in +/-tilt_deg, yaw in +/-YAW_DEG."""
    r, p = rng.uniform(-tilt_deg, tilt_deg, 2)
    y = rng.uniform(-YAW_DEG, YAW_DEG)
    return quat.from_euler(math.radians(r), math.radians(p), math.radians(y))


def random_attitude(rng: np.random.Generator) -> Quat:
    """An attitude uniform on SO(3): a normalized 4-D Gaussian (Shoemake's method's
    equivalent), made canonical (w >= 0)."""
    v = rng.standard_normal(4)
    return quat.canonical(quat.normalize((float(v[0]), float(v[1]), float(v[2]), float(v[3]))))


def _scaled(v: tuple[float, ...], k: float) -> list[float]:
    return [k * x for x in v]


def _stabilize(rng: np.random.Generator, duration_s: float) -> Spec:
    return Spec(PAPER_START)


def _random_so3(rng: np.random.Generator, duration_s: float) -> Spec:
    return Spec(random_attitude(rng), base=FREE_BODY)


def _track(rng: np.random.Generator, duration_s: float) -> Spec:
    return Spec(quat.IDENTITY, reference="sine")


def _pulses(rng: np.random.Generator, duration_s: float) -> Spec:
    t = [duration_s * f for f in (0.25, 0.5, 0.75)]
    pulses = [
        {"t_s": t[0], "axis": "pitch", "magnitude_nm": PULSE_NM, "duration_s": 0.5},
        {"t_s": t[1], "axis": "roll", "magnitude_nm": PULSE_NM, "duration_s": 0.5},
        {"t_s": t[2], "axis": "roll+pitch", "magnitude_nm": PULSE_NM, "duration_s": 0.5},
    ]
    return Spec(
        random_tilt(rng, 5.0), plant_changes={"disturbance.pulses": pulses}, settle_end_s=t[0]
    )


def _constant(rng: np.random.Generator, duration_s: float) -> Spec:
    d = {"disturbance.constant_nm": [CONSTANT_NM] * 3}
    return Spec(random_tilt(rng), plant_changes=d)


def _sine(rng: np.random.Generator, duration_s: float) -> Spec:
    q0 = random_tilt(rng)
    phases = [float(x) for x in rng.uniform(0.0, 360.0, 3)]
    d = {
        "disturbance.sine_amplitude_nm": [SINE_NM] * 3,
        "disturbance.sine_frequency_hz": SINE_HZ,
        "disturbance.sine_phase_deg": phases,
    }
    return Spec(q0, plant_changes=d)


def _inertia(k: float) -> Build:
    def build(rng: np.random.Generator, duration_s: float) -> Spec:
        return Spec(
            random_tilt(rng), plant_changes={"plant.inertia_kg_m2": _scaled(RIG_INERTIA, k)}
        )

    return build


def _motor_lag(rng: np.random.Generator, duration_s: float) -> Spec:
    lag = {"actuators.time_constant_s": 4.0 * RIG_MOTOR_LAG_S}
    return Spec(random_tilt(rng), plant_changes=lag)


def _encoder_half(rng: np.random.Generator, duration_s: float) -> Spec:
    enc = {"sensors.encoder_counts_per_rev": RIG_ENCODER_COUNTS // 2}
    return Spec(random_tilt(rng), changes=enc)


def _link(model: LinkModel) -> Build:
    def build(rng: np.random.Generator, duration_s: float) -> Spec:
        return Spec(random_tilt(rng), link=model)

    return build


_SETTLE = ("settling_time_s", "overshoot_pct", "final_error_deg")
_ENTRIES = (
    Scenario(
        "stabilize",
        "rig, from the paper's start q = (0.96, 0.2, 0.2, -0.1) to level (every seed the same "
        "run: the rig has no noise besides the deterministic encoders)",
        _stabilize,
        _SETTLE,
    ),
    Scenario(
        "random-so3",
        "free body (configs/free_body.toml: ideal 2 N m actuators, gyro, attitude noise; `sta` "
        "flies the rig's default gains, the same inertia), from an attitude uniform on SO(3) "
        "to level",
        _random_so3,
        ("settling_time_s", "final_error_deg"),
    ),
    Scenario(
        "track",
        "rig, the paper's tracking sine (10, 10, 20 deg at 0.1, 0.1, 0.05 Hz), starting on the "
        "reference; RMSE over the whole run (every seed the same run)",
        _track,
        ("rmse_deg", "peak_error_deg"),
    ),
    Scenario(
        "pulses",
        f"rig, hold level from a tilt within +/-5 deg; {PULSE_NM} N m pulses of 0.5 s at 1/4 "
        "(pitch), 1/2 (roll) and 3/4 (both) of the run; recovery = back under 1 deg",
        _pulses,
        ("pulse_peak_deg", "pulse_recovery_s"),
    ),
    Scenario(
        "constant",
        f"rig, a constant {CONSTANT_NM} N m on every axis from a random tilt; steady error = "
        "largest error over the last 2 s",
        _constant,
        ("steady_error_deg", "settling_time_s"),
    ),
    Scenario(
        "sine-disturbance",
        f"rig, d = {SINE_NM} sin(2 pi {SINE_HZ} t + phase) N m on every axis, phases drawn per "
        f"seed (|d'| <= {2 * math.pi * SINE_HZ * SINE_NM:.3f} N m/s); random tilt start",
        _sine,
        ("steady_error_deg", "rmse_deg"),
    ),
    Scenario(
        "inertia+30",
        "rig, the plant's inertia 30 % above the controller's (and the estimator's); random tilt",
        _inertia(1.3),
        _SETTLE,
    ),
    Scenario(
        "inertia-30",
        "rig, the plant's inertia 30 % below the controller's; random tilt",
        _inertia(0.7),
        _SETTLE,
    ),
    Scenario(
        "motor-lag-4x",
        "rig, motor time constant 19.2 ms (4 x 4.8 ms) in the plant, 4.8 ms in the controller's "
        "and estimator's model; random tilt",
        _motor_lag,
        _SETTLE,
    ),
    Scenario(
        "encoder-half",
        "rig, encoders with half the resolution (4096 counts/rev, 0.088 deg per count), on "
        "both sides (the estimator's noise model follows); random tilt",
        _encoder_half,
        _SETTLE,
    ),
    Scenario(
        "loss-20",
        "rig, 20 % of the messages lost in each direction (in-process link model); random tilt",
        _link(LinkModel(loss=0.2)),
        _SETTLE,
    ),
    Scenario(
        "delay-15ms",
        "rig, every message 15 ms late in each direction (30 ms round trip; in-process link "
        "model); random tilt",
        _link(LinkModel(delay_s=0.015)),
        _SETTLE,
    ),
    Scenario(
        "jitter-30ms",
        "rig, every message late by U(0, 30 ms) in each direction, so they can overtake each "
        "other (in-process link model); random tilt",
        _link(LinkModel(jitter_s=0.030)),
        _SETTLE,
    ),
)
SCENARIOS: dict[str, Scenario] = {s.name: s for s in _ENTRIES}


def scenario_rng(seed: int) -> np.random.Generator:
    """The generator of a run's scenario draws (apart from the plant's streams)."""
    return np.random.default_rng([seed, SCENARIO_STREAM])


def spec_of(name: str, seed: int, duration_s: float) -> Spec:
    """The :class:`Spec` one run of scenario ``name`` flies."""
    return SCENARIOS[name].build(scenario_rng(seed), duration_s)
