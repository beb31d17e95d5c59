"""Hostile command-line input to every ``qst-mav`` subcommand (issue 15, "CLI and files").

Each bad value must end the command before it opens a link or starts a flight, with exit
status 2 and one line on stderr that names the option and the problem; never a traceback.
Everything runs in process through ``qst_mav.cli.main``, with a timeout: a check that happened
only after the flight (or a link waiting for a vehicle) would show up as a hang.
"""

from __future__ import annotations

import re
import socket
from pathlib import Path

import pytest

from qst_mav import cliargs
from qst_mav.cli import main

REPO = Path(__file__).resolve().parent.parent
CONFIG = str(REPO / "configs" / "quanser_3dof.toml")


@pytest.fixture
def files(tmp_path: Path) -> dict[str, str]:
    """Hostile paths: a non-UTF-8 config, a folder, an empty file, a path under a file."""
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes(b"[plant]\n# caf\xe9\n")
    empty = tmp_path / "empty.key"
    empty.write_bytes(b"  \n")
    plain = tmp_path / "plain.txt"
    plain.write_text("x\n")
    folder = tmp_path / "folder"
    folder.mkdir()
    bad_link = tmp_path / "bad_link.toml"
    text = Path(CONFIG).read_text(encoding="utf-8")
    assert '\nconnect = "' in text
    bad_link.write_text(
        re.sub(r'\nconnect = "[^"]*"', '\nconnect = "udpout:127.0.0.1:99999"', text)
    )
    return {
        "BAD_LINK": str(bad_link),
        "LATIN1": str(latin1),
        "EMPTY": str(empty),
        "FOLDER": str(folder),
        "MISSING": str(tmp_path / "missing.toml"),
        "UNDER_FILE": str(plain / "x.json"),  # its folder is a file: unwritable, even as root
        "NO_FOLDER": str(tmp_path / "no" / "such" / "x.json"),
        "DIR_UNDER_FILE": str(plain / "logs"),
    }


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def fill(argv: list[str], files: dict[str, str]) -> list[str]:
    return [files.get(a, a) for a in argv]


