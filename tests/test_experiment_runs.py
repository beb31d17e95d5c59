"""``qst-mav experiment``: each experiment's in-process path end to end, and the CLI's errors.

Durations are shortened where the behaviour checked does not need the full run; the
robustness run is flown at its full 60 s (about 5 s here) because its pulses are at 15, 30 and
45 s.
"""

import json
import math
import tomllib

import numpy as np
import pytest

from qst_mav import config, configfile, quat
from qst_mav.cli import main
from qst_mav.experiments import metrics, runner
from qst_mav.experiments.trace import read_csv

COMMON_KEYS = {
    "converged",
    "settling_time_s",
    "final_error_deg",
    "rmse_deg",
    "max_error_deg_after_settle",
    "max_abs_torque_nm",
    "torque_total_variation_nm",
    "saturation_fraction",
}
HEAD_KEYS = {"experiment", "config", "discretization", "duration_s"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
QUANSER = configfile.shipped_config("quanser_3dof_designed")  # the rig experiments' default
TUNED = configfile.shipped_config("quanser_3dof_tuned")


def fly(name, tmp_path, **kw):
    opts = runner.Options(name, out_dir=tmp_path / name, transport="inprocess", **kw)
    return runner.run_experiment(opts)


def check_pngs(out, names):
    for n in names:
        data = (out / n).read_bytes()
        assert data[:8] == PNG_MAGIC, n
        assert len(data) < 400_000, f"{n} is {len(data)} bytes: figures must stay small"


def test_stabilize_in_process(tmp_path):
    o = fly("stabilize", tmp_path, duration_s=6.0)
    out = o.out_dir
    m = json.loads((out / "metrics.json").read_text())
    assert set(m) == HEAD_KEYS | COMMON_KEYS
    assert m["experiment"] == "stabilize" and m["discretization"] == "proper"
    assert m["config"] == str(QUANSER) and m["duration_s"] == 6.0
    check_pngs(out, ["quaternion.png", "euler.png", "torques.png", "sliding.png", "error.png"])

    tr = read_csv(out / "trace.csv")
    cfg = config.load(QUANSER)
    q0 = quat.normalize(cfg.experiment.initial_attitude)  # the paper's (0.96, 0.2, 0.2, -0.1)
    np.testing.assert_allclose(tr.q[0], q0, atol=1e-15)
    assert tr.t_s[0] == 0.0
    assert np.allclose(np.diff(tr.t_s), 1.0 / cfg.link.attitude_rate_hz, atol=1e-12)
    # The rig's limits hold: torques within the authority, voltages within +/-24 V.
    lim = np.array(cfg.torque_limits_nm())
    assert np.all(np.abs(tr.tau_nm) <= lim + 1e-9)
    assert np.all(np.abs(tr.voltages_v) <= cfg.actuators.voltage_limit_v + 1e-9)
    # No pulses outside the robustness experiment, and the derived config says so.
    assert np.all(tr.d_nm == 0.0)
    derived = tomllib.loads((out / "config.toml").read_text())
    assert derived["disturbance"]["pulses"] == []
    assert derived["controller"]["discretization"] == "proper"
    # It is stabilizing: after 6 s the error is a small fraction of the initial 34.7 deg.
    err = metrics.error_deg(tr)
    assert err[0] == pytest.approx(34.7, abs=0.1)
    assert m["final_error_deg"] < 0.1 * err[0]
    assert m["max_abs_torque_nm"] == pytest.approx(np.max(np.abs(tr.tau_nm), axis=0).tolist())


def test_track_in_process_flies_the_configured_sinusoids(tmp_path):
    o = fly("track", tmp_path, duration_s=8.0)
    m = o.metrics
    assert set(m) == HEAD_KEYS | COMMON_KEYS and m["experiment"] == "track"
    tr = read_csv(o.out_dir / "trace.csv")
    e = config.load(QUANSER).experiment
    # The reference is A_i sin(2 pi f_i t) on roll, pitch, yaw (ZYX), from the config.
    for k in range(0, len(tr), 97):
        t = tr.t_s[k]
        ang = [
            a * math.sin(2 * math.pi * f * t)
            for a, f in zip(e.track_amplitude_rad, e.track_frequency_hz, strict=True)
        ]
        q_d = quat.from_euler(*ang)
        assert quat.angle_between(tuple(tr.q_d[k]), q_d) < 1e-6
    # RMSE is taken after settling when the run settled, over the run otherwise.
    err = metrics.error_deg(tr)
    ts = m["settling_time_s"]
    sel = tr.t_s >= ts if ts is not None else np.ones(len(tr), dtype=bool)
    assert m["rmse_deg"] == pytest.approx(math.sqrt(np.mean(err[sel] ** 2)), rel=1e-9)


@pytest.mark.slow
def test_robust_in_process_full_length(tmp_path):
    o = fly("robust", tmp_path)
    m = o.metrics
    assert set(m) == HEAD_KEYS | COMMON_KEYS | {"disturbances"}
    assert m["duration_s"] == 60.0
    cfg = config.load(QUANSER)
    pulses = cfg.disturbance.pulses
    assert [(d["t_s"], d["axis"]) for d in m["disturbances"]] == [(p.t_s, p.axis) for p in pulses]
    tr = read_csv(o.out_dir / "trace.csv")
    err = metrics.error_deg(tr)
    axes = {"roll": (0,), "pitch": (1,), "roll+pitch": (0, 1)}
    for p, d in zip(pulses, m["disturbances"], strict=True):
        on = (tr.t_s >= p.t_s) & (tr.t_s < p.t_s + p.duration_s)
        # The plant felt exactly the configured pulse (row k holds the step ending at t_k).
        for ax in range(3):
            want = p.magnitude_nm if ax in axes[p.axis] else 0.0
            inner = on & (tr.t_s > p.t_s)
            assert np.allclose(tr.d_nm[inner, ax], want)
        window = (tr.t_s >= p.t_s) & (tr.t_s < p.t_s + 15.0)
        assert d["peak_error_deg"] == pytest.approx(err[window].max())
        assert d["recovery_time_s"] == metrics.recovery_time(
            tr.t_s[window], err[window], p.t_s, cfg.experiment.recovery_band_deg
        )
    # Settling is judged before the first pulse only.
    if m["settling_time_s"] is not None:
        assert m["settling_time_s"] < pulses[0].t_s


def test_singularity_in_process_runs_both_controllers(tmp_path):
    o = fly("singularity", tmp_path, duration_s=6.0)
    m = json.loads((o.out_dir / "metrics.json").read_text())
    assert set(m) == HEAD_KEYS | COMMON_KEYS | {"quaternion", "euler"}
    assert set(m["quaternion"]) == COMMON_KEYS
    assert set(m["euler"]) == COMMON_KEYS | {"failed", "failure"}
    assert isinstance(m["euler"]["failed"], bool) and isinstance(m["euler"]["failure"], str)
    assert m["config"] == str(configfile.shipped_config("free_body"))
    check_pngs(o.out_dir, ["singularity.png", "euler_euler.png", "quaternion_euler.png"])
    for ctl in ("quaternion", "euler"):
        tr = read_csv(o.out_dir / f"trace_{ctl}.csv")
        # Both start at theta = phi = 90 deg, psi = 180 deg: at gimbal lock.
        _, p, _ = quat.to_euler(tuple(tr.q[0]))
        assert abs(p) == pytest.approx(math.pi / 2, abs=1e-6)
        assert metrics.error_deg(tr)[0] == pytest.approx(120.0, abs=1e-6)
    # The quaternion law is heading home from a 120 deg error.
    assert m["quaternion"]["final_error_deg"] < 0.5 * 120.0


def test_compare_draws_both_discretizations(tmp_path, capsys):
    out = tmp_path / "cmp"
    rc = main(
        ["experiment", "stabilize", "--transport", "inprocess", "--duration", "1.5",
         "--config", str(TUNED), "--compare", "--out", str(out), "-q"]
    )  # fmt: skip
    assert rc in (0, 1)  # 1.5 s is too short to meet the threshold: the verdict is printed
    text = capsys.readouterr().out
    assert ("PASS" in text) != ("FAIL" in text)
    assert (rc == 0) == ("PASS" in text)
    check_pngs(out, ["chattering.png"])
    other = json.loads((out / "compare-explicit" / "metrics.json").read_text())
    assert other["discretization"] == "explicit"
    assert json.loads((out / "metrics.json").read_text())["discretization"] == "implicit"
    run = json.loads((out / "run.json").read_text())
    assert run["options"]["transport"] == "inprocess" and run["options"]["compare"] is True


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["stabilize", "--compare"], "--compare flies the explicit discretization"),
        (["stabilize", "--discretization", "explicit"], "the quaternion law with the explicit"),
        (
            ["stabilize", "--config", str(TUNED), "--discretization", "proper", "--compare",
             "--set", "controller.k3=[1,1,1]"],
            "--compare flies the explicit discretization",
        ),
        (
            ["singularity", "--config", str(QUANSER)],
            'the euler law with the proper discretization, and quanser_3dof_designed.toml',
        ),
    ],
)  # fmt: skip
def test_a_run_its_config_cannot_fly_is_refused_before_anything_flies(
    tmp_path, capsys, argv, message
):
    """Every run's configuration (each discretization flown, each law, with --set) is loaded
    before the first flies: the default config's k3, k4 and decoupled sliding need the proper
    step, the Euler law takes none of them; one line, nothing flown."""
    out = tmp_path / "cmp"
    rc = main(["experiment", *argv, "--transport", "inprocess", "--out", str(out), "-q"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0, err
    assert message in err, err
    assert not (out / "metrics.json").exists() and not list(tmp_path.rglob("trace*.csv"))
    # the same --set the other way round lets the compare fly: checked with the overrides
    ok = ["stabilize", "--compare", "--duration", "0.2", "--set", "controller.k3=[0,0,0]",
          "--set", "controller.k4=[0,0,0]", "--set", "controller.perturbation_filter_s=0",
          "--set", "controller.decoupled=false"]  # fmt: skip
    assert main(["experiment", *ok, "--transport", "inprocess", "--out", str(out), "-q"]) in (0, 1)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["stabilize", "--config", "no/such.toml"], "no/such.toml: no such file"),
        (["stabilize", "--duration", "-1"], "--duration must be positive"),
        (["stabilize", "--duration", "nan"], "--duration must be positive"),
        (
            ["robust", "--config", str(configfile.shipped_config("free_body"))],
            "needs [disturbance] pulses",
        ),
    ],
)
def test_cli_bad_input_is_a_clear_error(tmp_path, capsys, argv, message):
    rc = main(["experiment", *argv, "--transport", "inprocess", "--out", str(tmp_path), "-q"])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and "Traceback" not in err


