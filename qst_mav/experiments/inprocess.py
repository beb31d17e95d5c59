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
from pymavlink.dialects.v20 import common as mavlink

from qst_mav.config import Config
from qst_mav.control.factory import reference_from_config
from qst_mav.experiments import wire
from qst_mav.experiments.netem import Link, LinkModel
from qst_mav.experiments.trace import Trace, has_voltages, saturated_axes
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


# A trace row's floats, in the order :meth:`_Recorder.row` writes them: (name, width).
_ROW = (
    ("t_s", 1), ("q", 4), ("q_d", 4), ("omega_rad_s", 3), ("omega_d_rad_s", 3), ("tau_nm", 3),
    ("s", 3), ("tau_applied_nm", 3), ("voltages_v", 4), ("d_nm", 3), ("sat_mask", 1),
)  # fmt: skip
_ROW_WIDTH = sum(w for _, w in _ROW)


class _Recorder:
    """The trace being filled, one row per controlled cycle, and the refused samples. The rows
    go into one flat list of floats: nothing the garbage collector tracks piles up (tuples or
    results kept per cycle made its passes walk the whole trace, 1-10 % of a run)."""

    def __init__(self) -> None:
        self.flat: list[float] = []
        self.rejected: dict[str, int] = {}
        self.first_rejected_t_s: float | None = None

    def reject(self, why: str, t_s: float) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1
        if self.first_rejected_t_s is None:
            self.first_rejected_t_s = t_s

    def row(self, t_s: float, truth: _Truth, res: CycleResult) -> None:
        """A row of the daemon's cycles.csv (it logs every cycle that ran, also those on a
        refused estimator update), joined with the ground truth."""
        ref, st = res.ref, res.status
        assert ref is not None
        q, w, tau_applied, volts, d = truth
        s = st.s if st is not None else _NAN3
        self.flat.extend(
            (t_s, *q, *ref.q_d, *w, *ref.omega_d_rad_s, *res.tau_cmd_nm, *s, *tau_applied,
             *volts, *d, res.sat_mask)
        )  # fmt: skip

    def result(self, has_volts: bool) -> RunResult:
        n = len(self.flat) // _ROW_WIDTH
        if not n:
            raise ValueError("the pipeline controlled no cycle: nothing to record")
        rows = np.array(self.flat, dtype=np.float64).reshape(n, _ROW_WIDTH)
        cols: dict[str, npt.NDArray[np.float64]] = {}
        i = 0
        for name, width in _ROW:
            cols[name] = np.ascontiguousarray(rows[:, i] if width == 1 else rows[:, i : i + width])
            i += width
        mask = cols.pop("sat_mask").astype(np.int64)
        trace = Trace(
            saturated=saturated_axes(mask),
            **{k: v for k, v in cols.items() if k != "voltages_v"},
            voltages_v=cols["voltages_v"] if has_volts else None,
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
    # Nobody reads these here, and they draw no noise: off, so the run costs less. (ATTITUDE
    # stays: on a step without ATTITUDE_QUATERNION it draws a sample, as the SITL's does.)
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
    while True:
        # Most plant steps (1 kHz against 250 Hz samples) send nothing: without a link model
        # there is nothing to exchange then (the wire's own buffer says so).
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
    return rec.result(has_voltages(vcfg.actuators.kind))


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
