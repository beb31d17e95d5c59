"""The baseline attitude laws (controller.kind): signs, limits, windup, closed loops, config."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import REPO as REPO_ROOT

from qst_mav import config, quat
from qst_mav.config import Config, ConfigError
from qst_mav.control.euler_baseline import EulerSuperTwistingController
from qst_mav.control.factory import controller_from_config, reference_from_config
from qst_mav.control.geometric import GeometricController
from qst_mav.control.lqr import LqrController, lqr_axis_gains
from qst_mav.control.px4_cascade import Px4CascadeController
from qst_mav.control.reference import RefSample
from qst_mav.control.supertwisting import SuperTwistingController
from qst_mav.experiments import inprocess, metrics
from qst_mav.pipeline import ControlPipeline

CONFIGS = REPO_ROOT / "configs"
RIG_FILES = {
    "sta": "quanser_3dof_tuned.toml",
    "px4-cascade": "quanser_3dof_px4_cascade.toml",
    "lqr": "quanser_3dof_lqr.toml",
    "geometric": "quanser_3dof_geometric.toml",
}
CLASSES = {
    "sta": SuperTwistingController,
    "euler-sta": EulerSuperTwistingController,
    "px4-cascade": Px4CascadeController,
    "lqr": LqrController,
    "geometric": GeometricController,
}
BASELINES = ("px4-cascade", "lqr", "geometric")
KINDS = tuple(CLASSES)
HOLD = RefSample(quat.IDENTITY, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
DT = 0.004
PAPER_Q0 = quat.normalize((0.96, 0.2, 0.2, -0.1))


def _rig(kind: str) -> Config:
    """The shipped rig configuration of ``kind`` (euler-sta: the tuned STA file's gains)."""
    cfg = config.load(CONFIGS / RIG_FILES.get(kind, RIG_FILES["sta"]))
    if kind == "euler-sta":
        cfg = replace(cfg, controller=replace(cfg.controller, kind="euler-sta"))
    return replace(cfg, disturbance=replace(cfg.disturbance, pulses=()))


def _raw_tables() -> dict[str, dict[str, object]]:
    out = {}
    for kind in BASELINES:
        raw = tomllib.loads((CONFIGS / RIG_FILES[kind]).read_text())
        out[kind] = raw["controller"][kind.replace("-", "_")]
    return out


def _free_body(kind: str) -> Config:
    """configs/free_body.toml (ideal 2 N m actuators, gyro) flying ``kind`` with the rig's
    gains (J-scaled, so the same loop on the same inertia)."""
    raw = tomllib.loads((CONFIGS / "free_body.toml").read_text())
    raw["controller"]["kind"] = kind
    raw["controller"].update({k.replace("-", "_"): t for k, t in _raw_tables().items()})
    return config.load_dict(raw, "free_body+" + kind)


@pytest.mark.parametrize("kind", KINDS)
def test_factory_and_pipeline_build_the_kind_the_config_names(kind):
    cfg = _rig(kind)
    assert type(controller_from_config(cfg)) is CLASSES[kind]
    pipe = ControlPipeline.from_config(cfg, reference_from_config("hold", cfg))
    assert type(pipe.controller) is CLASSES[kind]


def test_experiments_fly_the_configs_kind_and_the_euler_baseline_through_the_config():
    cfg = _rig("px4-cascade")
    assert type(inprocess.build_pipeline(cfg, "hold", "quaternion").controller) is (
        Px4CascadeController
    )
    euler = inprocess.with_controller(cfg, "euler")
    assert euler.controller.kind == "euler-sta"
    assert type(inprocess.build_pipeline(cfg, "hold", "euler").controller) is (
        EulerSuperTwistingController
    )


def _controller(kind: str):
    return controller_from_config(_rig(kind))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("axis", range(3))
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_torque_opposes_attitude_and_rate_errors_on_every_axis(kind, axis, sign):
    rv = [0.0, 0.0, 0.0]
    rv[axis] = sign * math.radians(5.0)
    tau, _ = _controller(kind).update(quat.from_rotvec((rv[0], rv[1], rv[2])), (0, 0, 0), HOLD, DT)
    assert sign * tau[axis] < 0.0
    # the torque is about that axis (the other two are at least 10x smaller)
    assert all(abs(tau[j]) < 0.1 * abs(tau[axis]) for j in range(3) if j != axis)
    w = [0.0, 0.0, 0.0]
    w[axis] = sign * 0.2
    tau, _ = _controller(kind).update(quat.IDENTITY, (w[0], w[1], w[2]), HOLD, DT)
    assert sign * tau[axis] < 0.0


unit_axis = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(
    lambda v: math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2) > 0.1
)


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(KINDS), axis=unit_axis, angle_deg=st.floats(1.0, 30.0))
def test_torque_turns_towards_the_reference_for_any_small_error(kind, axis, angle_deg):
    n = math.sqrt(sum(a * a for a in axis))
    a = math.radians(angle_deg) / n
    rv = (axis[0] * a, axis[1] * a, axis[2] * a)
    tau, st_ = _controller(kind).update(quat.from_rotvec(rv), (0.0, 0.0, 0.0), HOLD, DT)
    # positive work against the error: the torque has a component along -axis
    assert sum(t * r for t, r in zip(tau, rv, strict=True)) < 0.0
    assert st_.error_deg == pytest.approx(angle_deg, abs=1e-6)