# (argv, words the one-line error must contain); file placeholders are filled from `files`
CASES: list[tuple[list[str], tuple[str, ...]]] = [
    # a config that is not UTF-8, for every subcommand reading one
    (["config", "show", "LATIN1"], ("not UTF-8", "offset 13")),
    (["gains", "LATIN1"], ("not UTF-8", "offset 13")),
    (["run", "--config", "LATIN1"], ("not UTF-8", "offset 13")),
    (["sitl", "--config", "LATIN1"], ("not UTF-8", "offset 13")),
    (["bridge", "--rig", "sim", "--serial", "/dev/null", "--baud", "115200", "--config", "LATIN1"],
     ("not UTF-8",)),
    (["experiment", "stabilize", "--config", "LATIN1", "--out", "FOLDER"], ("not UTF-8",)),
    (["demo", "--config", "LATIN1"], ("not UTF-8",)),
    (["bench", "latency", "--config", "LATIN1"], ("not UTF-8",)),
    # connection strings: port out of range, not a number, a host that does not resolve
    (["run", "--config", CONFIG, "--connect", "udpout:127.0.0.1:99999"],
     ("--connect udpout:127.0.0.1:99999", "out of range 1..65535")),
    (["run", "--config", CONFIG, "--connect", "udpout:127.0.0.1:0"], ("port 0", "1..65535")),
    (["run", "--config", CONFIG, "--connect", "udpin:127.0.0.1:70000"], ("0..65535",)),
    (["run", "--config", CONFIG, "--connect", "tcp:127.0.0.1:-1"], ("port -1",)),
    (["run", "--config", CONFIG, "--connect", "udpout:127.0.0.1:abc"], ("'abc' is not a number",)),
    (["run", "--config", CONFIG, "--connect", "udpout:nohost.invalid:14550"],
     ("cannot resolve host 'nohost.invalid'",)),
    (["run", "--config", CONFIG, "--connect", "/dev/ttyUSB0,fast"], ("baud rate 'fast'",)),
    (["run", "--config", CONFIG, "--connect", ""], ("--connect: empty connection string",)),
    (["run", "--config", "BAD_LINK"], ("link.connect udpout:127.0.0.1:99999", "out of range")),
    (["monitor", "", "--once"], ("CONN: empty connection string",)),
    (["run", "--config", CONFIG, "--backend", "mavsdk", "--connect", "udpin://0.0.0.0:99999"],
     ("udpin://0.0.0.0:99999", "out of range")),
    (["monitor", "udpout:127.0.0.1:99999", "--once"], ("CONN udpout:127.0.0.1:99999", "range")),
    (["monitor", "udpin:127.0.0.1:65536", "--once"], ("out of range 0..65535",)),
    (["monitor", "tcp:127.0.0.1:99999", "--once"], ("out of range 1..65535",)),
    (["sitl", "--config", CONFIG, "--out", "127.0.0.1:99999"], ("--out 127.0.0.1:99999",)),
    (["sitl", "--config", CONFIG, "--out", "127.0.0.1:0"], ("port 0", "1..65535")),
    (["sitl", "--config", CONFIG, "--listen", "127.0.0.1:99999"], ("--listen", "0..65535")),
    # output paths, checked before anything flies
    (["run", "--config", CONFIG, "--connect", "UDPOUT", "--summary", "UNDER_FILE"],
     ("--summary", "is not a directory")),
    (["run", "--config", CONFIG, "--connect", "UDPOUT", "--summary", "NO_FOLDER"],
     ("--summary", "does not exist")),
    (["run", "--config", CONFIG, "--connect", "UDPOUT", "--summary", "FOLDER"],
     ("--summary", "is a directory")),
    (["run", "--config", CONFIG, "--connect", "UDPOUT", "--log", "DIR_UNDER_FILE"],
     ("--log", "cannot create the directory")),
    (["sitl", "--config", CONFIG, "--listen", "127.0.0.1:0", "--log", "UNDER_FILE"],
     ("--log", "Not a directory")),
    (["bridge", "--rig", "sim", "--serial", "/dev/null", "--baud", "115200", "--log", "UNDER_FILE"],
     ("--log", "is not a directory")),
    (["monitor", "udpin:127.0.0.1:0", "--once", "--record", "FOLDER"], ("cannot record",)),
    (["plot", "MISSING", "--out", "UNDER_FILE"], ("--out", "is not a directory")),
    (["experiment", "stabilize", "--out", "DIR_UNDER_FILE"], ("--out", "cannot create")),
    (["demo", "--out-dir", "DIR_UNDER_FILE"], ("--out-dir", "cannot create")),
    (["bench", "plant", "--log", "UNDER_FILE"], ("--log", "is not a directory")),
    # input files
    (["run", "--config", CONFIG, "--connect", "UDPOUT", "--signing-key", "MISSING"],
     ("--signing-key", "cannot read")),
    (["run", "--config", CONFIG, "--connect", "UDPOUT", "--signing-key", "EMPTY"],
     ("--signing-key", "empty")),
    (["run", "--config", CONFIG, "--connect", "UDPOUT", "--reference", "file:LATIN1_REF"],
     ("--reference", "not UTF-8")),
    (["run", "--config", CONFIG, "--connect", "UDPOUT", "--reference", "step:nan,0,0"],
     ("--reference", "not a finite number")),
    (["experiment", "stabilize", "--config", "FOLDER"], ("--config", "is a directory")),
    (["experiment", "stabilize", "--config", "MISSING"], ("--config", "no such file")),
    # numbers
    (["run", "--config", CONFIG, "--connect", "UDPOUT", "--duration", "nan"], ("--duration",)),
    (["sitl", "--config", CONFIG, "--seed", "-1"], ("--seed must be >= 0",)),
    (["bridge", "--rig", "sim", "--serial", "/dev/null", "--baud", "115200", "--seed", "-1"],
     ("--seed",)),
    (["experiment", "stabilize", "--seed", "-1"], ("--seed",)),
    (["demo", "--seed", "-1"], ("--seed",)),
    (["experiment", "stabilize", "--duration", "1e308"], ("--duration must be at most 3600",)),
    (["experiment", "robust", "--duration", "3601"], ("--duration must be at most 3600",)),
    (["demo", "--duration", "1e308"], ("--duration must be at most 3600",)),
    (["demo", "--tolerance-deg", "nan"], ("--tolerance-deg must be positive",)),
    (["demo", "--tolerance-deg", "-1"], ("--tolerance-deg",)),
    (["bench", "estimator", "--seed", "-1"], ("--seed must be >= 0",)),
    (["bench", "monitor", "--rates", "1000,x"], ("--rates", "comma-separated numbers")),
    (["bench", "monitor", "--rates", "0"], ("--rates", "must be > 0")),
    (["bench", "discretizations", "--set", "controller.k1"], ("--set", "SECTION.KEY=JSON")),
    (["bench", "discretizations", "--config", "LATIN1"], ("not UTF-8",)),
]  # fmt: skip


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("argv", "words"),
    CASES,
    ids=[" ".join("CFG" if a == CONFIG else a for a in c[0]) for c in CASES],
)
def test_hostile_argument_is_one_line_and_exit_2(
    argv: list[str],
    words: tuple[str, ...],
    files: dict[str, str],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)  # default output folders (results/, demo-output/) land here
    ref = tmp_path / "ref.csv"
    ref.write_bytes(b"t_s,roll_deg,pitch_deg,yaw_deg\n0,caf\xe9,0,0\n")
    files = {**files, "UDPOUT": f"udpout:127.0.0.1:{free_udp_port()}"}
    args = [a.replace("LATIN1_REF", str(ref)) for a in fill(argv, files)]
    capsys.readouterr()
    rc = main(args)
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"qst-mav {argv[0]}"), err
    for w in words:
        assert w in lines[0], err
    assert "Traceback" not in err + out


