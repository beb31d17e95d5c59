"""``qst-mav demo``: the paper's stabilisation test (section V.A) flown end to end, in real time.

It starts the bundled SITL (the Quanser 3-DOF Hover with the recommended rig config,
``configs/quanser_3dof_designed.toml``, the gain designer's output; real time, starting from
``experiment.initial_attitude``, the paper's q = (0.96, 0.2, 0.2, -0.1), about 18, 18, -9 deg)
and the companion daemon against it over UDP, exactly as ``qst-mav sitl`` and ``qst-mav run``
would run on two machines; shows progress while the daemon flies the vehicle back to level for
``experiment.duration_s`` (20 s); then plots attitude, body rates and torques (ground truth from
the SITL's log beside what the daemon saw and commanded) into a PNG and prints where it is.
The config's ``[disturbance]`` flies as configured (the shipped rig config's 0.3 N m pitch
pulse at 15 s is inside a 20 s demo): the first line and the figure's title say which
disturbances the flight has (:func:`disturbances`).

Converged means: over the last quarter of the run (at least 0.5 s) the true attitude error
stays under ``--tolerance-deg`` (1 deg; the settling takes about 0.8 s, set by lambda, and the
rig's 8192-count encoders leave a few hundredths of a degree), but for the 3 s after a
disturbance pulse's start: the robustness experiment's recovery allowance (the 15 s pulse
pushes the default config 1.6 deg off for 0.8 s); a flight that ends inside an allowance must
end under the tolerance. The settling time printed is the undisturbed one, before the first
pulse. Otherwise the exit status is 1;
a bad argument or configuration is a one-line error and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from qst_mav import cliargs, quat
from qst_mav.errors import QstMavError

if TYPE_CHECKING:
    from qst_mav.config import Config, DisturbanceConfig
    from qst_mav.daemon import Daemon

log = logging.getLogger("qst_mav.demo")


# The robustness experiment's rule (paper V.C): back under the band within 3 s of a pulse.
RECOVERY_S = 3.0


def check_convergence(
    t_s: Sequence[float] | np.ndarray,
    error_deg: Sequence[float] | np.ndarray,
    tolerance_deg: float,
    pulse_starts_s: Sequence[float] = (),
) -> tuple[bool, float, float | None]:
    """(converged, worst error in the final window, settling time): the window is the last
    quarter of the run (at least 0.5 s) but the RECOVERY_S after each pulse's start (the
    robustness experiment's allowance; a flight that ends inside one must end under the
    tolerance); the settling time is the first time after which the error stays under the
    tolerance until the first pulse (``None`` if it never does)."""
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(error_deg, dtype=float)
    if t.size == 0:
        return False, math.nan, None
    span = t[-1] - t[0]
    judged = t >= t[-1] - max(0.25 * span, 0.5)
    for p in pulse_starts_s:
        judged &= ~((t >= p) & (t < p + RECOVERY_S))
    judged[-1] = True
    worst = float(np.nanmax(e[judged]))
    before = t < min(pulse_starts_s, default=math.inf)
    t, e = t[before], e[before]
    if t.size == 0:
        return bool(worst < tolerance_deg), worst, None
    above = np.nonzero(~(e < tolerance_deg))[0]
    if above.size == 0:
        settle: float | None = float(t[0])
    elif above[-1] + 1 < t.size:
        settle = float(t[above[-1] + 1])
    else:
        settle = None
    return bool(worst < tolerance_deg), worst, settle


def _read(path: Path) -> dict[str, np.ndarray]:
    with open(path, encoding="ascii") as f:
        head = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: data[:, i] for i, name in enumerate(head)}


def _euler_deg(qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray) -> np.ndarray:
    q = np.stack([qw, qx, qy, qz], axis=1)
    return np.degrees(quat.to_euler_batch(q))


def _v3(v: tuple[float, float, float]) -> str:
    return "(" + ", ".join(f"{x:g}" for x in v) + ")"


def disturbances(d: DisturbanceConfig, duration_s: float) -> str:
    """What external torque the flight has, from the config's ``[disturbance]``: the pulses
    inside the flight's ``duration_s`` (vehicle time), the ones after it (not flown), the
    constant, sine and random torques; "no disturbances" when there are none."""
    parts = [
        f"{p.magnitude_nm:g} N m {p.axis} pulse at {p.t_s:g} s for {p.duration_s:g} s"
        for p in d.pulses
        if p.t_s < duration_s
    ]
    if any(d.constant_nm):
        parts.append(f"constant {_v3(d.constant_nm)} N m")
    if any(d.sine_amplitude_nm):
        parts.append(f"sine {_v3(d.sine_amplitude_nm)} N m at {d.sine_frequency_hz:g} Hz")
    if d.random_std_nm > 0.0:
        parts.append(f"random {d.random_std_nm:g} N m std, {d.random_bandwidth_hz:g} Hz")
    later = sum(1 for p in d.pulses if p.t_s >= duration_s)
    after = f"{later} pulse{'s' if later > 1 else ''} after the flight's end, not flown"
    if not parts:
        return "no disturbances" + (f" ({after})" if later else "")
    return "disturbances: " + "; ".join(parts + ([after] if later else []))


def plot(
    truth: dict[str, np.ndarray] | None,
    cycles: dict[str, np.ndarray],
    path: Path,
    title: str,
    t0_s: float,
) -> None:
    """Three panels: ZYX Euler angles, body rates, torques; truth solid, daemon dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    tc = cycles["t_s"] - t0_s
    tt, keep = None, None
    if truth is not None:
        tt = truth["t_s"] - t0_s
        keep = tt >= tc[0]
    _plot_attitude(axes[0], truth, cycles, tc, tt, keep)
    _plot_rates(axes[1], truth, cycles, tc, tt, keep)
    _plot_torques(axes[2], truth, cycles, tc, tt, keep)
    for ax in axes:
        ax.legend(ncol=2, fontsize=7, loc="upper right")
    axes[2].set_xlabel("time since control started (s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


_COLORS = ("tab:blue", "tab:orange", "tab:green")


def _plot_attitude(ax: Any, truth: Any, cycles: Any, tc: Any, tt: Any, keep: Any) -> None:
    names = ("roll", "pitch", "yaw")
    eu_c = _euler_deg(cycles["q_w"], cycles["q_x"], cycles["q_y"], cycles["q_z"])
    eu_d = _euler_deg(cycles["qd_w"], cycles["qd_x"], cycles["qd_y"], cycles["qd_z"])
    if truth is not None:
        eu_t = _euler_deg(truth["q_w"], truth["q_x"], truth["q_y"], truth["q_z"])
        for i in range(3):
            ax.plot(tt[keep], eu_t[keep, i], color=_COLORS[i], label=f"{names[i]} (SITL truth)")
    for i in range(3):
        ax.plot(tc, eu_c[:, i], "--", color=_COLORS[i], lw=0.8, label=f"{names[i]} (daemon)")
        ax.plot(tc, eu_d[:, i], ":", color="k", lw=0.8)
    ax.set_ylabel("attitude (deg)")


def _plot_rates(ax: Any, truth: Any, cycles: Any, tc: Any, tt: Any, keep: Any) -> None:
    if truth is not None:
        for i, a in enumerate("xyz"):
            ax.plot(
                tt[keep],
                truth[f"omega_{a}_rad_s"][keep],
                color=_COLORS[i],
                label=f"omega_{a} truth",
            )
    for i, a in enumerate("xyz"):
        ax.plot(
            tc, cycles[f"omega_{a}_rad_s"], "--", color=_COLORS[i], lw=0.8, label=f"omega_{a} est."
        )
    ax.set_ylabel("body rate (rad/s)")


def _plot_torques(ax: Any, truth: Any, cycles: Any, tc: Any, tt: Any, keep: Any) -> None:
    for i, a in enumerate("xyz"):
        ax.plot(tc, cycles[f"tau_{a}_nm"], color=_COLORS[i], lw=0.8, label=f"tau_{a} commanded")
    if truth is not None:
        for i, a in enumerate("xyz"):
            ax.plot(
                tt[keep],
                truth[f"tau_{a}_nm"][keep],
                ":",
                color=_COLORS[i],
                lw=0.8,
                label=f"tau_{a} applied",
            )
    ax.set_ylabel("torque (N m)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML configuration (default: the shipped quanser_3dof_designed.toml; the paper's "
        "Table II gains: quanser_3dof)",
    )
    p.add_argument(
        "--duration", type=float, metavar="S", help="seconds to fly (default experiment.duration_s)"
    )
    p.add_argument(
        "--out-dir",
        default="demo-output",
        metavar="DIR",
        help="where the PNG, logs and summary go (default demo-output)",
    )
    p.add_argument(
        "--tolerance-deg",
        type=float,
        default=1.0,
        metavar="DEG",
        help="converged = true error under this over the last quarter of the run (default 1)",
    )
    p.add_argument("--seed", type=int, default=0, help="the SITL's random seed (default 0)")


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    console = Console(stderr=False)
    try:
        return _run(args, console)
    except DemoError as exc:
        print(f"qst-mav demo: error: {exc}", file=sys.stderr)
        return 1


# The recommended rig config (the gain designer's output; docs/COMPARISON.md, issue 13).
DEFAULT_CONFIG = "quanser_3dof_designed"


class DemoError(QstMavError, RuntimeError):
    pass


def _run(args: argparse.Namespace, console: Any) -> int:
    from qst_mav import config

    if args.config:
        cfg_path = cliargs.config_file(args.config)
    else:
        from qst_mav.configfile import shipped_config

        cfg_path = shipped_config(DEFAULT_CONFIG)
    cfg = config.load(cfg_path)
    duration = args.duration if args.duration is not None else cfg.experiment.duration_s
    cliargs.positive(duration, "--duration", hi=config.MAX_RUN_S)
    cliargs.positive(args.tolerance_deg, "--tolerance-deg")
    cliargs.seed(args.seed)
    out = cliargs.output_dir(args.out_dir, "--out-dir")
    e0 = _announce(console, cfg_path, cfg, duration)
    truth_path = out / "ground_truth.csv"
    summary = _fly(cfg, _sitl_args(cfg_path, cfg, args.seed, truth_path), duration, out, console)
    (out / "summary.json").write_text(json.dumps(summary) + "\n", encoding="utf-8")
    cycles = _read(out / "cycles.csv")
    if cycles["t_s"].size < 2:
        raise DemoError(f"the daemon ran {cycles['t_s'].size} control cycles; see the log above")
    t0 = float(cycles["t_s"][0])
    truth = _read(truth_path) if truth_path.is_file() else None
    t_err, err = _true_error(truth, cycles, t0)
    starts = [p.t_s for p in cfg.disturbance.pulses if p.t_s < t_err[-1]]
    ok, worst, settle = check_convergence(t_err, err, args.tolerance_deg, starts)
    png = out / "demo.png"
    verdict = "converged" if ok else "did NOT converge"
    plot(
        truth,
        cycles,
        png,
        f"qst-mav demo: stabilisation from {e0:.1f} deg, {verdict} "
        f"(worst {worst:.2f} deg over the final window)\n"
        f"{disturbances(cfg.disturbance, duration)}",
        t0,
    )
    _print_results(console, summary, e0, worst, float(err[-1]), settle, t0, args.tolerance_deg)
    console.print(f"plot: {png.resolve()}")
    console.print(f"logs: {(out / 'cycles.csv').resolve()}, {(out / 'traffic.tlog').resolve()}")
    if not ok:
        print(
            f"qst-mav demo: did not converge: the true attitude error reached {worst:.2f} deg "
            f"in the final window, above --tolerance-deg {args.tolerance_deg:g}",
            file=sys.stderr,
        )
        return 1
    return 0


def _announce(console: Any, cfg_path: Path, cfg: Config, duration: float) -> float:
    """The first line: config, start attitude, duration, disturbances; the start's error."""
    q0 = cfg.experiment.initial_attitude
    e0 = math.degrees(quat.angle_between(q0, quat.IDENTITY))
    r0, p0, y0 = (math.degrees(v) for v in quat.to_euler(q0))
    console.print(
        f"[bold]qst-mav demo[/]: {cfg_path.name} (controller {cfg.controller.kind}), the "
        f"paper's stabilisation from q = "
        f"({q0[0]:.3f}, {q0[1]:.3f}, {q0[2]:.3f}, {q0[3]:.3f}) "
        f"(roll {r0:.1f}, pitch {p0:.1f}, yaw {y0:.1f} deg; {e0:.1f} deg from level), "
        f"{duration:g} s in real time; {disturbances(cfg.disturbance, duration)}"
    )
    return e0


def _sitl_args(cfg_path: Path, cfg: Config, seed: int, truth_path: Path) -> list[str]:
    return [
        "--config",
        str(cfg_path.resolve()),
        "--initial-attitude",
        ",".join(f"{v:.9f}" for v in cfg.experiment.initial_attitude),
        "--seed",
        str(seed),
        "--log",
        str(truth_path.resolve()),
    ]


class _ProgressBar:
    """The live bar: vehicle time flown and the daemon's estimated error."""

    def __init__(self, console: Any, duration: float) -> None:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.duration = duration
        self.progress = Progress(
            TextColumn("[progress.description]{task.description}"),
            BarColumn(),
            TextColumn("{task.completed:5.1f}/{task.total:g} s"),
            TextColumn("error {task.fields[err]}"),
            TimeElapsedColumn(),
            console=console,
            auto_refresh=False,  # drawn from the loop between cycles: no render thread
        )
        self.task = self.progress.add_task("flying", total=duration, err="   -   ")
        self.daemon: Daemon | None = None

    def __call__(self, t_s: float) -> None:
        fe = self.daemon.final_error_est_deg if self.daemon is not None else None
        self.progress.update(
            self.task,
            completed=min(t_s, self.duration),
            err=f"{fe:6.2f} deg" if fe is not None else "   -   ",
            refresh=True,
        )


def _fly(
    cfg: Config, sitl_args: list[str], duration: float, out: Path, console: Any
) -> dict[str, Any]:
    """The SITL and the daemon (the same builder as ``qst-mav run``); the daemon's summary."""
    from qst_mav.daemon import DaemonOptions, SignalStop, build_daemon, setup_logging
    from qst_mav.link import LinkError
    from qst_mav.sitl.process import SitlError, SitlProcess

    bar = _ProgressBar(console, duration)
    options = DaemonOptions(
        duration_s=duration,
        arm=True,
        log_dir=out,
        progress=bar,
        wall_timeout_s=duration + 30.0,
    )
    try:
        with SitlProcess(sitl_args, timeout_s=30.0) as sitl:
            d = build_daemon(cfg, connect=sitl.connection_string, options=options)
            bar.daemon = d
            with bar.progress, SignalStop(d):
                # logging inside the live display, so warnings print above the bar
                setup_logging(logging.WARNING, stream=sys.stderr)
                summary = d.run()
            bar.progress.update(bar.task, completed=duration)
    except (SitlError, LinkError, OSError) as exc:
        raise DemoError(str(exc)) from None
    return summary


def _true_error(
    truth: dict[str, np.ndarray] | None, cycles: dict[str, np.ndarray], t0: float
) -> tuple[np.ndarray, np.ndarray]:
    """(t, error deg) from the SITL's ground truth after ``t0``, else the daemon's estimate."""
    if truth is None:
        return cycles["t_s"], cycles["error_deg"]
    keep = truth["t_s"] >= t0
    q = np.stack([truth[k][keep] for k in ("q_w", "q_x", "q_y", "q_z")], axis=1)
    return truth["t_s"][keep], np.degrees(2.0 * np.arccos(np.clip(np.abs(q[:, 0]), 0.0, 1.0)))


def _print_results(
    console: Any,
    summary: dict[str, Any],
    e0: float,
    worst: float,
    last: float,
    settle: float | None,
    t0: float,
    tolerance_deg: float,
) -> None:
    console.print(
        f"cycles {summary['cycles']}, latency p50 {summary['latency_us_p50']} us / p99 "
        f"{summary['latency_us_p99']} us, deadline misses {summary['deadline_misses']}, "
        f"stale events {summary['stale_events']}, rejected samples {summary['rejected_samples']}"
    )
    settle_txt = f"{settle - t0:.2f} s" if settle is not None else "never"
    console.print(
        f"true error: {e0:.1f} deg at start, worst {worst:.2f} deg over the final window, "
        f"{last:.2f} deg at the end; under {tolerance_deg:g} deg to stay after {settle_txt}"
    )