finite = st.floats(-1.0, 1.0)
quats = st.tuples(finite, finite, finite, finite).filter(lambda q: quat.norm(q) > 0.1)
rates = st.tuples(*[st.floats(-20.0, 20.0)] * 3)


@settings(max_examples=60, deadline=None)
@given(
    kind=st.sampled_from(KINDS),
    seq=st.lists(st.tuples(quats, rates, quats, rates), min_size=1, max_size=40),
)
def test_torque_never_beyond_the_limits(kind, seq):
    cfg = _rig(kind)
    lim = cfg.torque_limits_nm()
    c = controller_from_config(cfg)
    for q, w, qd, wd in seq:
        ref = RefSample(quat.normalize(qd), wd, (5.0 * wd[2], -wd[0], wd[1]))
        tau, s = c.update(q, w, ref, DT)
        assert all(abs(t) <= li * (1 + 1e-12) for t, li in zip(tau, lim, strict=True))
        for t, li, sat in zip(tau, lim, s.saturated, strict=True):
            assert sat or abs(t) < li * (1 - 1e-12)  # at the limit = flagged saturated


@pytest.mark.parametrize("kind", ["px4-cascade", "lqr"])
def test_integral_does_not_wind_up_while_saturated(kind):
    """30 s held 25 deg off in pitch (the torque saturates): the integral stays at its
    limit or below (conditional integration keeps it near zero)."""
    cfg = _rig(kind)
    c = controller_from_config(cfg)
    q = quat.from_rotvec((0.0, math.radians(25.0), 0.0))
    sats = []
    for _ in range(round(30.0 / DT)):
        _, s = c.update(q, (0.0, 0.0, 0.0), HOLD, DT)
        sats.append(s.saturated[1])
    assert sum(sats) > 0.9 * len(sats)  # it really was saturated
    lim_acc = 0.3 * cfg.torque_limits_nm()[1] / cfg.plant.inertia_kg_m2[1]
    assert abs(s.integral[1]) <= lim_acc * (1 + 1e-9)
    # conditional integration: no integration into the clipped side at all
    assert abs(s.integral[1]) < 0.05 * lim_acc


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["px4-cascade", "lqr", "geometric"])
def test_recovers_without_windup_overshoot_after_a_long_saturating_push(kind):
    """The rig pushed onto its pitch hard stop by 1.5 N m (over the 1.12 N m authority) for
    4 s: the law saturates the whole time; released, it comes back without a windup swing."""
    cfg = _rig(kind)
    pulse = config.PulseConfig(t_s=1.0, axis="pitch", magnitude_nm=1.5, duration_s=4.0)
    cfg = replace(cfg, disturbance=replace(cfg.disturbance, pulses=(pulse,)))
    tr = inprocess.run(
        cfg, reference_spec="hold", initial_q=quat.IDENTITY, duration_s=9.0, seed=3
    ).trace
    pitch = np.degrees(quat.to_euler_batch(tr.q)[:, 1])
    push = (tr.t_s > 2.0) & (tr.t_s < 5.0)
    assert pitch[push].min() > 30.0  # on the stop (37.5 deg)
    assert tr.saturated[push, 1].mean() > 0.95
    after = tr.t_s > 5.0
    # overshoot below level after release: small (a wound-up integral would swing it far)
    assert -pitch[after].min() < 3.0
    err = metrics.error_deg(tr)
    assert err[tr.t_s > 7.0].max() < 0.5


