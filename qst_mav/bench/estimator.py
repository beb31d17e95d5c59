"""``qst-mav bench estimator``: rate estimators on the SITL plant, in both modes.

The plant (``Plant``, the rig's configuration by default) runs in-process, driven by
a multi-sine torque with a few sharp torque pulses on top and a weak PD centring on the true
attitude that keeps pitch and roll inside the rig's +/-37.5 deg; yaw turns freely. The
sensors are sampled at ``sensors.attitude_rate_hz`` (and ``imu_rate_hz``) and every method
sees the same samples:

- ``attitude-only``: the rig's encoders (8192 counts/rev) only.
- ``gyro``: the same encoders plus a gyro (``sensors.gyro = true``, the configured noise
  density and bias random walk, and a turn-on bias of :data:`GYRO_BIAS_RAD_S` unless the
  configuration sets one).

Metrics, per method, after :data:`SETTLE_S`:

- ``rms_rad_s``: RMS over the samples and the three body axes of ``omega_hat - omega``;
- ``lag_ms``: the cross-correlation peak, the delay tau that maximizes the normalized
  correlation of ``omega_hat(t_k)`` with ``omega(t_k - tau)`` (truth from every plant step,
  interpolated, tau on a 0.05 ms grid);
- ``cost_us``: wall time per ``update`` (with ``command_torque`` counted in), replaying
  the recorded events through fresh estimators, each chunk of :data:`COST_CHUNK` events
  timed at its fastest of :data:`COST_REPEATS` replays (the machine is shared).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from qst_mav import config as config_mod
from qst_mav import quat
from qst_mav.config import Config, ConfigError, actuator_torque_authority
from qst_mav.estimation.baselines import (
    LevantDifferentiator,
    QuanserFilter,
    RawDifference,
    RawGyro,
)
from qst_mav.estimation.factory import estimator_from_config
from qst_mav.quat import Vec3
from qst_mav.samples import AttitudeSample, GyroSample

SETTLE_S = 1.0
COST_REPEATS = 5
COST_CHUNK = 250
GYRO_BIAS_RAD_S: Vec3 = (0.02, -0.015, 0.01)
# Levant's differentiator's jerk bound: the best of 30..3000 rad/s^3 on this trajectory.
LEVANT_JERK_BOUND = 300.0
LAG_GRID_MS = np.arange(-20.0, 40.0001, 0.05)


class _Method(Protocol):
    def update(self, sample: AttitudeSample | GyroSample, t_s: float) -> Any: ...


@dataclasses.dataclass(frozen=True, slots=True)
class TorqueCommand:
    """The torque the bench's controller commanded at ``t_s`` (controls times authority)."""

    t_s: float
    tau_nm: Vec3


Event = AttitudeSample | GyroSample | TorqueCommand


@dataclasses.dataclass
class Run:
    """One simulated run: samples and commands in order, truth at every plant step."""

    samples: list[Event]
    truth_t_s: np.ndarray
    truth_omega: np.ndarray
    true_bias: dict[float, Vec3]  # at each gyro sample's time
    max_tilt_deg: float


# ---- the trajectory --------------------------------------------------------------------------


