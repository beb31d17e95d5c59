"""``qst-mav bridge`` on the command line: bad input is a clear message and an exit status, never
a traceback; a short sim run ends by itself with its stats."""

import hashlib
import json
import os
import subprocess
import sys

import pytest
from support import CONFIGS
from support import REPO as REPO_ROOT

from qst_mav.cli import main
from qst_mav.cliargs import signing as load_signing_key


@pytest.fixture
def pty_path():
    master, slave = os.openpty()
    yield os.ttyname(slave)
    os.close(master)
    os.close(slave)


def _bridge(capsys, *args):
    rc = main(["bridge", *args])
    return rc, capsys.readouterr()


@pytest.mark.parametrize(
    "args, rc, text",
    [
        (["--serial", "/dev/nonexistent-tty", "--baud", "115200"], 1, "cannot open serial device"),
        (["--serial", "PTY", "--baud", "100"], 2, "--baud must be at least 1200"),
        (["--serial", "PTY", "--baud", "115200", "--duration", "-1"], 2, "--duration"),
        (["--serial", "PTY", "--baud", "115200", "--initial-attitude", "1,2"], 2, "4 finite"),
        (["--serial", "PTY", "--baud", "115200", "--config", "nope.toml"], 2, "cannot read"),
        (
            ["--serial", "PTY", "--baud", "115200", "--config", str(CONFIGS / "free_body.toml")],
            2,
            "actuators.kind = 'quanser'",
        ),
        (["--serial", "PTY", "--baud", "38400"], 2, "cannot carry even the fixed traffic"),
    ],
)
@pytest.mark.timeout(20)
def test_bad_input_is_a_message_and_an_exit_status(capsys, pty_path, args, rc, text):
    args = [pty_path if a == "PTY" else a for a in args]
    got, out = _bridge(capsys, "--rig", "sim", *args)
    assert got == rc, out
    assert text in out.err and "Traceback" not in out.err


@pytest.mark.timeout(20)
def test_sim_only_options_are_refused_for_the_real_rig(capsys, pty_path):
    got, out = _bridge(
        capsys, "--rig", "quanser", "--serial", pty_path, "--baud", "115200", "--log", "x.csv"
    )
    assert got == 2 and "for --rig sim" in out.err


def test_signing_key_is_the_documented_derivation(tmp_path):
    # docs/ARCHITECTURE.md, Signing: SHA-256 of the stripped contents, as the daemon derives it.
    from qst_mav.signing import load_key as daemon_key

    p = tmp_path / "key.txt"
    p.write_text("  correct horse battery staple\n")
    signing = load_signing_key(str(p), "bridge")
    assert signing.secret_key == hashlib.sha256(b"correct horse battery staple").digest()
    assert signing.secret_key == daemon_key(p)
    assert signing.state_path == tmp_path / "key.txt.bridge-streams.json"


@pytest.mark.timeout(30)
def test_a_short_sim_run_ends_by_itself_with_its_stats(pty_path):
    p = subprocess.run(
        [
            *(sys.executable, "-m", "qst_mav", "bridge", "--rig", "sim", "--serial", pty_path),
            *("--baud", "921600", "--duration", "0.5"),
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0] == f"listening on {pty_path} at 921600 baud"
    stats = json.loads(lines[-1].removeprefix("bridge stats "))
    # Nobody listens on the line, but the rig was read and the samples went out.
    assert stats["attitude_sent"] == pytest.approx(0.5 * 250, abs=10)
    assert stats["commands_applied"] == 0 and stats["read_to_apply_ms_p50"] is None
    assert any("bridge stopping (end of --duration)" in ln for ln in lines)