def test_cli_bad_config_names_the_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(QUANSER.read_text().replace("[experiment]", "[experiment]\nbogus = 1"))
    rc = main(["experiment", "stabilize", "--config", str(bad), "--transport", "inprocess",
               "--out", str(tmp_path / "o"), "-q"])  # fmt: skip
    assert rc == 2
    assert "bogus" in capsys.readouterr().err


def test_unknown_transport_or_experiment_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "stabilize", "--transport", "carrier-pigeon"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        main(["experiment", "hover"])
    assert "invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["quanser_3dof", "free_body", "paper"])
def test_derived_config_round_trips_the_users_file(tmp_path, name):
    src = configfile.shipped_config(name)
    raw = configfile.read_raw(src)
    assert tomllib.loads(configfile.dumps(raw)) == raw
    cfg = configfile.derive(
        src,
        {"controller.discretization": "explicit", "disturbance.pulses": []},
        tmp_path / "c.toml",
    )
    assert cfg.controller.discretization == "explicit" and cfg.disturbance.pulses == ()
    orig = config.load(src)
    assert cfg.plant == orig.plant and cfg.actuators == orig.actuators


def test_set_changes_one_setting_and_records_it(tmp_path):
    assert runner.parse_override("controller.error=paper") == ("controller.error", "paper")
    assert runner.parse_override("controller.k1 = [1, 2.5, 3]") == ("controller.k1", [1, 2.5, 3])
    assert runner.parse_override('a.b="x=y"') == ("a.b", "x=y")
    assert runner.parse_override("sensors.gyro=true") == ("sensors.gyro", True)
    for bad in ("nodot=1", "controller.error", ".x=1"):
        with pytest.raises(ValueError, match=r"SECTION\.KEY=VALUE"):
            runner.parse_override(bad)
    out = tmp_path / "set"
    rc = main(["experiment", "stabilize", "--transport", "inprocess", "--duration", "0.5",
               "--set", "controller.k1=[5.0, 5.0, 5.0]", "--out", str(out), "-q"])  # fmt: skip
    assert rc in (0, 1)
    assert tomllib.loads((out / "config.toml").read_text())["controller"]["k1"] == [5.0, 5.0, 5.0]
    assert config.load(out / "config.toml").controller.k1 == (5.0, 5.0, 5.0)
