"""Shipped configurations by name (issue 16): the resolver, ``qst-mav config list|copy``, the
harnesses' relative paths. A wheel installed outside the checkout: tests/test_wheel.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from qst_mav import cliargs, config
from qst_mav.cli import main
from qst_mav.cliargs import UsageError
from qst_mav.config import ConfigError
from qst_mav.configfile import shipped_config

REPO = Path(__file__).resolve().parent.parent


def test_a_bare_name_is_the_shipped_file_and_a_path_is_a_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    p = config.resolve_path("quanser_3dof")
    assert p.is_file() and p.name == "quanser_3dof.toml"
    assert p.read_bytes() == (REPO / "configs" / "quanser_3dof.toml").read_bytes()
    assert config.load("quanser_3dof").source == str(p)
    assert shipped_config("free_body") == config.resolve_path("free_body")
    # a path is never looked up among the shipped files
    for text in ("quanser_3dof.toml", "./quanser_3dof", "sub/quanser_3dof"):
        assert config.resolve_path(text) == Path(text)
        with pytest.raises(ConfigError, match="cannot read"):
            config.load(text)
    (tmp_path / "quanser_3dof.toml").write_text("[plant]\n")  # the local file wins as a path
    with pytest.raises(ConfigError, match=r"quanser_3dof\.toml"):
        config.load("quanser_3dof.toml")


def test_an_unknown_name_lists_the_shipped_ones():
    with pytest.raises(ConfigError) as e:
        config.resolve_path("quanser_3dfo")
    assert "quanser_3dof_tuned" in str(e.value) and "free_body" in str(e.value)
    with pytest.raises(UsageError, match="--config: 'nope' is not a shipped"):
        cliargs.config_file("nope")


def test_config_list_names_every_shipped_file_with_its_header(capsys):
    assert main(["config", "list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = sorted(p.stem for p in (REPO / "configs").glob("*.toml"))
    assert [ln.split()[0] for ln in lines] == names
    row = next(ln for ln in lines if ln.startswith("paper "))
    assert row.split(None, 1)[1] == "The paper's Tables I and II exactly as printed."


def test_config_copy_copies_and_refuses_to_overwrite(tmp_path, capsys):
    dest = tmp_path / "mine.toml"
    assert main(["config", "copy", "quanser_3dof", str(dest)]) == 0
    assert dest.read_bytes() == config.resolve_path("quanser_3dof").read_bytes()
    dest.write_text("# my edits\n")
    assert main(["config", "copy", "paper", str(dest)]) == 2
    assert "exists; not overwritten" in capsys.readouterr().err
    assert dest.read_text() == "# my edits\n"
    assert main(["config", "copy", "paper", str(tmp_path)]) == 0  # a folder: NAME.toml in it
    assert (tmp_path / "paper.toml").is_file()
    assert main(["config", "copy", "nope", str(tmp_path / "x.toml")]) == 2
    assert main(["config", "copy", "paper", str(tmp_path / "no" / "x.toml")]) == 2
    assert not (tmp_path / "x.toml").exists()


def test_config_show_takes_a_name(capsys):
    assert main(["config", "show", "free_body", "--json"]) == 0
    assert '"plant"' in capsys.readouterr().out


def test_absolute_paths_rewrites_only_relative_path_options(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = ["--config", "mine.toml", "--log=out/t.csv", "--seed", "3", "--signing-key", "/k"]
    assert cliargs.absolute_paths(args) == [
        "--config",
        str(tmp_path / "mine.toml"),
        f"--log={tmp_path / 'out' / 't.csv'}",
        "--seed",
        "3",
        "--signing-key",
        "/k",
    ]
    assert cliargs.absolute_paths(["--config", "quanser_3dof"]) == ["--config", "quanser_3dof"]


def test_sitl_process_reads_the_callers_relative_config(tmp_path, monkeypatch):
    from qst_mav.sitl.process import SitlProcess

    (tmp_path / "mine.toml").write_bytes(config.resolve_path("free_body").read_bytes())
    monkeypatch.chdir(tmp_path)
    with SitlProcess(["--config", "mine.toml", "--duration", "0.2", "--log", "gt.csv"]) as s:
        assert s.wait(20.0) == 0
    assert (tmp_path / "gt.csv").stat().st_size > 0