@pytest.mark.timeout(20)
def test_summary_path_is_checked_before_the_link_opens(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 15: an unwritable --summary was reported only after the flight. With nobody on
    the other end the daemon would wait 10 s for a HEARTBEAT; the check answers at once and
    leaves nothing behind."""
    plain = tmp_path / "plain.txt"
    plain.write_text("x\n")
    log_dir = tmp_path / "logs"
    argv = ["run", "--config", CONFIG, "--connect", f"udpout:127.0.0.1:{free_udp_port()}"]
    rc = main([*argv, "--log", str(log_dir), "--summary", str(plain / "s.json")])
    assert rc == 2
    assert "--summary" in capsys.readouterr().err
    assert not (log_dir / "traffic.tlog").exists()  # no link was opened


@pytest.mark.parametrize(
    ("text", "bind", "expect"),
    [
        ("127.0.0.1:14550", False, ("127.0.0.1", 14550)),
        ("127.0.0.1:1", False, ("127.0.0.1", 1)),
        ("127.0.0.1:65535", False, ("127.0.0.1", 65535)),
        ("127.0.0.1:0", True, ("127.0.0.1", 0)),
        ("localhost:14550", False, ("localhost", 14550)),
        (":14540", True, ("", 14540)),
    ],
)
def test_parse_hostport_accepts(text: str, bind: bool, expect: tuple[str, int]) -> None:
    assert cliargs.parse_hostport(text, bind=bind) == expect


@pytest.mark.parametrize(
    ("text", "bind", "needle"),
    [
        ("127.0.0.1:0", False, "out of range 1..65535"),
        ("127.0.0.1:65536", True, "out of range 0..65535"),
        ("127.0.0.1:-1", True, "out of range"),
        ("127.0.0.1:", False, "is not a number"),
        ("127.0.0.1", False, "is not HOST:PORT"),
        (":14550", False, "is not HOST:PORT"),
        ("127.0.0.1:1e3", False, "is not a number"),
    ],
)
def test_parse_hostport_rejects(text: str, bind: bool, needle: str) -> None:
    with pytest.raises(cliargs.UsageError, match=needle):
        cliargs.parse_hostport(text, bind=bind, what="--out")


@pytest.mark.parametrize(
    "conn",
    [
        "udpin:127.0.0.1:0",
        "udpin:0.0.0.0:14550",
        "udpout:127.0.0.1:14550",
        "tcp:localhost:5760",
        "udp://:14540",
        "udpin://0.0.0.0:14540",
        "serial:///dev/ttyUSB0:921600",
        "/dev/ttyACM0",
        "/dev/ttyACM0,57600",
    ],
)
def test_check_connection_leaves_good_strings_alone(conn: str) -> None:
    cliargs.check_connection(conn)


def test_output_dir_is_created_and_output_file_is_not(tmp_path: Path) -> None:
    d = tmp_path / "a" / "b"
    assert cliargs.output_dir(d, "--log") == d and d.is_dir()
    f = tmp_path / "c" / "s.json"
    with pytest.raises(cliargs.UsageError, match="does not exist"):
        cliargs.output_file(f, "--summary")
    assert not f.parent.exists()
    assert cliargs.output_file(d / "s.json", "--summary") == d / "s.json"
    assert not (d / "s.json").exists()  # checked, not written


@pytest.mark.parametrize("value", ["1e308,1e308,1e308", "1e13,0,0", "0,0,2e12"])
@pytest.mark.parametrize("option", ["--s0", "--x2", "--h-max"])
def test_gains_rejects_values_that_overflow_the_bound(
    option: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """``qst-mav gains --s0 1e308,...`` ended in an OverflowError traceback (eq 29 squared)."""
    with pytest.raises(SystemExit) as exc:
        main(["gains", CONFIG, f"{option}={value}"])  # "=": a leading "-" is not an option
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert f"error: argument {option}:" in err.strip().splitlines()[-1]
    assert "Traceback" not in err


@pytest.mark.parametrize("bench", ["quat", "controller"])
@pytest.mark.parametrize("number", ["0", "10000000000", "999999999999999999999"])
def test_bench_number_out_of_range_is_refused_before_timing(bench: str, number: str) -> None:
    """``--number 999999999999999999999`` was an OverflowError traceback inside timeit."""
    with pytest.raises(SystemExit) as exc:
        main(["bench", bench, "--number", number])
    assert str(exc.value) == f"qst-mav bench {bench}: --number must be 1..1e9, got {number}"
