"""The paper's four experiments (section V) as runs of the real stages, with their verdicts.

* ``stabilize`` (V.A, Figs 4-5): hold level from ``experiment.initial_attitude`` (the paper's
  q = (0.96, 0.2, 0.2, -0.1)); threshold: final error < 0.5 deg.
* ``track`` (V.B, Figs 6-7): ZYX sinusoids on roll, pitch and yaw (``experiment.track_*``) from
  the same start; threshold: RMSE after settling < 1 deg.
* ``robust`` (V.C, Figs 8-9): hold level with ``disturbance.pulses`` (15 s pitch, 30 s roll,
  45 s both); threshold: each pulse back under 1 deg within 3 s.
* ``singularity`` (V.D, Figs 10-13): a free body from theta = phi = 90 deg, psi = 180 deg,
  quaternion and Euler-angle laws; threshold: the quaternion law converges.

The rig experiments default to ``configs/quanser_3dof_designed.toml``, the gain designer's output
(proper discretization, decoupled sliding); docs/EXPERIMENTS.md has the paper's own gains' numbers
and the earlier default's (``configs/quanser_3dof_tuned.toml``, k1 retuned, implicit) too.

Each run derives its configuration from the user's (:mod:`qst_mav.configfile`): the discretization
asked for, the start attitude, no disturbance pulses except in ``robust``, and a stale-telemetry
timeout long enough for lockstep (vehicle time stops while the SITL waits for a command, so a
wall-clock timeout of 4 periods would fire on a busy machine and reset the estimator; the
in-process path has no such timer). It then flies the run over a transport (:data:`TRANSPORTS`),
turns the trace into ``metrics.json`` (:mod:`.metrics`) and figures (:mod:`.figures`).
"""

from __future__ import annotations

import importlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from qst_mav import config, configfile, quat
from qst_mav.config import Config
from qst_mav.errors import QstMavError
from qst_mav.experiments import figures, metrics
from qst_mav.experiments.inprocess import RunResult
from qst_mav.experiments.trace import Trace, write_csv
from qst_mav.quat import Quat

EXPERIMENTS = ("stabilize", "track", "robust", "singularity")
DISCRETIZATIONS = ("implicit", "explicit", "proper")
CONTROLLER_LABEL = {"quaternion": "quaternion controller", "euler": "Euler-angle controller"}
LOCKSTEP_STALE_TIMEOUT_S = 5.0

# transport name -> "module:function"; the function is ``run(request, progress) -> RunResult``.
# Another transport (the Quanser bridge's ``serial`` rig behind a pseudo-terminal) registers
# here by adding its line; the CLI offers every key.
TRANSPORTS: dict[str, str] = {
    "mavlink": "qst_mav.experiments.mavlink:run",
    "inprocess": "qst_mav.experiments.inprocess:run_request",
    "serial": "qst_mav.experiments.bridge_transport:run",
}


class TransportError(QstMavError, RuntimeError):
    """A transport could not fly the run (a subprocess failed, a log is missing)."""


@dataclass(frozen=True)
class RunRequest:
    """One flight: what every transport needs."""

    cfg: Config
    cfg_path: Path  # the derived configuration file (the SITL and the daemon read it)
    reference_spec: str  # ``qst-mav run --reference`` form
    initial_q: Quat
    duration_s: float
    seed: int
    controller: str  # "quaternion" (cfg's controller.kind) or "euler" (cfg has euler-sta)
    work_dir: Path  # where a transport may keep its raw logs


class Transport(Protocol):
    def __call__(self, req: RunRequest, progress: Callable[[float], None]) -> RunResult: ...


def transport(name: str) -> Transport:
    """The run function of a transport from :data:`TRANSPORTS`."""
    try:
        target = TRANSPORTS[name]
    except KeyError:
        raise ValueError(
            f"unknown transport {name!r}: expected one of {', '.join(TRANSPORTS)}"
        ) from None
    module, _, func = target.partition(":")
    fn: Transport = getattr(importlib.import_module(module), func)
    return fn


@dataclass(frozen=True)
class Plan:
    """What one experiment flies and how it is judged."""

    name: str
    default_config: str
    reference: str
    rmse_after_settle: bool
    keep_pulses: bool
    controllers: tuple[str, ...]
    duration_key: str  # the ExperimentConfig field with its default duration