def _torque_profile(cfg: Config, rng: np.random.Generator) -> Callable[[float], np.ndarray]:
    """Multi-sine torques plus pulses (N m, body), random phases from rng.

    Angle amplitudes per frequency are chosen, torque amplitudes follow from the inertia
    (``J (2 pi f)^2 theta``), then scaled to 60 % of the actuators' authority.
    """
    j = np.array(cfg.plant.inertia_kg_m2)
    freqs = np.array([0.23, 0.61, 1.37, 2.9, 5.3, 8.1])
    tilt_deg = np.array([6.0, 3.0, 1.5, 0.5, 0.15, 0.06])
    yaw_deg = np.array([40.0, 10.0, 2.0, 0.6, 0.2, 0.06])
    amp_rad = np.radians(np.stack([tilt_deg, tilt_deg, yaw_deg]))  # (3 axes, freqs)
    w = 2.0 * math.pi * freqs
    tau_amp = j[:, None] * w[None, :] ** 2 * amp_rad
    authority = np.array(actuator_torque_authority(cfg.actuators))
    scale = np.minimum(1.0, 0.6 * authority / tau_amp.sum(axis=1))
    tau_amp *= scale[:, None]
    phase = rng.uniform(0.0, 2.0 * math.pi, tau_amp.shape)
    pulse_axis = rng.integers(0, 3, 64)
    pulse_sign = rng.choice([-1.0, 1.0], 64)

    def tau(t: float) -> np.ndarray:
        out = (tau_amp * np.sin(w[None, :] * t + phase)).sum(axis=1)
        # A sharp 80 ms torque pulse every 2 s (the kind of step a controller makes).
        k = int(t // 2.0)
        if 1.0 <= t - 2.0 * k < 1.08:
            out[pulse_axis[k % 64]] += pulse_sign[k % 64] * 0.3 * authority[pulse_axis[k % 64]]
        return out

    return tau


def simulate(cfg: Config, *, gyro: bool, duration_s: float, seed: int) -> Run:
    """Run the SITL plant through the trajectory and record samples and truth."""
    from qst_mav.sitl.plant import Plant  # the plant is the SITL's; imported only when benchmarking

    sc = cfg.sensors
    if gyro:
        bias = sc.gyro_initial_bias_rad_s
        if bias == (0.0, 0.0, 0.0):
            bias = GYRO_BIAS_RAD_S
        sc = dataclasses.replace(sc, gyro=True, gyro_initial_bias_rad_s=bias)
    else:
        sc = dataclasses.replace(sc, gyro=False)
    cfg = dataclasses.replace(cfg, sensors=sc)
    # The trajectory depends on the seed only, so both modes see the same motion.
    tau_of_t = _torque_profile(cfg, np.random.default_rng(seed))
    plant = Plant.from_config(cfg, np.random.default_rng(seed + 1))
    j = np.array(cfg.plant.inertia_kg_m2)
    kp, kd = j * 16.0, j * 2.0 * 0.7 * 4.0  # centring: 4 rad/s natural frequency
    kp[2] = 0.0  # yaw turns freely, only damped
    att_dt = 1.0 / sc.attitude_rate_hz
    imu_dt = 1.0 / sc.imu_rate_hz
    authority = np.array(plant.authority_nm)
    samples: list[Event] = []
    true_bias: dict[float, Vec3] = {}
    n_steps = round(duration_s / plant.step_s)
    truth_t = np.empty(n_steps + 1)
    truth_w = np.empty((n_steps + 1, 3))
    truth_t[0], truth_w[0] = 0.0, plant.omega_rad_s
    next_att, next_imu = 0.0, 0.0
    max_tilt = 0.0
    eps = 1e-9
    for k in range(1, n_steps + 1):
        t = plant.t_s
        if gyro and t >= next_imu - eps:
            g = plant.measure_gyro()
            samples.append(g)
            true_bias[g.t_s] = plant.gyro_bias_rad_s
            next_imu += imu_dt
        if t >= next_att - eps:
            samples.append(plant.measure_attitude())
            next_att += att_dt
            # The torque changes at the attitude rate, as a controller's would.
            e = np.array(quat.to_rotvec(quat.canonical(plant.q)))
            e[2] = 0.0
            tau = tau_of_t(t) - kp * e - kd * np.array(plant.omega_rad_s)
            c = np.clip(tau / authority, -1.0, 1.0)
            plant.command_controls(tuple(c))
            # What the companion's own allocation (the same qst_mav.allocation code) says the
            # actuators will make of it: the demand after the mixer's limits.
            samples.append(TorqueCommand(t, plant.commanded_torque_nm))
        plant.step()
        r, p, _ = quat.to_euler(plant.q)
        max_tilt = max(max_tilt, abs(r), abs(p))
        truth_t[k], truth_w[k] = plant.t_s, plant.omega_rad_s
    return Run(samples, truth_t, truth_w, true_bias, math.degrees(max_tilt))


# ---- metrics ---------------------------------------------------------------------------------


def _feed(method: Any, s: Event) -> Any:
    if isinstance(s, TorqueCommand):
        method.command_torque(s.tau_nm, s.t_s)
        return None
    return method.update(s, s.t_s)


def replay(method: _Method, samples: list[Event]) -> np.ndarray:
    """Rate estimate after every attitude sample (the controller's cycle), (N, 3)."""
    out = []
    for s in samples:
        r = _feed(method, s)
        if isinstance(s, AttitudeSample):
            out.append(r.omega_rad_s if hasattr(r, "omega_rad_s") else r)
    return np.array(out, dtype=np.float64)


def cost_us(factory: Callable[[], _Method], samples: list[Event]) -> float:
    """Wall time per ``update`` over the events a method consumes (a ``command_torque``
    call counts towards the update of its cycle).

    The machine is shared, so each run of :data:`COST_CHUNK` consecutive events keeps its
    fastest of :data:`COST_REPEATS` replays; the per-call cost is their total over the count.
    """
    n_chunks = (len(samples) + COST_CHUNK - 1) // COST_CHUNK
    best = [math.inf] * n_chunks
    for _ in range(COST_REPEATS):
        m = factory()
        for c in range(n_chunks):
            chunk = samples[c * COST_CHUNK : (c + 1) * COST_CHUNK]
            t0 = time.perf_counter()
            for s in chunk:
                _feed(m, s)
            best[c] = min(best[c], time.perf_counter() - t0)
    n_updates = sum(1 for s in samples if not isinstance(s, TorqueCommand))
    return sum(best) / n_updates * 1e6


def lag_ms(t: np.ndarray, est: np.ndarray, truth_t: np.ndarray, truth_w: np.ndarray) -> float:
    """Delay (ms) maximizing the normalized cross-correlation of est with the truth."""
    e = est - est.mean(axis=0)
    best, best_tau = -math.inf, math.nan
    for tau_ms in LAG_GRID_MS:
        tt = t - tau_ms * 1e-3
        w = np.stack([np.interp(tt, truth_t, truth_w[:, i]) for i in range(3)], axis=1)
        w -= w.mean(axis=0)
        c = float(np.sum(e * w)) / math.sqrt(float(np.sum(w * w)) * float(np.sum(e * e)))
        if c > best:
            best, best_tau = c, round(float(tau_ms), 3)
    return best_tau


def evaluate(
    name: str,
    factory: Callable[[], _Method],
    run: Run,
    uses: tuple[type, ...] = (AttitudeSample, GyroSample),
    *,
    with_cost: bool = True,
) -> dict[str, float | str]:
    """One row; ``uses`` is the event types the method consumes (its cost is per use)."""
    att_t = np.array([s.t_s for s in run.samples if isinstance(s, AttitudeSample)])
    events = [x for x in run.samples if isinstance(x, uses)]
    est = replay(factory(), events)
    truth = np.stack([np.interp(att_t, run.truth_t_s, run.truth_omega[:, i]) for i in range(3)], 1)
    keep = att_t >= SETTLE_S
    rms = float(np.sqrt(np.mean(np.square(est[keep] - truth[keep]))))
    return {
        "method": name,
        "rms_rad_s": rms,
        "lag_ms": lag_ms(att_t[keep], est[keep], run.truth_t_s, run.truth_omega),
        "cost_us": cost_us(factory, events) if with_cost else math.nan,
    }


Factory = Callable[[], _Method]


def methods(cfg: Config, gyro: bool) -> list[tuple[str, Factory, tuple[type, ...]]]:
    """(name, factory, sample types used) of every method compared in a mode."""
    mode = "gyro" if gyro else "attitude-only"
    kcfg = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, mode=mode))
    att: tuple[type, ...] = (AttitudeSample,)
    out: list[tuple[str, Factory, tuple[type, ...]]] = []
    if gyro:
        out.append(("raw gyro", RawGyro, (AttitudeSample, GyroSample)))
    both: tuple[type, ...] = (AttitudeSample, GyroSample)

    def kalman() -> _Method:
        return estimator_from_config(kcfg)

    def levant() -> _Method:
        return LevantDifferentiator(LEVANT_JERK_BOUND)

    out += [
        ("raw differencing", RawDifference, att),
        ("Quanser 2nd-order filter", QuanserFilter, att),
        (f"Levant differentiator (L = {LEVANT_JERK_BOUND:g})", levant, att),
        (f"Kalman ({mode})", kalman, both),
        (f"Kalman ({mode}) + torque commands", kalman, (*both, TorqueCommand)),
    ]
    return out


