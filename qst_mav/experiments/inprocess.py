"""The in-process transport: the daemon's :class:`~qst_mav.pipeline.ControlPipeline` against
``qst_mav.sitl.plant.Plant`` in one loop, no sockets.

It runs the same stages as the MAVLink path (the SITL in lockstep and ``qst-mav run``), with the
same sensor models and the same seed, in the same order: at each attitude period the vehicle
measures (gyro first when it has one, then the attitude), the pipeline answers with controls,
the vehicle applies them and advances one period. What would cross the wire is quantized the
way MAVLink carries it (:mod:`qst_mav.experiments.wire`): float32 quaternions, rates and
controls, integer milliseconds and microseconds. The two transports then agree to the
rounding of the float32 arithmetic (``tests/test_experiment_transport.py`` states the bound).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from qst_mav.config import Config
from qst_mav.experiments import wire
from qst_mav.experiments.netem import Link, LinkModel
from qst_mav.experiments.trace import Trace
from qst_mav.pipeline import GATE_REASONS, ControlPipeline, CycleResult
from qst_mav.quat import Quat, Vec3

if TYPE_CHECKING:
    from qst_mav.experiments.runner import RunRequest
    from qst_mav.sitl.plant import Plant

Progress = Callable[[float], None]


@dataclass(frozen=True)
class RunResult:
    """A run's trace, and the samples the pipeline refused (reason -> count, first time)."""

    trace: Trace
    rejected: dict[str, int]
    first_rejected_t_s: float | None


class _Streams:
    """The SITL's schedule of sensor messages on vehicle time: HIGHRES_IMU,
    ATTITUDE_QUATERNION and ATTITUDE in that order within a step, each due every interval,
    with the rates the daemon asks for (``link.*_rate_hz``; IMU 0 = the vehicle's default)."""

    def __init__(self, cfg: Config, step_s: float) -> None:
        sc, lc = cfg.sensors, cfg.link
        self.gyro = sc.gyro
        self.eps = 0.5 * step_s
        self.attitude_s = max(1.0 / lc.attitude_rate_hz, step_s)
        imu_hz = lc.imu_rate_hz if lc.imu_rate_hz > 0 else sc.imu_rate_hz
        self.imu_s = max(1.0 / imu_hz, step_s) if sc.gyro else None
        self.att_msg_s = max(1.0 / sc.attitude_rate_hz, 0.02)
        self._next = [0.0, 0.0, 0.0]
        self._soonest = 0.0  # the earliest next time of a stream that runs
        self._none = (False, False, False)

    def _due(self, i: int, interval: float | None, t: float) -> bool:
        nxt = self._next[i]
        if interval is None or t + self.eps < nxt:
            return False
        nxt += interval
        if nxt <= t + self.eps:
            nxt = t + interval
        self._next[i] = nxt
        return True

    def due(self, t: float) -> tuple[bool, bool, bool]:
        """Which of (HIGHRES_IMU, ATTITUDE_QUATERNION, ATTITUDE) go out at time t."""
        if t + self.eps < self._soonest:  # most plant steps: nothing is due
            return self._none
        out = (
            self._due(0, self.imu_s, t),
            self._due(1, self.attitude_s, t),
            self._due(2, self.att_msg_s, t),
        )
        nxt = self._next
        self._soonest = min(nxt[1], nxt[2]) if self.imu_s is None else min(nxt)
        return out


def with_controller(cfg: Config, controller: str) -> Config:
    """``cfg`` for one of an experiment's controllers: ``quaternion`` flies the configuration's
    own ``controller.kind``, ``euler`` the Euler-angle baseline (``euler-sta``, the
    singularity experiment) with the same gains."""
    if controller == "euler":
        return replace(cfg, controller=replace(cfg.controller, kind="euler-sta"))
    if controller != "quaternion":
        raise ValueError(f"unknown controller {controller!r}: expected quaternion or euler")
    return cfg