_Q = ("quaternion",)
# The recommended rig config, the gain designer's output (its header; docs/EXPERIMENTS.md); the
# paper's Table II gains are configs/quanser_3dof.toml and the earlier default (k1 retuned,
# implicit) configs/quanser_3dof_tuned.toml, each flown with --config.
RIG = "quanser_3dof_designed"
PLANS: dict[str, Plan] = {
    "stabilize": Plan("stabilize", RIG, "hold", False, False, _Q, "duration_s"),
    "track": Plan("track", RIG, "sine", True, False, _Q, "track_duration_s"),
    "robust": Plan("robust", RIG, "hold", False, True, _Q, "robust_duration_s"),
    "singularity": Plan(
        "singularity", "free_body", "hold", False, False, ("quaternion", "euler"), "duration_s"
    ),
}


@dataclass(frozen=True)
class Options:
    """The command line of one ``qst-mav experiment`` call."""

    experiment: str
    config_path: Path | None = None
    out_dir: Path | None = None
    transport: str = "mavlink"
    discretization: str | None = None  # None = the config's
    seed: int = 0
    duration_s: float | None = None
    compare: bool = False
    overrides: tuple[tuple[str, Any], ...] = ()  # --set KEY=VALUE, applied last


@dataclass
class Check:
    """One threshold of the issue, with the measured value."""

    what: str
    ok: bool


@dataclass
class Outcome:
    """What one experiment produced."""

    out_dir: Path
    metrics: dict[str, Any]
    checks: list[Check] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    compare_metrics: dict[str, Any] | None = None

    @property
    def passed(self) -> bool:
        return all(c.ok for c in self.checks)


ProgressFactory = Callable[[str, float], Callable[[float], None]]


def _no_progress(label: str, total_s: float) -> Callable[[float], None]:
    return lambda t_s: None


def duration_of(plan: Plan, cfg: Config, override: float | None) -> float:
    if override is not None:
        return override
    return float(getattr(cfg.experiment, plan.duration_key))


def first_pulse_s(cfg: Config) -> float | None:
    p = cfg.disturbance.pulses
    return min(x.t_s for x in p) if p else None


def pulses_of(cfg: Config) -> list[metrics.Pulse]:
    return [metrics.Pulse(p.t_s, p.axis) for p in cfg.disturbance.pulses]


LOST_CONTROL_MARGIN_DEG = 1.0


def describe_failure(trace: Trace, m: dict[str, Any], result: RunResult) -> tuple[bool, str]:
    """Whether the Euler-angle run failed, and what happened, read from the record only.

    Failed means any of: it did not converge; a torque was not finite; or it lost control,
    driving the attitude *away* from the reference (the error rose more than
    :data:`LOST_CONTROL_MARGIN_DEG` above its initial value; from rest, a working controller
    only reduces it).
    """
    err = metrics.error_deg(trace)
    t = trace.t_s
    eul = np.degrees(quat.to_euler_batch(trace.q))
    e0 = float(err[0])
    i_max = int(np.nanargmax(err))
    lost = float(err[i_max]) > e0 + LOST_CONTROL_MARGIN_DEG
    finite = bool(np.all(np.isfinite(trace.tau_nm)))
    parts: list[str] = []
    if lost:
        back = np.nonzero((t > t[i_max]) & (err <= e0))[0]
        sat = float(np.mean(np.any(trace.saturated[: i_max + 1], axis=1)))
        r, p, y = eul[min(i_max, len(t) - 1)]
        parts.append(
            f"lost control: from rest at {e0:.0f} deg it drove the attitude away, to "
            f"{err[i_max]:.0f} deg at t = {t[i_max]:.2f} s (roll {r:.0f}, pitch {p:.0f}, "
            f"yaw {y:.0f} deg), the torque saturated in {100 * sat:.0f} % of the cycles until "
            "then; at pitch 90 deg roll and yaw are one rotation and the Euler-rate map is "
            "singular"
        )
        if len(back):
            parts.append(f"back under its initial error at t = {t[back[0]]:.2f} s")
    if not finite:
        i = int(np.argmax(~np.all(np.isfinite(trace.tau_nm), axis=1)))
        parts.append(f"the torque became non-finite at t = {t[i]:.3f} s")
    fe = m["final_error_deg"]
    fe_s = f"{fe:.2f} deg" if fe is not None else "undefined"
    if m["converged"]:
        ts = m["settling_time_s"]
        parts.append(
            f"it then converged: final error {fe_s}"
            + (f", settled (2 % band) at {ts:.2f} s" if ts is not None else "")
        )
    else:
        parts.append(
            f"did not converge: final error {fe_s} (mean of the last "
            f"{metrics.FINAL_WINDOW_S:g} s) after {t[-1] - t[0]:.1f} s"
        )
    if result.rejected:
        n = sum(result.rejected.values())
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(result.rejected.items()))
        parts.append(f"the pipeline refused {n} samples on the way ({reasons})")
    failed = lost or not finite or not m["converged"]
    return failed, "; ".join(parts)