def measure(cfg: Config, *, duration_s: float, seed: int) -> dict[str, Any]:
    modes: dict[str, list[dict[str, float | str]]] = {}
    info: dict[str, Any] = {}
    for gyro in (False, True):
        mode = "gyro" if gyro else "attitude-only"
        print(f"qst-mav bench estimator: simulating {duration_s:g} s, {mode} ...", file=sys.stderr)
        run = simulate(cfg, gyro=gyro, duration_s=duration_s, seed=seed)
        modes[mode] = [evaluate(n, f, run, u) for n, f, u in methods(cfg, gyro)]
        info[mode] = {"max_tilt_deg": run.max_tilt_deg}
        if gyro:
            info[mode]["bias_5s"] = _bias_at(cfg, run, 5.0)
    return {"modes": modes, "_info": info}


def _bias_at(cfg: Config, run: Run, t_s: float) -> tuple[Vec3, Vec3]:
    """The gyro-mode filter's bias estimate at t_s, and the true bias then."""
    kcfg = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, mode="gyro"))
    est = estimator_from_config(kcfg)
    b: Vec3 = (0.0, 0.0, 0.0)
    true_b = (0.0, 0.0, 0.0)
    for s in run.samples:
        if s.t_s > t_s:
            break
        if isinstance(s, GyroSample):
            true_b = run.true_bias[s.t_s]
        if not isinstance(s, TorqueCommand):
            b = est.update(s, s.t_s).bias_rad_s
    return b, true_b


