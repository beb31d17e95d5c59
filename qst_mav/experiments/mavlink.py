"""The MAVLink transport: the SITL in lockstep over UDP, flown by the real daemon.

``qst-mav sitl --lockstep --armed --log truth.csv`` is started with
:class:`qst_mav.sitl.process.SitlProcess` and ``qst-mav run --arm --log DIR --summary`` as a second
subprocess against it, exactly as a user would run them. The trace joins the daemon's
``cycles.csv`` (reference, commanded torque, sliding variable, saturation) with the SITL's
ground-truth log (true attitude and rates, applied torque, voltages, disturbance) on vehicle
time.

Every controller, the singularity experiment's Euler-angle baseline included, is flown this
way: the run's configuration file names it (``controller.kind``, e.g. ``config_euler.toml``
with ``euler-sta``) and ``qst-mav run --config`` builds it.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from qst_mav.experiments.inprocess import RunResult
from qst_mav.experiments.trace import Trace, has_voltages, saturated_axes
from qst_mav.types import FloatArray

if TYPE_CHECKING:
    from qst_mav.config import Config
    from qst_mav.experiments.runner import RunRequest

POLL_S = 0.2
START_TIMEOUT_S = 30.0
LOCKSTEP_TIMEOUT_S = 30.0


def _transport_error(msg: str) -> Exception:
    from qst_mav.experiments.runner import TransportError

    return TransportError(msg)


def _last_time(path: Path) -> float | None:
    """Vehicle time of the last complete row of a CSV log (it is written in blocks)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            size = fh.tell()
            fh.seek(max(0, size - 4096))
            tail = fh.read().decode("ascii", "replace")
    except OSError:
        return None
    lines = tail.rstrip("\n").split("\n")
    for line in reversed(lines):
        head = line.split(",", 1)[0]
        try:
            return float(head)
        except ValueError:
            continue
    return None