def _checks(plan: Plan, cfg: Config, m: dict[str, Any]) -> list[Check]:
    e = cfg.experiment
    if plan.name == "stabilize":
        fe = m["final_error_deg"]
        lim = e.stabilize_max_final_error_deg
        ok = fe is not None and fe < lim
        return [Check(f"final error {_f(fe)} deg < {lim:g} deg", ok)]
    if plan.name == "track":
        r = m["rmse_deg"]
        lim = e.track_max_rmse_deg
        settled = m["settling_time_s"] is not None
        ok = r is not None and r < lim and settled
        return [
            Check(
                f"RMSE after settling {_f(r)} deg < {lim:g} deg"
                + ("" if settled else " (never settled: RMSE over the whole run)"),
                ok,
            )
        ]
    if plan.name == "robust":
        out = []
        if not m["disturbances"]:
            out.append(Check("the configuration has disturbance pulses", False))
        for d in m["disturbances"]:
            rt = d["recovery_time_s"]
            ok = rt is not None and rt <= e.max_recovery_time_s
            out.append(
                Check(
                    f"pulse at {d['t_s']:g} s ({d['axis']}): peak {_f(d['peak_error_deg'])} deg, "
                    f"back under {e.recovery_band_deg:g} deg after {_f(rt)} s "
                    f"<= {e.max_recovery_time_s:g} s",
                    ok,
                )
            )
        return out
    q = m["quaternion"]
    return [
        Check(
            f"quaternion controller converges (final error {_f(q['final_error_deg'])} deg)",
            bool(q["converged"]),
        )
    ]


def _f(x: float | None) -> str:
    if x is None:
        return "null"
    return f"{x:.3g}"


def parse_override(text: str) -> tuple[str, Any]:
    """``section.key=VALUE`` (``--set``): VALUE in TOML syntax (``1.5``, ``[1, 2, 3]``,
    ``true``, ``"paper"``), or a bare word taken as a string (``paper``)."""
    import tomllib

    key, sep, value = text.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not sep or len(parts) < 2 or not all(parts):
        raise ValueError(f"--set {text!r}: expected SECTION.KEY=VALUE, e.g. controller.error=paper")
    try:
        v: Any = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        v = value.strip()
    return key, v


def _preflight(plan: Plan, opts: Options, source: Path, discs: tuple[str, ...]) -> None:
    """ValueError (one line) before anything flies when a run's configuration would not load:
    each discretization flown (the second one ``--compare``'s) for each controller, with the
    run's own changes and ``--set`` (k3, k4, the perturbation filter and decoupled sliding are
    the proper step's only; the Euler law takes lambda, k1, k2 only)."""
    raw = configfile.read_raw(source)
    q0 = quat.normalize(config.load(source).experiment.initial_attitude)
    for i, disc in enumerate(discs):
        for ctl in plan.controllers:
            kind = (("controller.kind", "euler-sta"),) if ctl == "euler" else ()
            changes = _changes(plan, disc, q0, (*opts.overrides, *kind))
            try:
                config.load_dict(configfile.edit(raw, changes), str(source))
            except QstMavError as exc:
                what = f"the {ctl} law with the {disc} discretization"
                if i:
                    what = f"--compare flies the {disc} discretization with the same gains"
                raise ValueError(
                    f"{what}, and {source.name} cannot take it ({exc}); for a comparison of the "
                    "steps fly --config quanser_3dof_tuned --compare"
                ) from None


def _changes(
    plan: Plan, discretization: str, q0: Quat, overrides: tuple[tuple[str, Any], ...]
) -> dict[str, Any]:
    changes: dict[str, Any] = {
        "controller.discretization": discretization,
        "plant.initial_attitude": list(q0),
        "failsafe.stale_timeout_s": LOCKSTEP_STALE_TIMEOUT_S,
    }
    if not plan.keep_pulses:
        changes["disturbance.pulses"] = []
    changes.update(overrides)
    return changes


def _derive(
    plan: Plan,
    source: Path,
    discretization: str,
    q0: Quat,
    dest: Path,
    overrides: tuple[tuple[str, Any], ...] = (),
) -> Config:
    return configfile.derive(source, _changes(plan, discretization, q0, overrides), dest)