# ---- command line ----------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print JSON only")
    p.add_argument("--seed", type=int, default=1, help="trajectory and sensor-noise seed")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds per mode")
    p.add_argument(
        "--config",
        default="quanser_3dof",
        help="configuration (shipped name or file) of plant, sensors and estimator "
        "(default: the rig's, quanser_3dof)",
    )


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.duration) and SETTLE_S + 1.0 <= args.duration <= 3600.0):
        print(
            f"qst-mav bench estimator: --duration must be in [{SETTLE_S + 1.0:g}, 3600] s",
            file=sys.stderr,
        )
        return 2
    if args.seed < 0:
        print(f"qst-mav bench estimator: --seed must be >= 0, got {args.seed}", file=sys.stderr)
        return 2
    try:
        cfg = config_mod.load(args.config)
    except ConfigError as exc:
        print(f"qst-mav bench estimator: {exc}", file=sys.stderr)
        return 2
    res = measure(cfg, duration_s=args.duration, seed=args.seed)
    info = res.pop("_info")
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    for mode, rows in res["modes"].items():
        print(f"\n{mode} (max tilt {info[mode]['max_tilt_deg']:.1f} deg)")
        print(f"  {'method':<42} {'RMS rad/s':>10} {'lag ms':>8} {'us/update':>10}")
        for r in rows:
            print(
                f"  {r['method']:<42} {r['rms_rad_s']:>10.4f} {r['lag_ms']:>8.2f} "
                f"{r['cost_us']:>10.1f}"
            )
    b_est, b_true = info["gyro"]["bias_5s"]
    err = math.dist(b_est, b_true) / math.hypot(*b_true)
    print(
        f"\ngyro bias at 5 s: estimate ({', '.join(f'{v:.4f}' for v in b_est)}) rad/s, "
        f"true ({', '.join(f'{v:.4f}' for v in b_true)}), error {100 * err:.1f} % (target 10 %)"
    )
    for line in _targets(res["modes"]):
        print(line)
    return 0


def _targets(modes: dict[str, list[dict[str, Any]]]) -> list[str]:
    """The issue's targets against this run's rows."""
    out = []
    a = {r["method"]: r for r in modes["attitude-only"]}
    g = {r["method"]: r for r in modes["gyro"]}
    qf = a["Quanser 2nd-order filter"]
    for name in ("Kalman (attitude-only)", "Kalman (attitude-only) + torque commands"):
        r = a[name]
        ratio = r["rms_rad_s"] / qf["rms_rad_s"]
        ok = ratio <= 0.5 and r["lag_ms"] <= qf["lag_ms"]
        out.append(
            f"{name}: RMS {ratio:.2f} x Quanser's (target <= 0.5) at lag {r['lag_ms']:.2f} ms "
            f"(Quanser {qf['lag_ms']:.2f}): {'met' if ok else 'NOT met'}"
        )
    raw = g["raw gyro"]["rms_rad_s"]
    r = g["Kalman (gyro)"]
    out.append(
        f"Kalman (gyro): RMS {r['rms_rad_s']:.4f} against raw gyro {raw:.4f}: "
        f"{'met' if r['rms_rad_s'] < raw else 'NOT met'}"
    )
    worst = max(
        float(r["cost_us"]) for rows in modes.values() for r in rows if "Kalman" in r["method"]
    )
    out.append(f"Kalman cost: at most {worst:.1f} us per update (target 50): ")
    out[-1] += "met" if worst <= 50.0 else "NOT met"
    return out