def _read_csv(path: Path) -> tuple[list[str], FloatArray]:
    try:
        with open(path, encoding="ascii") as fh:
            header = fh.readline().strip().split(",")
            data = np.loadtxt(fh, delimiter=",", ndmin=2, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise _transport_error(f"cannot read {path}: {exc}") from None
    if data.size == 0:
        data = np.empty((0, len(header)))
    return header, data


def _cols(header: list[str], data: FloatArray, names: tuple[str, ...], path: Path) -> FloatArray:
    try:
        idx = [header.index(n) for n in names]
    except ValueError:
        missing = next(n for n in names if n not in header)
        raise _transport_error(f"{path}: column {missing!r} is missing") from None
    return data[:, idx]


def initial_truth(cfg: Config, q0: tuple[float, ...], seed: int) -> dict[str, tuple[float, ...]]:
    """The plant's state at t = 0, which the ground-truth log (one row per step, after the
    step) has no row for: built by the plant itself, armed as the SITL arms it."""
    from qst_mav.sitl.plant import Plant

    p = Plant.from_config(cfg, np.random.default_rng(seed))
    p.set_state((q0[0], q0[1], q0[2], q0[3]), cfg.plant.initial_rate_rad_s)
    p.command_controls((0.0, 0.0, 0.0))
    return {
        "q": p.q,
        "omega": p.omega_rad_s,
        "tau": p.applied_torque_nm,
        "v": p.voltages_v,
        "d": p.disturbance_nm,
    }


class _TruthRows:
    """The ground-truth log's rows looked up by plant step, for each logged control cycle;
    step 0 may be missing from the log (the initial state is known)."""

    def __init__(
        self,
        header: list[str],
        data: FloatArray,
        path: Path,
        steps: npt.NDArray[np.int64],
        cycle_steps: npt.NDArray[np.int64],
        step_s: float,
        init: dict[str, tuple[float, ...]],
    ) -> None:
        self.header, self.data, self.path = header, data, path
        self.pos = {int(v): i for i, v in enumerate(steps)}
        self.k, self.step_s, self.init = cycle_steps, step_s, init

    def at_cycles(self, names: tuple[str, ...], key: str) -> FloatArray:
        block = _cols(self.header, self.data, names, self.path)
        out = np.empty((len(self.k), len(names)))
        for j, kk in enumerate(self.k):
            i = self.pos.get(int(kk))
            if i is not None:
                out[j] = block[i]
            elif kk == 0:
                out[j] = self.init[key]
            else:
                raise _transport_error(
                    f"{self.path}: no ground-truth row for t = {kk * self.step_s:.3f} s"
                )
        return out


def join_logs(
    cycles_csv: Path,
    truth_csv: Path,
    cfg: Config,
    *,
    initial_q: tuple[float, ...],
    seed: int,
    duration_s: float,
    plant_minus_vehicle_s: float = 0.0,
) -> Trace:
    """One trace row per logged control cycle with ``t < duration_s``, the truth taken from
    the ground-truth row of the same plant step.

    ``plant_minus_vehicle_s`` is the plant time at vehicle time 0: zero for the SITL (its
    vehicle time is the plant's), the startup offset for a vehicle whose clock started
    elsewhere (a real-time bridge in front of the ``sim`` rig, for a ``serial`` transport).
    """
    ch, cd = _read_csv(cycles_csv)
    th, td = _read_csv(truth_csv)
    step = cfg.plant.step_s
    # The daemon writes t_s with 6 decimals; the vehicle's time base is whole milliseconds.
    t = np.round(_cols(ch, cd, ("t_s",), cycles_csv)[:, 0] * 1e3) * 1e-3
    keep = t < duration_s - 0.25 * step
    cd, t = cd[keep], t[keep]
    if len(t) == 0:
        raise _transport_error(f"{cycles_csv}: no control cycle was logged")
    k = np.round((t + plant_minus_vehicle_s) / step).astype(np.int64)
    tk = np.round(_cols(th, td, ("t_s",), truth_csv)[:, 0] / step).astype(np.int64)
    init = initial_truth(cfg, initial_q, seed)
    rows = _TruthRows(th, td, truth_csv, tk, k, step, init)
    truth = rows.at_cycles
    sat_mask = _cols(ch, cd, ("sat_mask",), cycles_csv)[:, 0].astype(np.int64)
    has_volts = has_voltages(cfg.actuators.kind)
    return Trace(
        t_s=t,
        q=truth(("q_w", "q_x", "q_y", "q_z"), "q"),
        q_d=_cols(ch, cd, ("qd_w", "qd_x", "qd_y", "qd_z"), cycles_csv),
        omega_rad_s=truth(("omega_x_rad_s", "omega_y_rad_s", "omega_z_rad_s"), "omega"),
        omega_d_rad_s=_cols(
            ch, cd, ("omegad_x_rad_s", "omegad_y_rad_s", "omegad_z_rad_s"), cycles_csv
        ),
        tau_nm=_cols(ch, cd, ("tau_x_nm", "tau_y_nm", "tau_z_nm"), cycles_csv),
        s=_cols(ch, cd, ("s_x", "s_y", "s_z"), cycles_csv),
        saturated=saturated_axes(sat_mask),
        tau_applied_nm=truth(("tau_x_nm", "tau_y_nm", "tau_z_nm"), "tau"),
        voltages_v=(
            truth(("v_front_v", "v_back_v", "v_left_v", "v_right_v"), "v") if has_volts else None
        ),
        d_nm=truth(("d_x_nm", "d_y_nm", "d_z_nm"), "d"),
    )


def _daemon_subprocess(
    req: RunRequest, connect: str, work: Path, progress: Callable[[float], None], sitl: Any
) -> dict[str, Any]:
    import json

    truth = work / "truth.csv"
    summary = work / "summary.json"
    cmd = [
        sys.executable,
        "-m",
        "qst_mav",
        "run",
        "--config",
        str(req.cfg_path),
        "--connect",
        connect,
        "--reference",
        req.reference_spec,
        "--vehicle-time",
        repr(req.duration_s),
        "--log",
        str(work),
        "--summary",
        str(summary),
        "--arm",
    ]
    (work / "daemon.cmd").write_text(" ".join(cmd) + "\n")
    with open(work / "daemon.log", "w", encoding="utf-8") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            while proc.poll() is None:
                if sitl.poll() is not None:
                    proc.terminate()
                    proc.wait(10.0)
                    raise _transport_error(
                        f"qst-mav sitl exited ({sitl.poll()}) before the daemon finished; "
                        f"see {work / 'daemon.log'}"
                    )
                t = _last_time(truth)
                if t is not None:
                    progress(t)
                time.sleep(POLL_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10.0)
    if proc.returncode != 0:
        tail = (work / "daemon.log").read_text(encoding="utf-8", errors="replace")[-2000:]
        raise _transport_error(f"qst-mav run exited with {proc.returncode}:\n{tail}")
    try:
        result: dict[str, Any] = json.loads(summary.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise _transport_error(f"cannot read the daemon's summary {summary}: {exc}") from None
    return result


def run(req: RunRequest, progress: Callable[[float], None]) -> RunResult:
    """Fly one run over MAVLink (see the module docstring); raw logs in
    ``work_dir/mavlink-CONTROLLER/``."""
    from qst_mav.sitl.process import SitlError, SitlProcess

    work = req.work_dir / f"mavlink-{req.controller}"
    work.mkdir(parents=True, exist_ok=True)
    truth = work / "truth.csv"
    q = req.initial_q
    sitl_args = [
        "--config",
        str(req.cfg_path),
        "--lockstep",
        "--armed",
        "--seed",
        str(req.seed),
        "--log",
        str(truth),
        "--initial-attitude",
        ",".join(repr(float(x)) for x in q),
        "--lockstep-timeout",
        repr(LOCKSTEP_TIMEOUT_S),
    ]
    try:
        with SitlProcess(sitl_args, timeout_s=START_TIMEOUT_S) as sitl:
            summary = _daemon_subprocess(req, sitl.connection_string, work, progress, sitl)
    except SitlError as exc:
        raise _transport_error(str(exc)) from None
    progress(req.duration_s)
    trace = join_logs(
        work / "cycles.csv",
        truth,
        req.cfg,
        initial_q=q,
        seed=req.seed,
        duration_s=req.duration_s,
    )
    rejected: dict[str, int] = dict(summary.get("rejected_by_reason") or {})
    if not rejected and summary.get("rejected_samples"):
        rejected = {"samples": int(summary["rejected_samples"])}
    return RunResult(trace, rejected, None)