def _metrics_of(
    plan: Plan, cfg: Config, source: Path, disc: str, duration_s: float, trace: Trace
) -> dict[str, Any]:
    settle_end = first_pulse_s(cfg) if plan.keep_pulses else None
    base = metrics.compute(
        trace,
        rmse_after_settle=plan.rmse_after_settle,
        settle_end_s=settle_end,
        fallback_band_deg=cfg.experiment.recovery_band_deg,
    )
    head: dict[str, Any] = {
        "experiment": plan.name,
        "config": str(source),
        "discretization": disc,
        "duration_s": duration_s,
    }
    out = {**head, **base}
    if plan.name == "robust":
        out["disturbances"] = metrics.disturbances(
            trace, pulses_of(cfg), cfg.experiment.recovery_band_deg
        )
    return out


def _figures(
    plan: Plan, cfg: Config, trace: Trace, out: Path, label: str, prefix: str = ""
) -> list[Path]:
    pulses = pulses_of(cfg) if plan.keep_pulses else []
    e0 = float(metrics.error_deg(trace)[0])
    band = metrics.SETTLING_BAND * e0 if e0 >= metrics.MIN_INITIAL_ERROR_DEG else None
    thr = {
        "stabilize": cfg.experiment.stabilize_max_final_error_deg,
        "track": cfg.experiment.track_max_rmse_deg,
        "robust": cfg.experiment.recovery_band_deg,
    }.get(plan.name)
    lim = cfg.torque_limits_nm()
    return [
        figures.quaternion(trace, out / f"{prefix}quaternion.png", f"{label}: quaternion"),
        figures.euler(trace, out / f"{prefix}euler.png", f"{label}: Euler angles", pulses),
        figures.torques(trace, out / f"{prefix}torques.png", f"{label}: torques", lim),
        figures.sliding(trace, out / f"{prefix}sliding.png", f"{label}: sliding variable s"),
        figures.error(
            trace,
            out / f"{prefix}error.png",
            f"{label}: attitude error",
            band_deg=band,
            threshold_deg=thr,
            pulses=pulses,
        ),
    ]


def _fly_one(
    plan: Plan,
    opts: Options,
    source: Path,
    disc: str,
    out: Path,
    progress: ProgressFactory,
) -> tuple[dict[str, Any], dict[str, Trace], list[Path]]:
    """All runs of one discretization into ``out``: metrics, the traces, the files."""
    out.mkdir(parents=True, exist_ok=True)
    q0 = quat.normalize(config.load(source).experiment.initial_attitude)
    cfg_path = out / "config.toml"
    cfg = _derive(plan, source, disc, q0, cfg_path, opts.overrides)
    duration = duration_of(plan, cfg, opts.duration_s)
    files: list[Path] = [cfg_path]
    results: dict[str, RunResult] = {}
    for ctl in plan.controllers:
        run_cfg, run_path = cfg, cfg_path
        if ctl == "euler":
            # The Euler baseline is a configuration too (controller.kind), so every transport
            # flies it the same way, the MAVLink ones with qst-mav run --config.
            run_path = out / "config_euler.toml"
            changes = (*opts.overrides, ("controller.kind", "euler-sta"))
            run_cfg = _derive(plan, source, disc, q0, run_path, changes)
            files.append(run_path)
        req = RunRequest(
            cfg=run_cfg,
            cfg_path=run_path.resolve(),
            reference_spec=plan.reference,
            initial_q=q0,
            duration_s=duration,
            seed=opts.seed,
            controller=ctl,
            work_dir=out.resolve(),
        )
        label = f"{plan.name} {disc} {ctl} [{opts.transport}]"
        results[ctl] = transport(opts.transport)(req, progress(label, duration))
        name = "trace.csv" if len(plan.controllers) == 1 else f"trace_{ctl}.csv"
        write_csv(results[ctl].trace, out / name)
        files.append(out / name)
    traces = {ctl: res.trace for ctl, res in results.items()}
    title = f"{plan.name} ({disc}, {opts.transport})"
    m = _metrics_of(plan, cfg, source, disc, duration, traces["quaternion"])
    if plan.name != "singularity":
        files += _figures(plan, cfg, traces["quaternion"], out, title)
    else:
        files += _singularity(plan, cfg, disc, results, out, title, m)
    (out / "metrics.json").write_text(json.dumps(m, indent=2, allow_nan=False) + "\n")
    files.append(out / "metrics.json")
    return m, traces, files