@pytest.mark.slow
@pytest.mark.parametrize("kind", [*BASELINES, "euler-sta"])
def test_converges_from_the_papers_start_on_the_rig(kind):
    cfg = _rig(kind)
    tr = inprocess.run(cfg, reference_spec="hold", initial_q=PAPER_Q0, duration_s=8.0, seed=0).trace
    m = metrics.compute(tr)
    assert m["converged"]
    assert m["final_error_deg"] < 0.1
    if kind in BASELINES:
        # the cascade 0.56 s, geometric 1.1 s, LQR 1.5 s (README); the STAs take ~4 s
        assert m["settling_time_s"] < 2.0
    lim = cfg.torque_limits_nm()
    assert np.all(np.abs(tr.tau_nm) <= np.array(lim) * (1 + 1e-9))


@pytest.mark.slow
@pytest.mark.parametrize("kind", BASELINES)
def test_tracks_the_sine_reference_with_its_feed_forward(kind):
    """The experiment's tracking sine (10, 10, 20 deg at 0.1, 0.1, 0.05 Hz) on the rig.
    Without the reference's rate fed forward the cascade alone would lag about
    omega_d / attitude_p = 1 deg in yaw; measured 0.02-0.05 deg."""
    tr = inprocess.run(
        _rig(kind), reference_spec="sine", initial_q=quat.IDENTITY, duration_s=12.0, seed=0
    ).trace
    err = metrics.error_deg(tr)
    assert err[tr.t_s > 2.0].max() < 0.2


def _half_turn(axis: tuple[float, float, float], deg: float) -> quat.Quat:
    n = math.sqrt(sum(a * a for a in axis))
    a = math.radians(deg) / n
    return quat.from_rotvec((axis[0] * a, axis[1] * a, axis[2] * a))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["px4-cascade", "geometric"])
@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (1.0, -1.0, 1.0)])
def test_179_deg_start_on_the_free_body_turns_the_short_way(kind, axis):
    cfg = _free_body(kind)
    tr = inprocess.run(
        cfg, reference_spec="hold", initial_q=_half_turn(axis, 179.0), duration_s=6.0, seed=1
    ).trace
    err = metrics.error_deg(tr)
    assert err[0] == pytest.approx(179.0, abs=0.2)
    # the long way round would pass through 180 deg; the short way never exceeds the start
    assert err.max() < 179.5
    assert err[tr.t_s > 4.0].max() < 0.5


@pytest.mark.slow
@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (1.0, -1.0, 1.0)])
def test_lqr_converges_within_its_region_on_the_free_body(axis):
    """LQR is local: tested from 90 deg off (the region claimed in its docstring)."""
    cfg = _free_body("lqr")
    tr = inprocess.run(
        cfg, reference_spec="hold", initial_q=_half_turn(axis, 90.0), duration_s=6.0, seed=1
    ).trace
    err = metrics.error_deg(tr)
    assert err.max() < 90.5
    assert err[tr.t_s > 4.0].max() < 0.5