def build_pipeline(cfg: Config, reference_spec: str, controller: str) -> ControlPipeline:
    """The daemon's pipeline for ``cfg`` (:meth:`ControlPipeline.from_config`), the law chosen
    by :func:`with_controller`."""
    from qst_mav.control.reference import parse_reference

    cfg = with_controller(cfg, controller)
    reference = parse_reference(reference_spec, cfg)
    return ControlPipeline.from_config(cfg, reference)


class _Recorder:
    """The trace being filled, one row per controlled cycle, and the refused samples."""

    NAMES = (
        "q", "q_d", "omega_rad_s", "omega_d_rad_s", "tau_nm", "s",
        "tau_applied_nm", "voltages_v", "d_nm",
    )  # fmt: skip

    def __init__(self) -> None:
        self.cols: dict[str, list[tuple[float, ...]]] = {name: [] for name in self.NAMES}
        self.times: list[float] = []
        self.sat: list[tuple[bool, bool, bool]] = []
        self.rejected: dict[str, int] = {}
        self.first_rejected_t_s: float | None = None

    def reject(self, why: str, t_s: float) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1
        if self.first_rejected_t_s is None:
            self.first_rejected_t_s = t_s

    def row(self, t_s: float, truth: _Truth, res: CycleResult) -> None:
        """A row of the daemon's cycles.csv (it logs every cycle that ran, also those on a
        refused estimator update), joined with the ground truth."""
        cols, st, ref = self.cols, res.status, res.ref
        assert ref is not None
        self.times.append(t_s)
        cols["q"].append(truth[0])
        cols["omega_rad_s"].append(truth[1])
        cols["tau_applied_nm"].append(truth[2])
        cols["voltages_v"].append(truth[3])
        cols["d_nm"].append(truth[4])
        cols["q_d"].append(ref.q_d)
        cols["omega_d_rad_s"].append(ref.omega_d_rad_s)
        cols["tau_nm"].append(res.tau_cmd_nm)
        cols["s"].append(st.s if st is not None else _NAN3)
        m = res.sat_mask
        self.sat.append((bool(m & 1), bool(m & 2), bool(m & 4)))

    def result(self, has_volts: bool) -> RunResult:
        n = len(self.times)
        if not n:
            raise ValueError("the pipeline controlled no cycle: nothing to record")

        def arr(name: str, width: int) -> npt.NDArray[np.float64]:
            return np.array(self.cols[name], dtype=np.float64).reshape(n, width)

        trace = Trace(
            t_s=np.array(self.times, dtype=np.float64),
            q=arr("q", 4),
            q_d=arr("q_d", 4),
            omega_rad_s=arr("omega_rad_s", 3),
            omega_d_rad_s=arr("omega_d_rad_s", 3),
            tau_nm=arr("tau_nm", 3),
            s=arr("s", 3),
            saturated=np.array(self.sat, dtype=bool).reshape(n, 3),
            tau_applied_nm=arr("tau_applied_nm", 3),
            voltages_v=arr("voltages_v", 4) if has_volts else None,
            d_nm=arr("d_nm", 3),
        )
        return RunResult(trace, self.rejected, self.first_rejected_t_s)


_NAN3 = (math.nan, math.nan, math.nan)
# The vehicle's ground truth when it took an attitude sample: q, omega, applied torque,
# voltages, disturbance (the SITL's log row for that step).
_Truth = tuple[Quat, Vec3, Vec3, tuple[float, float, float, float], Vec3]


def _companion(pipeline: ControlPipeline, rec: _Recorder, sample: Any, truth: Any) -> Vec3 | None:
    """The companion's side of one message, as the daemon does it: a gyro sample is fed to the
    estimator (None back); an attitude sample runs a cycle and returns the controls as the
    vehicle decodes them (a refused sample is answered with the last command)."""
    if truth is None:
        pipeline.on_gyro(sample)
        return None
    res = pipeline.on_attitude(sample)
    if res.rejected is not None:
        rec.reject(res.rejected, sample.t_s)
    if res.rejected not in GATE_REASONS and res.ref is not None:
        rec.row(sample.t_s, truth, res)
    return wire.controls(res.controls)


