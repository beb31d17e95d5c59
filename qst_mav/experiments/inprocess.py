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

import gc
import itertools
import math
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink

from qst_mav.config import Config
from qst_mav.control.factory import reference_from_config
from qst_mav.experiments import wire
from qst_mav.experiments.netem import Link, LinkModel
from qst_mav.experiments.trace import Trace
from qst_mav.pipeline import GATE_REASONS, ControlPipeline, CycleResult
from qst_mav.quat import Quat, Vec3
from qst_mav.samples import AttitudeSample, GyroSample
from qst_mav.vehicle.plant_vehicle import PlantVehicle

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

    cfg = with_controller(cfg, controller)
    reference = reference_from_config(reference_spec, cfg)
    return ControlPipeline.from_config(cfg, reference)


class _Recorder:
    """The trace being filled, one row per controlled cycle, and the refused samples. A cycle
    keeps its (time, truth, result) as they are; the columns are built once at the end."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, _Truth, CycleResult]] = []
        self.rejected: dict[str, int] = {}
        self.first_rejected_t_s: float | None = None

    def reject(self, why: str, t_s: float) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1
        if self.first_rejected_t_s is None:
            self.first_rejected_t_s = t_s

    def row(self, t_s: float, truth: _Truth, res: CycleResult) -> None:
        """A row of the daemon's cycles.csv (it logs every cycle that ran, also those on a
        refused estimator update), joined with the ground truth."""
        assert res.ref is not None
        self.rows.append((t_s, truth, res))

    def result(self, has_volts: bool) -> RunResult:
        rows = self.rows
        n = len(rows)
        if not n:
            raise ValueError("the pipeline controlled no cycle: nothing to record")

        def arr(vals: Iterable[tuple[float, ...]], width: int) -> npt.NDArray[np.float64]:
            # Every row has ``width`` floats: np.array(vals) without its per-row checks.
            flat = itertools.chain.from_iterable(vals)
            return np.fromiter(flat, dtype=np.float64, count=n * width).reshape(n, width)

        truth = [r[1] for r in rows]
        res = [r[2] for r in rows]
        refs = [r.ref for r in res if r.ref is not None]
        sat = [(m & 1, m & 2, m & 4) for m in (r.sat_mask for r in res)]
        trace = Trace(
            t_s=np.fromiter((r[0] for r in rows), dtype=np.float64, count=n),
            q=arr((x[0] for x in truth), 4),
            q_d=arr((f.q_d for f in refs), 4),
            omega_rad_s=arr((x[1] for x in truth), 3),
            omega_d_rad_s=arr((f.omega_d_rad_s for f in refs), 3),
            tau_nm=arr((r.tau_cmd_nm for r in res), 3),
            s=arr((r.status.s if r.status is not None else _NAN3 for r in res), 3),
            saturated=np.array(sat, dtype=bool).reshape(n, 3),
            tau_applied_nm=arr((x[2] for x in truth), 3),
            voltages_v=arr((x[3] for x in truth), 4) if has_volts else None,
            d_nm=arr((x[4] for x in truth), 3),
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


class _Wire:
    """Both ends of the link in one process: the vehicle's messages as objects (never packed),
    turned into the samples the daemon decodes from them (:mod:`.wire`'s roundings), and the
    companion's answers as the SET_ACTUATOR_CONTROL_TARGET the daemon would send."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.down: list[tuple[Any, _Truth | None]] = []  # (sample, truth at an attitude)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def send(self, msg: Any, droppable: bool) -> None:
        """The vehicle's ``send``: keep the samples, drop the rest (heartbeats, ACKs)."""
        mid = msg.get_msgId()
        if mid == _ATT_Q:
            q = wire.f32x4((msg.q1, msg.q2, msg.q3, msg.q4))
            p = self.plant  # the ground truth: the SITL's log row for this step
            truth = (p.q, p.omega_rad_s, p.applied_torque_nm, p.voltages_v, p.disturbance_nm)
            self.down.append((AttitudeSample(msg.time_boot_ms * 1e-3, q), truth))
        elif mid == _IMU:
            g = (msg.xgyro, msg.ygyro, msg.zgyro)
            self.down.append((GyroSample(msg.time_usec * 1e-6, wire.f32x3(g)), None))

    def take(self) -> list[tuple[Any, _Truth | None]]:
        out, self.down = self.down, []
        return out

    def controls(self, t_s: float, c: Vec3) -> Any:
        """The command answering the sample at ``t_s`` (its time, as the daemon stamps it)."""
        u = [c[0], c[1], c[2], 0.0, 0.0, 0.0, 0.0, 0.0]
        # The class itself: ``set_actuator_control_target_encode`` only calls it.
        return _SETPOINT(wire.time_boot_ms(t_s) * 1000, 0, 1, 1, u)

    def interval(self, msg_id: int, hz: float) -> Any:
        """MAV_CMD_SET_MESSAGE_INTERVAL as the daemon's link sends it (float32 parameters)."""
        us = wire.f32x3((1e6 / hz, 0.0, 0.0))[0]
        return self.mav.command_long_encode(1, 1, _SET_INTERVAL, 0, msg_id, us, 0, 0, 0, 0, 0)


_SET_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
_ATT_Q = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_IMU = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
_SETPOINT = mavlink.MAVLink_set_actuator_control_target_message


def _vehicle(cfg: Config, plant: Plant, link: _Wire, lockstep: bool) -> PlantVehicle:
    """The SITL's vehicle (``qst-mav sitl --armed``, lockstep without a link model), its t = 0
    sample out, then asked for the daemon's rates (``link.*_rate_hz``; IMU 0 = the vehicle's
    default) as ``qst-mav run``'s handshake does."""
    from qst_mav.sitl.params import plant_params

    sc, lc = cfg.sensors, cfg.link
    v = PlantVehicle(
        plant, link.send, gyro=sc.gyro, attitude_rate_hz=sc.attitude_rate_hz,
        imu_rate_hz=sc.imu_rate_hz, offboard_loss_s=cfg.failsafe.offboard_loss_timeout_s,
        lockstep=lockstep, body_params=plant_params(plant),
    )  # fmt: skip
    v.arm_at_start()
    v.emit_due()
    for mid, hz in (
        (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, lc.attitude_rate_hz),
        (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, lc.imu_rate_hz),
    ):
        if hz > 0.0:
            v.on_message(link.interval(mid, hz), plant.t_s)
    # Nobody reads these here, and they draw no noise: off, so the run costs less.
    for mid in (mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET, mavlink.MAVLINK_MSG_ID_SIM_STATE):
        v.set_interval(mid, -1, plant.t_s)
    return v


def _exchange(
    vehicle: PlantVehicle, link: _Wire, pipeline: ControlPipeline, rec: _Recorder, net: Link | None
) -> int:
    """What the vehicle sent this step goes to the companion, whose answers go back: at once
    without a link model (lockstep), else through :mod:`.netem` both ways. Returns how many
    attitude samples went out (control cycles)."""
    t, eps = vehicle.plant.t_s, 0.5 * vehicle.plant.step_s
    cycles = 0
    for sample, truth in link.take():
        cycles += truth is not None
        if net is not None:
            net.down.send(t, (sample, truth))
            continue
        c = _companion(pipeline, rec, sample, truth)
        if c is not None:
            vehicle.on_message(link.controls(sample.t_s, c), t)
    if net is not None:
        for sample, truth in net.down.receive(t, eps):
            c = _companion(pipeline, rec, sample, truth)
            if c is not None:
                net.up.send(t, link.controls(sample.t_s, c))
        for m in net.up.receive(t, eps):
            vehicle.on_message(m, t)
    return cycles


@contextmanager
def _collector_paused() -> Iterator[None]:
    """Python's cyclic garbage collector off for the loop, as it was after. The loop makes no
    reference cycles (a run leaves the same unreachable objects, all from its set-up, for any
    length), but the collector's passes, every few hundred allocations, walk the growing trace
    each time: 3-4 % of the run. Its garbage is collected as usual once the collector is back."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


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
    wire_ = _Wire(plant)
    vehicle = _vehicle(vcfg, plant, wire_, lockstep=net is None)

    attitude_s = max(1.0 / cfg.link.attitude_rate_hz, plant.step_s)
    n_cycles = max(1, round(duration_s / attitude_s))
    report_every = max(1, round(0.5 / attitude_s))
    rec = _Recorder()
    k = 0
    step = vehicle.step
    with _collector_paused():
        while True:
            # Most plant steps (1 kHz against 250 Hz samples) send nothing: without a link
            # model there is nothing to exchange then (the wire's own buffer says so).
            if net is not None or wire_.down:
                for _ in range(_exchange(vehicle, wire_, pipeline, rec, net)):
                    k += 1
                    if progress is not None and k % report_every == 0:
                        progress(plant.t_s)
                if k >= n_cycles:
                    break
            step()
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