def _singularity(
    plan: Plan,
    cfg: Config,
    disc: str,
    results: dict[str, RunResult],
    out: Path,
    title: str,
    m: dict[str, Any],
) -> list[Path]:
    """The singularity test's per-controller metrics (into ``m``) and figures."""
    files: list[Path] = []
    for ctl, res in results.items():
        mm = metrics.compute(res.trace, fallback_band_deg=cfg.experiment.recovery_band_deg)
        if ctl == "euler":
            failed, what = describe_failure(res.trace, mm, res)
            mm = {**mm, "failed": failed, "failure": what}
        m[ctl] = mm
        files += _figures(
            plan, cfg, res.trace, out, f"{title}, {CONTROLLER_LABEL[ctl]}", prefix=f"{ctl}_"
        )
    files.append(
        figures.singularity(
            {CONTROLLER_LABEL[c]: r.trace for c, r in results.items()},
            out / "singularity.png",
            f"singularity test from theta = phi = 90 deg, psi = 180 deg ({disc})",
        )
    )
    return files


def _code_version() -> dict[str, Any]:
    """The package version and, in a git checkout, the commit and whether files differ from
    it (numbers in docs/EXPERIMENTS.md say which code measured them)."""
    import subprocess

    from qst_mav import __version__

    out: dict[str, Any] = {"version": __version__, "commit": None, "modified": None}
    root = Path(__file__).resolve().parent.parent.parent
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return out
    out["commit"] = head or None
    out["modified"] = sorted(ln[3:] for ln in dirty.splitlines() if ln.strip())
    return out


def run_experiment(opts: Options, progress: ProgressFactory = _no_progress) -> Outcome:
    """Fly an experiment (and with ``compare`` the other discretization too), write
    ``metrics.json``, the traces and the figures, and judge the thresholds."""
    if opts.experiment not in PLANS:
        raise ValueError(
            f"unknown experiment {opts.experiment!r}: expected one of {', '.join(EXPERIMENTS)}"
        )
    if opts.transport not in TRANSPORTS:
        raise ValueError(
            f"unknown transport {opts.transport!r}: expected one of {', '.join(TRANSPORTS)}"
        )
    if opts.duration_s is not None and not (math.isfinite(opts.duration_s) and opts.duration_s > 0):
        raise ValueError(f"--duration must be a positive number of seconds, got {opts.duration_s}")
    plan = PLANS[opts.experiment]
    source = (opts.config_path or configfile.shipped_config(plan.default_config)).resolve()
    cfg0 = config.load(source)
    disc = opts.discretization or cfg0.controller.discretization
    if disc not in DISCRETIZATIONS:
        raise ValueError(f"unknown discretization {disc!r}")
    if plan.keep_pulses and not cfg0.disturbance.pulses:
        raise ValueError(
            f"{source}: the robust experiment needs [disturbance] pulses (the shipped "
            "quanser_3dof*.toml have the paper's 15 s pitch, 30 s roll, 45 s both)"
        )
    other = "implicit" if disc == "explicit" else "explicit"
    _preflight(plan, opts, source, (disc, other) if opts.compare else (disc,))
    out = opts.out_dir or Path("results") / plan.name
    t_wall = time.monotonic()
    m, traces, files = _fly_one(plan, opts, source, disc, out, progress)
    outcome = Outcome(out, m, _checks(plan, cfg0, m), files)
    if opts.compare:
        cm, ctraces, cfiles = _fly_one(
            plan, opts, source, other, out / f"compare-{other}", progress
        )
        outcome.compare_metrics = cm
        outcome.files += cfiles
        pair = {disc: traces["quaternion"], other: ctraces["quaternion"]}
        ordered = {k: pair[k] for k in sorted(pair, key=lambda k: k != "explicit")}
        a, b = ordered
        outcome.files.append(
            figures.chattering(
                ordered,
                out / "chattering.png",
                f"{plan.name}: commanded torque, {a} against {b} discretization ({opts.transport})",
            )
        )
    run_info = {
        "experiment": plan.name,
        "options": {
            **{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(opts).items()},
        },
        "source_config": str(source),
        "code": _code_version(),
        "wall_time_s": round(time.monotonic() - t_wall, 3),
        "checks": [{"what": c.what, "ok": c.ok} for c in outcome.checks],
    }
    (out / "run.json").write_text(json.dumps(run_info, indent=2) + "\n")
    outcome.files.append(out / "run.json")
    return outcome