def _deliver(net: Link, plant: Plant, pipeline: ControlPipeline, rec: _Recorder) -> None:
    """What the link delivers by now, both ways: telemetry to the companion (whose answers go
    back up), then commands to the vehicle."""
    t, eps = plant.t_s, 0.5 * plant.step_s
    for sample, truth in net.down.receive(t, eps):
        c = _companion(pipeline, rec, sample, truth)
        if c is not None:
            net.up.send(t, c)
    for c in net.up.receive(t, eps):
        plant.command_controls(c)


def _truth(plant: Plant) -> _Truth:
    return (
        plant.q,
        plant.omega_rad_s,
        plant.applied_torque_nm,
        plant.voltages_v,
        plant.disturbance_nm,
    )


def _vehicle(
    plant: Plant, streams: _Streams, pipeline: ControlPipeline, rec: _Recorder, net: Link | None
) -> bool:
    """The messages of one plant step, in the SITL's order; True when an attitude sample went
    out (one control cycle). Without a link the companion answers at once."""
    imu_due, att_due, att_msg_due = streams.due(plant.t_s)
    gyro = streams.gyro
    if imu_due:
        g = wire.gyro(plant.measure_gyro())
        if net is None:
            pipeline.on_gyro(g)
        else:
            net.down.send(plant.t_s, (g, None))
    if att_due:
        # The vehicle's side: ground truth now, then what its sensors report.
        truth = _truth(plant)
        sample = wire.attitude(plant.measure_attitude())
        if gyro and not imu_due:
            plant.measure_gyro()  # ATTITUDE_QUATERNION's rate fields draw one too
        if net is None:
            c = _companion(pipeline, rec, sample, truth)
            assert c is not None
            plant.command_controls(c)
        else:
            net.down.send(plant.t_s, (sample, truth))
        return True
    if att_msg_due:
        # ATTITUDE (20 ms) at a step without ATTITUDE_QUATERNION draws its own samples.
        plant.measure_attitude()
        if gyro and not imu_due:
            plant.measure_gyro()
    return False


def run(
    cfg: Config,
    *,
    reference_spec: str,
    initial_q: Quat,
    duration_s: float,
    seed: int,
    controller: str = "quaternion",
    progress: Progress | None = None,
    plant_cfg: Config | None = None,
    link: LinkModel | None = None,
) -> RunResult:
    """Fly one experiment in process; one trace row per control cycle (attitude sample).

    ``cfg`` is the companion's configuration; the vehicle (plant, sensors) is built from
    ``plant_cfg`` when given (a plant that differs from what the controller was told), else
    from ``cfg``. ``link`` puts :mod:`.netem`'s loss, delay and jitter between the two; without
    it every message arrives at once, as in lockstep.
    """
    from qst_mav.sitl.plant import Plant

    root = np.random.default_rng(seed)
    vcfg = plant_cfg if plant_cfg is not None else cfg
    plant = Plant.from_config(vcfg, root)
    plant.set_state(initial_q, vcfg.plant.initial_rate_rad_s)
    pipeline = build_pipeline(cfg, reference_spec, controller)
    net = Link(link, root.spawn(1)[0]) if link is not None else None

    streams = _Streams(vcfg, plant.step_s)
    n_cycles = max(1, round(duration_s / streams.attitude_s))
    report_every = max(1, round(0.5 / streams.attitude_s))
    rec = _Recorder()
    plant.command_controls((0.0, 0.0, 0.0))  # armed, as the SITL does when it arms
    k = 0
    while k < n_cycles:
        if _vehicle(plant, streams, pipeline, rec, net):
            k += 1
            if progress is not None and k % report_every == 0:
                progress(plant.t_s)
        if net is not None:
            _deliver(net, plant, pipeline, rec)
        if k < n_cycles:
            plant.step()
    if progress is not None:
        progress(plant.t_s)
    return rec.result(vcfg.actuators.kind in ("quanser", "rotor"))


def run_request(req: RunRequest, progress: Progress) -> RunResult:
    """The transport entry point (``runner.TRANSPORTS["inprocess"]``)."""
    return run(
        req.cfg,
        reference_spec=req.reference_spec,
        initial_q=req.initial_q,
        duration_s=req.duration_s,
        seed=req.seed,
        controller=req.controller,
        progress=progress,
    )