def test_lqr_design_is_stable_and_slower_where_authority_is_less():
    j, lim = (0.0552, 0.0552, 0.110), (1.12, 1.12, 0.35)
    gains = [lqr_axis_gains(j[i], lim[i], (200.0, 60.0, 0.3), 1.0) for i in range(3)]
    for (ki, ke, kw), ji in zip(gains, j, strict=True):
        a = np.array([[0, 1, 0], [0, 0, 1], [-ki / ji, -ke / ji, -kw / ji]])
        assert np.all(np.linalg.eigvals(a).real < 0)
    assert gains[2][1] / j[2] < gains[0][1] / j[0]  # yaw: less authority, lower bandwidth
    # R = w / tau_max^2: doubling the authority and w together changes nothing
    assert lqr_axis_gains(0.0552, 2.24, (200.0, 60.0, 0.3), 4.0) == pytest.approx(gains[0])


@settings(max_examples=100, deadline=None)
@given(a=rates.filter(lambda v: quat.norm((0.0, *v)) > 1e-3), b=rates)
def test_from_two_vectors_is_the_shortest_rotation(a, b):
    nb = quat.norm((0.0, *b))
    if nb < 1e-3:
        return
    q = quat.from_two_vectors(a, b)
    ra = quat.rotate(q, a)
    na = quat.norm((0.0, *a))
    assert ra == pytest.approx(tuple(x * na / nb for x in b), abs=1e-9 * na + 1e-9)
    cosang = sum(x * y for x, y in zip(a, b, strict=True)) / (na * nb)
    want = math.acos(max(-1.0, min(1.0, cosang)))
    assert quat.angle_between(q, quat.IDENTITY) == pytest.approx(want, abs=1e-6)


# ---- configuration ---------------------------------------------------------------------------


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_unknown_kind_names_the_file_and_key(tmp_path):
    text = (
        (CONFIGS / RIG_FILES["sta"])
        .read_text()
        .replace("[controller]\n", '[controller]\nkind = "pid"\n', 1)
    )
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=r"c\.toml: \[controller\.kind\] 'pid' is not allowed"):
        config.load(p)


@pytest.mark.parametrize("kind", BASELINES)
def test_missing_gain_or_table_names_the_file_and_key(tmp_path, kind):
    table = kind.replace("-", "_")
    text = (CONFIGS / RIG_FILES[kind]).read_text()
    raw = tomllib.loads(text)
    first = next(iter(raw["controller"][table]))
    lines = text.splitlines(keepends=True)
    start = lines.index(f"[controller.{table}]\n")
    no_gain = [ln for i, ln in enumerate(lines) if not (i > start and ln.startswith(first + " "))]
    p = _write(tmp_path, "".join(no_gain))
    with pytest.raises(ConfigError, match=rf"c\.toml: \[controller\.{table}\.{first}\] missing"):
        config.load(p)
    no_table = "".join(lines[:start]) + "".join(
        ln for ln in lines[start + 1 :] if ln.split("=")[0].strip() not in raw["controller"][table]
    )
    p = _write(tmp_path, no_table)
    with pytest.raises(ConfigError, match=rf"c\.toml: \[controller\.{table}\] missing required"):
        config.load(p)


def test_factory_refuses_a_hand_built_config_without_its_table():
    cfg = _rig("sta")
    cfg = replace(cfg, controller=replace(cfg.controller, kind="geometric"))
    with pytest.raises(ConfigError, match=r"\[controller\.geometric\] missing required table"):
        controller_from_config(cfg)
    with pytest.raises(ConfigError, match=r"\[controller\.kind\] 'pid' is not allowed"):
        controller_from_config(replace(cfg, controller=replace(cfg.controller, kind="pid")))


@pytest.mark.parametrize("name", sorted(RIG_FILES.values()))
def test_shipped_configs_pass_config_show(name, capsys):
    from qst_mav.cli import main

    assert main(["config", "show", str(CONFIGS / name)]) == 0
    assert "controller.kind" in capsys.readouterr().out
