"""``qst-mav compare``: metrics on synthetic traces, the scenario registry, the link model, and
small campaigns on the local pool and a Dask LocalCluster (same numbers, resume = one go)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from support import CONFIGS
from test_experiment_metrics import make_trace  # one synthetic-trace builder

from qst_mav import config, configfile, quat
from qst_mav.cli import main
from qst_mav.compare import campaign, engines, metrics, report
from qst_mav.compare.runs import Task, configs, fly, run_task
from qst_mav.compare.scenarios import SCENARIOS, Spec, spec_of
from qst_mav.experiments import inprocess
from qst_mav.experiments.netem import LinkModel
from qst_mav.experiments.trace import Trace

# ---- metrics on synthetic traces ---------------------------------------------------------------


def _roll_trace(angle_deg: np.ndarray, t: np.ndarray, volts: float = 0.0) -> Trace:
    """Attitude = a roll of ``angle_deg`` about x, reference level; tau = the angle (N m);
    four motors at ``volts``."""
    n = len(t)
    tau = np.stack([angle_deg, np.zeros(n), np.zeros(n)], axis=1)
    tr = make_trace(t, angle_deg, tau=tau)
    return dataclasses.replace(tr, voltages_v=np.full((n, 4), volts))


def _rig_cfg(pulses: bool = False):  # type: ignore[no-untyped-def]
    from dataclasses import replace

    from qst_mav import config

    cfg = config.load(configfile.shipped_config("quanser_3dof_tuned"))
    return cfg if pulses else replace(cfg, disturbance=replace(cfg.disturbance, pulses=()))


def test_metrics_of_a_damped_roll_with_overshoot() -> None:
    t = np.arange(0.0, 10.0, 0.004)
    # 10 deg decaying as a damped cosine: first undershoot about -10 exp(-pi/2) deg
    ang = 10.0 * np.exp(-t / (1.0 / math.pi * 2.0)) * np.cos(math.pi * t)
    tr = _roll_trace(ang, t, volts=2.0)
    spec = Spec(quat.IDENTITY)
    m = metrics.row(tr, _rig_cfg(), spec)
    past = float(np.max(-ang)) / 10.0 * 100.0
    assert m["overshoot_pct"] == pytest.approx(past, rel=1e-6)
    # settling: the last time |angle| leaves 0.2 deg (2 % of 10)
    outside = np.nonzero(np.abs(ang) > 0.2)[0]
    assert m["settling_time_s"] == pytest.approx(t[outside[-1] + 1], abs=1e-9)
    assert m["torque_tv_nm"] == pytest.approx(float(np.sum(np.abs(np.diff(ang)))), rel=1e-9)
    assert m["energy_v2s"] == pytest.approx(4 * 2.0**2 * 10.0, rel=1e-3)
    assert m["peak_error_deg"] == pytest.approx(10.0, rel=1e-6)
    assert m["diverged"] is False and m["converged"] is True
    assert m["pulse_peak_deg"] is None


def test_metrics_call_a_run_that_grows_diverged_and_never_settled() -> None:
    t = np.arange(0.0, 5.0, 0.004)
    tr = _roll_trace(10.0 + 8.0 * t, t)
    m = metrics.row(tr, _rig_cfg(), Spec(quat.IDENTITY))
    assert m["diverged"] is True
    assert m["settling_time_s"] == math.inf
    assert m["overshoot_pct"] == 0.0
    assert m["steady_error_deg"] == pytest.approx(10.0 + 8.0 * t[-1], rel=1e-6)


def test_metrics_per_pulse_peak_and_recovery() -> None:
    from dataclasses import replace

    from qst_mav.config import PulseConfig

    t = np.arange(0.0, 6.0, 0.004)
    ang = np.where((t >= 2.0) & (t < 3.0), 3.0, 0.1)  # out of the 1 deg band for 1 s
    ang = np.where(t >= 4.0, 0.1 + 2.0 * (t >= 4.0), ang)  # second pulse never recovers
    cfg = _rig_cfg()
    pulses = tuple(PulseConfig(t_s=x, axis="roll", magnitude_nm=0.3) for x in (2.0, 4.0, 99.0))
    cfg = replace(cfg, disturbance=replace(cfg.disturbance, pulses=pulses))
    m = metrics.row(_roll_trace(ang, t), cfg, Spec(quat.IDENTITY))  # the pulse at 99 s: after
    assert m["pulse_peak_deg"] == pytest.approx(3.0, rel=1e-6)  # the worst of 3.0 and 2.1
    assert m["pulse_recovery_s"] == math.inf
    assert m["pulses_unrecovered"] == 1
    ang2 = np.where((t >= 2.0) & (t < 3.0), 3.0, 0.1)
    m2 = metrics.row(_roll_trace(ang2, t), cfg, Spec(quat.IDENTITY))
    assert m2["pulse_recovery_s"] == pytest.approx(1.0, abs=0.005)
    assert m2["pulse_peak_deg"] == pytest.approx(3.0, rel=1e-6)
    assert m2["pulses_unrecovered"] == 0


# ---- scenarios and the link model ------------------------------------------------------------


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_every_scenario_flies_briefly_and_gives_every_metric(name: str) -> None:
    row = run_task(Task("sta", name, 3, 0.6))
    for k in report.METRICS:
        assert k in row
    assert math.isfinite(row["peak_error_deg"])
    assert row["scenario"] == name


def test_scenarios_change_what_they_say() -> None:
    base_j = (0.0552, 0.0552, 0.110)
    for name, k in (("inertia+30", 1.3), ("inertia-30", 0.7)):
        cfg, vehicle = configs(Task("sta", name, 0, 1.0), spec_of(name, 0, 1.0))
        assert cfg.plant.inertia_kg_m2 == pytest.approx(base_j)
        assert vehicle.plant.inertia_kg_m2 == pytest.approx([k * j for j in base_j])
    cfg, vehicle = configs(Task("sta", "motor-lag-4x", 0, 1.0), spec_of("motor-lag-4x", 0, 1.0))
    assert (cfg.actuators.time_constant_s, vehicle.actuators.time_constant_s) == (0.0048, 0.0192)
    cfg, vehicle = configs(
        Task("euler-sta", "encoder-half", 0, 1.0), spec_of("encoder-half", 0, 1.0)
    )
    assert cfg.sensors.encoder_counts_per_rev == vehicle.sensors.encoder_counts_per_rev == 4096
    assert cfg.controller.kind == "euler-sta"
    for kind in ("px4-cascade", "lqr", "geometric"):
        cfg, _ = configs(Task(kind, "random-so3", 0, 1.0), spec_of("random-so3", 0, 1.0))
        assert cfg.controller.kind == kind and cfg.plant.kind == "free_body"
        assert getattr(cfg.controller, kind.replace("-", "_")) is not None
    trace, _, _ = fly(Task("sta", "constant", 0, 0.3))
    assert trace.d_nm is not None and np.allclose(trace.d_nm[1:], 0.1)
    # random starts differ per seed, and repeat for the same seed
    assert spec_of("random-so3", 1, 1.0).initial_q != spec_of("random-so3", 2, 1.0).initial_q
    assert spec_of("constant", 1, 1.0) == spec_of("constant", 1, 1.0)


def test_random_attitudes_cover_so3() -> None:
    qs = np.array([spec_of("random-so3", s, 1.0).initial_q for s in range(400)])
    angles = np.degrees(2.0 * np.arccos(np.clip(qs[:, 0], -1.0, 1.0)))
    # uniform on SO(3): P(angle < 90 deg) = (pi/2 - 1)/pi ~ 0.18; angles near 180 occur
    assert 0.12 < float(np.mean(angles < 90.0)) < 0.25
    assert float(np.max(angles)) > 160.0


def _rig_run(link: LinkModel | None, seed: int = 2, duration_s: float = 1.0) -> Trace:
    cfg = _rig_cfg()
    q0 = quat.normalize(cfg.experiment.initial_attitude)
    res = inprocess.run(
        cfg, reference_spec="hold", initial_q=q0, duration_s=duration_s, seed=seed, link=link
    )
    return res.trace


def test_an_ideal_link_changes_nothing_and_a_lossy_one_drops_its_share() -> None:
    a, b = _rig_run(None), _rig_run(LinkModel())
    for f in fields(Trace):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        assert (va is None and vb is None) or np.array_equal(va, vb, equal_nan=va.dtype != bool)
    lossy = _rig_run(LinkModel(loss=0.2), duration_s=4.0)
    assert 0.74 < len(lossy) / 1000 < 0.86  # 1000 samples sent, 20 % +/- sampling noise lost
    late = _rig_run(LinkModel(delay_s=0.015))
    # the first command reaches the plant 30 ms later than without the delay
    first = int(np.argmax(np.any(np.abs(a.tau_applied_nm) > 1e-9, axis=1)))  # type: ignore[arg-type]
    first_late = int(np.argmax(np.any(np.abs(late.tau_applied_nm) > 1e-9, axis=1)))  # type: ignore[arg-type]
    assert (late.t_s[first_late] - a.t_s[first]) == pytest.approx(0.032, abs=0.0045)


def test_plant_sine_disturbance_is_the_configured_sinusoid() -> None:
    from qst_mav import config
    from qst_mav.sitl.plant import Plant

    raw = configfile.edit(
        configfile.read_raw(configfile.shipped_config("free_body")),
        {
            "disturbance.sine_amplitude_nm": [0.1, 0.2, 0.0],
            "disturbance.sine_frequency_hz": 2.0,
            "disturbance.sine_phase_deg": [0.0, 90.0, 0.0],
        },
    )
    plant = Plant.from_config(config.load_dict(raw), np.random.default_rng(0))
    for k in range(300):
        plant.step()
        t = k * plant.step_s
        d = plant.disturbance_nm
        assert d[0] == pytest.approx(0.1 * math.sin(4 * math.pi * t), abs=1e-12)
        assert d[1] == pytest.approx(0.2 * math.cos(4 * math.pi * t), abs=1e-12)
        assert d[2] == 0.0


# ---- campaigns ---------------------------------------------------------------------------------

SMALL = ["--controllers", "sta,euler-sta", "--scenarios", "stabilize,loss-20", "--runs", "2"]
SMALL += ["--seed", "5", "--duration", "1.5", "--no-figures", "--workers", "2"]


def _rows(out: Path) -> dict[tuple[object, ...], dict[str, object]]:
    return {campaign.row_key(r): r for r in campaign.load_rows(out)}


@pytest.mark.timeout(120)
def test_local_and_dask_engines_give_identical_runs(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    loc, dsk = tmp_path / "local", tmp_path / "dask"
    assert main(["compare", *SMALL, "--out", str(loc)]) == 0
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        args = ["--engine", "dask", "--scheduler", cluster.scheduler_address]
        assert main(["compare", *SMALL, *args, "--out", str(dsk)]) == 0
    a, b = _rows(loc), _rows(dsk)
    assert len(a) == 8 and a == b
    assert (loc / "runs.csv").read_text() == (dsk / "runs.csv").read_text()
    # the seeds matter where the scenario draws (loss-20's start tilt and its drops)
    assert a[("sta", "loss-20", 5, 1.5)] != a[("sta", "loss-20", 6, 1.5)]


@pytest.mark.timeout(120)
def test_dask_engine_starts_its_own_local_cluster(tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    plan = campaign.Plan(
        controllers=("px4-cascade",),
        scenarios=("track",),
        runs=2,
        seed=0,
        duration_s=0.5,
        out_dir=tmp_path,
        engine="dask",
        workers=1,
    )
    out = campaign.run(plan)
    assert out.complete and out.ran == 2
    assert [r["rmse_deg"] for r in out.rows] == [
        run_task(Task("px4-cascade", "track", k, 0.5))["rmse_deg"] for k in (0, 1)
    ]


@pytest.mark.timeout(120)
def test_interrupted_and_resumed_campaign_gives_the_same_table(tmp_path: Path) -> None:
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(["compare", *SMALL, "--out", str(one)]) == 0
    assert main(["compare", *SMALL, "--out", str(two), "--max-runs", "3"]) == 0
    assert len(campaign.load_rows(two)) == 3
    assert "| sta |" in (two / "summary.md").read_text()  # the finished runs are reported
    with open(two / campaign.STORE, "a") as fh:
        fh.write('{"controller": "sta", "torn')  # a line cut short by a kill
    assert main(["compare", *SMALL, "--out", str(two)]) == 0
    assert (one / "summary.md").read_text() == (two / "summary.md").read_text()
    assert (one / "runs.csv").read_text() == (two / "runs.csv").read_text()


@pytest.mark.timeout(120)
def _default_sigint() -> None:
    # The child starts with SIGINT at its default and unblocked, whatever the test process's
    # own state (an ignored or blocked SIGINT is inherited through exec, and Python then
    # installs no KeyboardInterrupt handler): the test is about the campaign's handling.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def test_sigint_stops_cleanly_keeps_runs_and_resume_completes(tmp_path: Path) -> None:
    out = tmp_path / "c"
    args = [sys.executable, "-m", "qst_mav", "compare", "--controllers", "sta"]
    # 40 runs per scenario: a 3 s run takes well under 0.1 s, so with fewer a loaded machine
    # can finish the whole campaign between the first stored row and the signal
    args += ["--scenarios", "stabilize,constant", "--runs", "40", "--duration", "3"]
    args += ["--workers", "1", "--no-figures", "--out", str(out)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(
        args,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        preexec_fn=_default_sigint,
    )
    store = out / campaign.STORE
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (store.is_file() and store.read_text().count("\n")):
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 130, err.decode()
    assert b"Traceback" not in err
    kept = len(campaign.load_rows(out))
    assert 1 <= kept < 80
    done = subprocess.run(args, capture_output=True, timeout=120, env=env)
    assert done.returncode == 0, done.stderr.decode()
    assert len(_rows(out)) == 80
    assert f"{80 - kept} runs flown, {kept} found" in done.stdout.decode()


def test_unknown_names_are_a_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    for bad in (["--controllers", "sta,pid"], ["--scenarios", "stabilize,wind"]):
        assert main(["compare", *bad, "--out", "/nonexistent/x"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "unknown" in err


def test_dask_missing_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(engines.EngineError, match="pip install"):
        list(engines.dask(run_task, [Task("sta", "stabilize", 0, 0.1)]))


def test_summary_bolds_the_best_median_only() -> None:
    rows = [
        {"controller": c, "scenario": "track", "seed": s, "duration_s": 1.0, "rmse_deg": v,
         "peak_error_deg": 1.0, "torque_tv_nm": 1.0, "saturated_fraction": 0.0,
         "energy_v2s": None, "diverged": False}
        for c, vals in (("a", (1.0, 3.0, 2.0)), ("b", (0.5, 9.0, 0.7)))
        for s, v in enumerate(vals)
    ]  # fmt: skip
    md = report.summary(rows, ["a", "b"], ["track"])
    assert "| a | 2 (3) | 1 (1) |" in md
    assert "| b | **0.7 (9)** | 1 (1) |" in md
    assert report.median_tasks(rows, ["a", "b"], ["track"]) == [
        Task("a", "track", 2, 1.0),
        Task("b", "track", 2, 1.0),
    ]
    _ = json.dumps(rows)


@pytest.mark.timeout(120)
def test_bench_loop_prints_its_tables(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["bench", "loop", "--controllers", "sta", "--duration", "0.5", "--repeat", "1"]
    args += ["--campaign", "--runs", "1", "--scenarios", "stabilize,loss-20", "--workers", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    row = next(ln for ln in out.splitlines() if ln.startswith("| sta | 125 |"))  # 0.5 s at 250 Hz
    assert float(row.split("|")[4].strip().rstrip("x")) > 0.0
    assert "| local | 1 | 2 |" in out


def test_controller_variants_fly_another_configs_gains(capsys: pytest.CaptureFixture[str]) -> None:
    proper = config.load(str(CONFIGS / "quanser_3dof_proper.toml")).controller
    for name in ("sta-proper", "sta@quanser_3dof_proper", "sta@configs/quanser_3dof_proper.toml"):
        cfg, _ = configs(Task(name, "stabilize", 0, 1.0), spec_of("stabilize", 0, 1.0))
        c = cfg.controller
        assert (c.kind, c.discretization, c.lambda_, c.k3, c.k4) == (
            "sta",
            "proper",
            proper.lambda_,
            proper.k3,
            proper.k4,
        )
    # the plain kind flies the scenario's own gains: the rig's default, the designer's output;
    # on the free body too (its own file has the paper's gains), the sensors staying the body's
    designed = config.load(str(CONFIGS / "quanser_3dof_designed.toml")).controller
    for scenario in ("stabilize", "random-so3"):
        cfg, _ = configs(Task("sta", scenario, 0, 1.0), spec_of(scenario, 0, 1.0))
        c = cfg.controller
        assert (c.discretization, c.lambda_, c.k3, c.k4, c.decoupled) == (
            "proper",
            designed.lambda_,
            designed.k3,
            designed.k4,
            True,
        )
    assert cfg.sensors.gyro  # the last one, the free body, keeps its gyro
    tuned = config.load(str(CONFIGS / "quanser_3dof_tuned.toml")).controller
    for name in ("sta-tuned", "euler-sta"):  # the Euler law flies the gains it was written for
        cfg, _ = configs(Task(name, "stabilize", 0, 1.0), spec_of("stabilize", 0, 1.0))
        c = cfg.controller
        assert (c.kind, c.discretization, c.k1, c.k2) == (
            name.split("-tuned")[0],
            "implicit",
            tuned.k1,
            tuned.k2,
        )
    for bad in ("sta@nope", "sta-nope", "pid@proper", "px4-cascade@proper", "sta@/no/such.toml"):
        assert main(["compare", "--controllers", bad, "--out", "/nonexistent/x"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and bad in err, err


def test_overrides_go_on_last_over_a_variants_own_controller_keys() -> None:
    """``bench sta_noise --set controller.k3=...`` on a variant: the override wins on both
    sides, the rest of the variant's law stays."""
    spec = spec_of("motor-lag-4x", 0, 1.0)  # a scenario with a separate vehicle config
    task = Task("sta-designed", "motor-lag-4x", 0, 1.0)
    plain, _ = configs(task, spec)
    ov = {"controller.k3": [1.0, 2.0, 3.0], "sensors.encoder_counts_per_rev": 4096}
    cfg, vehicle = configs(task, spec, ov)
    assert cfg.controller.k3 == (1.0, 2.0, 3.0) != plain.controller.k3
    assert cfg.controller.k4 == plain.controller.k4 and cfg.controller.discretization == "proper"
    assert cfg.sensors.encoder_counts_per_rev == vehicle.sensors.encoder_counts_per_rev == 4096
    assert vehicle.actuators.time_constant_s == 4 * cfg.actuators.time_constant_s


def _blas_threads(_task: object) -> list[int]:
    from threadpoolctl import threadpool_info

    return [p["num_threads"] for p in threadpool_info() if p.get("user_api") == "blas"]


def test_local_pool_workers_run_one_blas_thread() -> None:
    """A worker per core already: BLAS threads would only spin on the other workers' cores
    (qst_mav.blas), as Dask's workers are set up too."""
    got = [r for _, r in engines.local(_blas_threads, [0, 1], workers=2)]
    assert len(got) == 2 and all(r and set(r) == {1} for r in got), got
