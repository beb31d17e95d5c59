import math
import subprocess
import sys
import tomllib

import pytest
from support import CONFIGS as CONFIG_DIR

from qst_mav import config
from qst_mav.cli import main

CONFIGS = sorted(CONFIG_DIR.glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    cfg = config.load(path)
    assert cfg.source == str(path)
    assert all(t > 0 for t in cfg.torque_limits_nm())


def test_quanser_constants_and_units():
    cfg = config.load(str(CONFIG_DIR / "quanser_3dof.toml"))
    assert cfg.plant.hard_stop_pitch_rad == pytest.approx(math.radians(37.5))
    assert cfg.actuators.kf_n_per_v == 0.1188
    lim = cfg.torque_limits_nm()
    assert lim[0] == pytest.approx(1.1225, abs=1e-3) and lim[2] == pytest.approx(0.3456)
    assert cfg.controller.lambda_ == (2.0, 2.0, 1.5)
    assert cfg.sensors.gyro is False and cfg.sensors.encoder_counts_per_rev == 8192
    assert cfg.stale_timeout_s() == pytest.approx(0.016)
    assert cfg.estimator_attitude_noise_rad() == pytest.approx(2 * math.pi / 8192 / math.sqrt(12))
    assert math.isclose(sum(x * x for x in cfg.experiment.initial_attitude), 1.0)


def test_paper_config_is_tables_as_printed():
    cfg = config.load(str(CONFIG_DIR / "paper.toml"))
    assert cfg.actuators.thrust_factor == 2.98e-6 and cfg.actuators.drag_factor == 1.14e-7
    assert cfg.plant.inertia_kg_m2 == (0.0552, 0.0552, 0.1104)
    assert cfg.controller.k1 == (200.0, 200.0, 150.0)
    assert cfg.controller.k2 == (40.0, 50.0, 20.0)


def _write(tmp_path, mutate):
    data = tomllib.loads((CONFIG_DIR / "quanser_3dof.toml").read_text())
    mutate(data)
    p = tmp_path / "bad.toml"
    lines = []

    def emit(prefix, table):
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml(v)}")
        for k, v in table.items():
            if isinstance(v, dict):
                emit(f"{prefix}.{k}" if prefix else k, v)

    emit("", data)
    p.write_text("\n".join(lines) + "\n")
    return p


def _toml(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"
    return repr(v)


@pytest.mark.parametrize(
    "mutate,needle",
    [
        (lambda d: d["controller"].update(gains=1), "controller.gains"),
        (lambda d: d["plant"].update(inertia_kg_m2=[-0.05, 0.05, 0.1]), "plant.inertia_kg_m2"),
        (lambda d: d.pop("controller"), "controller"),
        (lambda d: d["controller"].pop("k1"), "controller.k1"),
        (lambda d: d["controller"].update(k1="fast"), "controller.k1"),
        (lambda d: d["controller"].update(error="additive"), "controller.error"),
        (lambda d: d["plant"].update(hard_stop_pitch_deg=120.0), "plant.hard_stop_pitch_deg"),
        (lambda d: d["sensors"].update(gyro=1), "sensors.gyro"),
        (lambda d: d["plant"].update(step_s=0.01), "plant.step_s"),
        (lambda d: d["disturbance"]["pulses"][0].update(axis="up"), "disturbance.pulses[0].axis"),
        (
            lambda d: d["experiment"].update(initial_attitude=[0, 0, 0, 0]),
            "experiment.initial_attitude",
        ),
        (lambda d: d["actuators"].update(bias_voltage_v=30.0), "actuators.bias_voltage_v"),
    ],
)
def test_bad_config_names_file_and_key(tmp_path, mutate, needle):
    p = _write(tmp_path, mutate)
    with pytest.raises(config.ConfigError) as exc:
        config.load(p)
    msg = str(exc.value)
    assert str(p) in msg and f"[{needle}]" in msg


def test_unreadable_and_invalid_toml(tmp_path):
    with pytest.raises(config.ConfigError, match="cannot read"):
        config.load(tmp_path / "missing.toml")
    p = tmp_path / "x.toml"
    p.write_text("[plant\n")
    with pytest.raises(config.ConfigError, match="not valid TOML"):
        config.load(p)


@pytest.mark.parametrize(
    ("data", "offset", "byte"),
    [
        (b"\xff\xfe[\x00p\x00", 0, "ff"),  # UTF-16 with a BOM
        (b"[plant]\n# caf\xe9\n", 13, "e9"),  # Latin-1 in a comment
        (bytes(range(200, 256)), 0, "c8"),  # binary
    ],
    ids=["utf16", "latin1", "binary"],
)
def test_non_utf8_config_names_the_file_and_the_byte_offset(tmp_path, data, offset, byte):
    p = tmp_path / "bad.toml"
    p.write_bytes(data)
    with pytest.raises(config.ConfigError) as exc:
        config.load(p)
    assert str(exc.value) == (
        f"{p}: not UTF-8 text (TOML must be): byte 0x{byte} at offset {offset}"
    )


def test_cli_config_show_and_bad_config_exit_code(tmp_path, capsys):
    assert main(["config", "show", str(CONFIG_DIR / "quanser_3dof.toml")]) == 0
    out = capsys.readouterr().out
    assert "hard_stop_pitch_rad" in out and "N m" in out
    p = _write(tmp_path, lambda d: d["plant"].update(inertia_kg_m2=[0.1, -1.0, 0.1]))
    assert main(["config", "show", str(p)]) == 2
    err = capsys.readouterr().err
    assert "plant.inertia_kg_m2" in err and str(p) in err


def test_console_script_version():
    out = subprocess.run(
        [sys.executable, "-m", "qst_mav", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.startswith("qst-mav ")
