"""``qst-mav monitor`` against the real SITL over UDP on 127.0.0.1.

- ``--once --json`` reports ATTITUDE_QUATERNION at the SITL's configured rate and no loss;
- through a lossy relay the loss shows up; corrupted frames and garbage datagrams are counted,
  not fatal;
- a .tlog recorded live plays back to the same attitude and counts;
- a truncated .tlog, an empty or garbage file and an unknown path are reported;
- the dashboard runs in a pseudo-terminal and its screen shows the attitude and the rates.
"""

from __future__ import annotations

import json
import math
import os
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pexpect
import pytest

from qst_mav import config, quat
from qst_mav.cli import main
from qst_mav.sitl.process import SitlProcess

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "configs" / "quanser_3dof.toml"
RATE_HZ = config.load(CONFIG).sensors.attitude_rate_hz
EULER0_DEG = (10.0, -5.0, 20.0)
ENCODER_DEG = 360.0 / 8192  # the rig's quantization of each angle


def run_monitor(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, Any, str]:
    """Run ``qst-mav monitor ARGV`` in process; (exit code, parsed JSON or None, stderr)."""
    capsys.readouterr()
    rc = main(["monitor", *argv])
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if out.strip() else None), err


def lost_packets(doc: dict[str, Any]) -> int:
    """Packets lost, from the JSON's loss percent and counts (one source: the vehicle)."""
    p = doc["link"]["loss_percent"]
    received = sum(m["count"] for m in doc["messages"].values())
    return round(p * received / (100.0 - p))


@pytest.fixture(scope="module")
def sitl() -> Iterator[SitlProcess]:
    """A disarmed SITL holding a fixed attitude."""
    args = ["--config", str(CONFIG), "--initial-euler-deg", ",".join(map(str, EULER0_DEG))]
    with SitlProcess(args, timeout_s=20.0) as proc:
        yield proc


class Relay:
    """A UDP relay monitor <-> vehicle that damages the vehicle's datagrams on the way back.

    ``drop``: probability of dropping each one; ``corrupt_every``: flip the CRC of every n-th;
    ``garbage_every``: after every n-th, send 24 random bytes (never 0xFD/0xFE, so they cannot
    start a frame and swallow the next one).
    """

    GARBAGE_LEN = 24

    def __init__(
        self,
        vehicle: tuple[str, int],
        rng: np.random.Generator,
        drop: float = 0.0,
        corrupt_every: int = 0,
        garbage_every: int = 0,
    ) -> None:
        self.vehicle = vehicle
        self.rng = rng
        self.drop, self.corrupt_every, self.garbage_every = drop, corrupt_every, garbage_every
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.client: tuple[str, int] | None = None
        self.from_vehicle = self.dropped = self.corrupted = self.garbage_bytes = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def conn(self) -> str:
        return f"udpout:127.0.0.1:{self.front.getsockname()[1]}"

    def __enter__(self) -> Relay:
        # Join the vehicle's peers now, so the monitor's first datagram is live, not the
        # vehicle's replay of its last sample to a newcomer.
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink.dialects.v20 import common as mavlink2

        mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=191)
        self.back.sendto(bytes(mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)), self.vehicle)
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.front.close()
        self.back.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue  # ICMP refusals from a closed peer
                if s is self.front:
                    self.client = addr
                    self.back.sendto(data, self.vehicle)
                elif self.client is not None:
                    self._to_client(bytearray(data))
                # else: before the monitor's first datagram there is no one to forward to

    def _to_client(self, data: bytearray) -> None:
        assert self.client is not None
        self.from_vehicle += 1
        n = self.from_vehicle
        if self.drop and self.rng.random() < self.drop:
            self.dropped += 1
            return
        if self.corrupt_every and n % self.corrupt_every == 0:
            data[-1] ^= 0xFF
            self.corrupted += 1
        with_garbage = self.garbage_every and n % self.garbage_every == self.garbage_every // 2
        try:
            self.front.sendto(bytes(data), self.client)
            if with_garbage:
                junk = self.rng.integers(0, 0xFD, size=self.GARBAGE_LEN, dtype=np.uint8)
                self.front.sendto(junk.tobytes(), self.client)
                self.garbage_bytes += self.GARBAGE_LEN
        except OSError:
            pass  # the monitor has gone


@pytest.mark.timeout(30)
def test_the_monitor_takes_a_mavsdk_url(
    sitl: SitlProcess, capsys: pytest.CaptureFixture[str]
) -> None:
    """``udpout://HOST:PORT`` (MAVSDK's form) is pymavlink's ``udpout:HOST:PORT``."""
    url = f"udpout://{sitl.host}:{sitl.port}"
    rc, doc, err = run_monitor(capsys, url, "--once", "--json", "--window", "0.5")
    assert rc == 0, err
    assert doc["messages"]["ATTITUDE_QUATERNION"]["count"] > 0
    rc, _doc, err = run_monitor(capsys, "udpout://127.0.0.1", "--once")
    assert rc == 2 and "accepted forms" in err


@pytest.mark.timeout(30)
def test_once_json_reports_the_sitl_rate_and_no_loss(
    sitl: SitlProcess, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, doc, err = run_monitor(
        capsys, sitl.connection_string, "--once", "--json", "--window", "1.5"
    )
    assert rc == 0, err
    assert set(doc) == {"heartbeat", "attitude", "rates_rad_s", "messages", "link"}
    aq = doc["messages"]["ATTITUDE_QUATERNION"]
    assert aq["rate_hz"] == pytest.approx(RATE_HZ, rel=0.10)
    assert aq["count"] >= 0.8 * 1.5 * RATE_HZ  # less the first reply's latency
    assert aq["last_age_s"] < 0.1
    assert set(aq) == {"rate_hz", "count", "last_age_s"}
    assert lost_packets(doc) == 0
    assert doc["link"]["bad_crc"] == 0 and doc["link"]["junk_bytes"] == 0
    hb = doc["heartbeat"]
    assert (hb["system"], hb["component"], hb["armed"]) == (1, 1, False)
    assert isinstance(hb["type"], str) and hb["type"].startswith("MAV_TYPE_")
    q = doc["attitude"]["q"]
    assert math.fsum(c * c for c in q) == pytest.approx(1.0, abs=1e-6)
    assert doc["attitude"]["euler_deg"] == pytest.approx(EULER0_DEG, abs=2 * ENCODER_DEG)
    expected_q = quat.from_euler(*(math.radians(a) for a in EULER0_DEG))
    assert math.degrees(quat.angle_between(tuple(q), expected_q)) < 4 * ENCODER_DEG
    assert len(doc["rates_rad_s"]) == 3


@pytest.mark.timeout(30)
def test_no_loss_through_a_clean_relay(
    sitl: SitlProcess, capsys: pytest.CaptureFixture[str]
) -> None:
    with Relay(sitl.address, np.random.default_rng(0)) as relay:
        rc, doc, err = run_monitor(capsys, relay.conn, "--once", "--json", "--window", "1")
    assert rc == 0, err
    assert doc["link"]["loss_percent"] == 0.0
    assert lost_packets(doc) == 0
    aq = doc["messages"]["ATTITUDE_QUATERNION"]
    assert aq["rate_hz"] == pytest.approx(RATE_HZ, rel=0.10)


@pytest.mark.timeout(30)
def test_loss_through_a_lossy_relay_shows_up(
    sitl: SitlProcess, capsys: pytest.CaptureFixture[str]
) -> None:
    with Relay(sitl.address, np.random.default_rng(8), drop=0.10) as relay:
        rc, doc, err = run_monitor(capsys, relay.conn, "--once", "--json", "--window", "1.5")
    assert rc == 0, err
    assert relay.dropped > 0
    # ~450 datagrams at 10 %: 4..16 % is more than 4 standard deviations wide.
    assert 4.0 < doc["link"]["loss_percent"] < 16.0
    aq = doc["messages"]["ATTITUDE_QUATERNION"]
    assert aq["rate_hz"] == pytest.approx(0.9 * RATE_HZ, rel=0.10)


@pytest.mark.timeout(30)
def test_garbage_and_bad_crc_on_the_link_are_counted_not_fatal(
    sitl: SitlProcess, capsys: pytest.CaptureFixture[str]
) -> None:
    rng = np.random.default_rng(3)
    with Relay(sitl.address, rng, corrupt_every=20, garbage_every=20) as relay:
        rc, doc, err = run_monitor(capsys, relay.conn, "--once", "--json", "--window", "1.5")
    assert rc == 0, err
    link = doc["link"]
    assert link["bad_crc"] >= 5
    assert link["bad_crc"] <= relay.corrupted
    assert link["junk_bytes"] >= 5 * Relay.GARBAGE_LEN
    assert link["junk_bytes"] % Relay.GARBAGE_LEN == 0
    assert link["junk_bytes"] <= relay.garbage_bytes
    # A frame with a broken CRC is also missing from the sequence: about 1 in 20.
    assert 1.0 < link["loss_percent"] < 12.0
    aq = doc["messages"]["ATTITUDE_QUATERNION"]
    assert aq["rate_hz"] == pytest.approx(RATE_HZ, rel=0.10)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, dict[str, Any]]]:
    """A .tlog recorded live from an armed SITL spun in yaw, and the live snapshot."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    path = tmp_path_factory.mktemp("tlog") / "live.tlog"
    with SitlProcess(["--config", str(CONFIG), "--armed"], timeout_s=20.0) as proc:
        driver = mavutil.mavlink_connection(
            proc.connection_string, source_system=1, source_component=191
        )
        stop = threading.Event()

        def drive() -> None:  # a yaw command: the attitude keeps changing
            while not stop.is_set():
                driver.mav.set_actuator_control_target_send(0, 0, 1, 1, [0, 0, 0.5, 0, 0, 0, 0, 0])
                while driver.recv_msg() is not None:
                    pass
                stop.wait(0.02)

        th = threading.Thread(target=drive, daemon=True)
        th.start()
        try:
            doc = _run_capture(
                [proc.connection_string, "--once", "--json", "--window", "1", "--record", str(path)]
            )
        finally:
            stop.set()
            th.join(2.0)
            driver.close()
    yield path, doc


def _run_capture(argv: list[str]) -> dict[str, Any]:
    """Run the monitor in a subprocess (module fixtures cannot use capsys)."""
    r = subprocess.run(
        [sys.executable, "-m", "qst_mav", "monitor", *argv],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    doc: dict[str, Any] = json.loads(r.stdout)
    return doc


def _tlog_entries(data: bytes) -> list[tuple[int, int]]:
    """(offset, length incl. the 8-byte timestamp) of each entry of a well-formed .tlog."""
    out, pos = [], 0
    while pos < len(data):
        magic, plen = data[pos + 8], data[pos + 9]
        if magic == 0xFD:
            n = 12 + plen + (13 if data[pos + 10] & 1 else 0)
        else:
            assert magic == 0xFE
            n = 8 + plen
        out.append((pos, 8 + n))
        pos += 8 + n
    assert pos == len(data)
    return out


@pytest.mark.timeout(30)
def test_playback_gives_the_same_attitude_as_live(
    recorded: tuple[Path, dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    path, live = recorded
    rc, play, err = run_monitor(
        capsys, str(path), "--once", "--json", "--speed", "0", "--window", "10"
    )
    assert rc == 0, err
    assert play["attitude"] == live["attitude"]
    assert play["heartbeat"] == live["heartbeat"]
    assert {k: v["count"] for k, v in play["messages"].items()} == {
        k: v["count"] for k, v in live["messages"].items()
    }
    # Rates come from the log's own timestamps, so they read as they did live.
    for name, m in live["messages"].items():
        if m["count"] >= 20:
            assert play["messages"][name]["rate_hz"] == pytest.approx(m["rate_hz"], rel=0.03)
    assert play["link"] == live["link"]
    # The vehicle was turning: the attitude is not a constant anyone could have guessed.
    assert abs(live["attitude"]["euler_deg"][2]) > 1.0 or abs(live["attitude"]["q"][0]) < 0.999
    # And pymavlink's own reader agrees on the last attitude in the file.
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path))
    last = None
    while (m := log.recv_match(type="ATTITUDE_QUATERNION")) is not None:
        last = m
    assert last is not None
    assert [last.q1, last.q2, last.q3, last.q4] == live["attitude"]["q"]


@pytest.mark.timeout(30)
def test_playback_window_is_exact_in_log_time(
    recorded: tuple[Path, dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    from pymavlink import mavutil

    path, _ = recorded
    log = mavutil.mavlogfile(str(path))
    stamps: list[tuple[float, str]] = []
    while (m := log.recv_msg()) is not None:
        stamps.append((float(m._timestamp), m.get_type()))
    log.close()
    t0 = stamps[0][0]
    expected = sum(1 for t, ty in stamps if ty == "ATTITUDE_QUATERNION" and t - t0 <= 0.5)
    rc, doc, err = run_monitor(
        capsys, str(path), "--once", "--json", "--speed", "0", "--window", "0.5"
    )
    assert rc == 0, err
    assert doc["messages"]["ATTITUDE_QUATERNION"]["count"] == expected
    assert sum(m["count"] for m in doc["messages"].values()) == sum(
        1 for t, _ in stamps if t - t0 <= 0.5
    )


@pytest.mark.timeout(30)
def test_playback_is_paced_by_speed(
    recorded: tuple[Path, dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = recorded
    t0 = time.monotonic()
    rc, doc, err = run_monitor(capsys, str(path), "--once", "--json", "--speed", "4")
    wall = time.monotonic() - t0
    assert rc == 0, err
    span = doc["messages"]["ATTITUDE_QUATERNION"]["count"] / RATE_HZ  # about 1 s of log
    assert wall >= 0.8 * span / 4.0


@pytest.mark.timeout(30)
@pytest.mark.parametrize("cut", ["mid-frame", "mid-timestamp"])
def test_truncated_tlog_is_reported_not_fatal(
    recorded: tuple[Path, dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    cut: str,
) -> None:
    path, live = recorded
    data = path.read_bytes()
    entries = _tlog_entries(data)
    off, n = entries[-1]
    end = off + n - 5 if cut == "mid-frame" else off + 3
    short = tmp_path / "short.tlog"
    short.write_bytes(data[:end])
    rc, doc, err = run_monitor(capsys, str(short), "--once", "--json", "--speed", "0")
    assert rc == 0, err
    assert doc["link"]["truncated_bytes"] == end - off
    total_live = sum(m["count"] for m in live["messages"].values())
    assert sum(m["count"] for m in doc["messages"].values()) == total_live - 1


@pytest.mark.timeout(20)
def test_garbage_inside_a_tlog_is_counted(
    recorded: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, live = recorded
    data = path.read_bytes()
    off, _ = _tlog_entries(data)[len(_tlog_entries(data)) // 2]
    junk = bytes(range(0x20, 0x60))  # 64 bytes, no frame marker
    bad = tmp_path / "junk.tlog"
    bad.write_bytes(data[: off + 8] + junk + data[off + 8 :])
    rc, doc, err = run_monitor(capsys, str(bad), "--once", "--json", "--speed", "0")
    assert rc == 0, err
    # In a .tlog the reader takes some junk for timestamps: the count is a lower bound.
    assert 0 < doc["link"]["junk_bytes"] <= len(junk)
    total_live = sum(m["count"] for m in live["messages"].values())
    # The reader resynchronises within a few entries.
    assert sum(m["count"] for m in doc["messages"].values()) >= total_live - 5


@pytest.mark.timeout(20)
def test_bad_inputs_give_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, doc, err = run_monitor(capsys, str(tmp_path / "missing.tlog"), "--once", "--json")
    assert (rc, doc) == (2, None) and "no such file" in err and "Traceback" not in err

    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    rc, doc, err = run_monitor(capsys, str(empty), "--once", "--json", "--speed", "0")
    assert rc == 1 and "no MAVLink message read from" in err
    assert doc["messages"] == {} and doc["attitude"] is None

    noise = tmp_path / "noise.tlog"
    noise.write_bytes(np.random.default_rng(1).integers(0, 0xFD, 3000, dtype=np.uint8).tobytes())
    rc, doc, err = run_monitor(capsys, str(noise), "--once", "--json", "--speed", "0")
    assert rc == 1 and "bad input only" in err
    assert doc["link"]["junk_bytes"] > 0

    dataflash = tmp_path / "flight.bin"
    dataflash.write_bytes(b"\xa3\x95\x80")
    rc, _, err = run_monitor(capsys, str(dataflash), "--once")
    assert rc == 2 and "DataFlash" in err

    rc, _, err = run_monitor(capsys, "udpin:127.0.0.1:0", "--once", "--window", "0")
    assert rc == 2 and "--window" in err
    rc, _, err = run_monitor(capsys, "udpin:127.0.0.1:0", "--speed", "-1")
    assert rc == 2 and "--speed" in err
    rc, _, err = run_monitor(
        capsys, "udpin:127.0.0.1:0", "--once", "--record", str(tmp_path / "no" / "x.tlog")
    )
    assert rc == 2 and "cannot record" in err


@pytest.mark.timeout(10)
def test_silent_link_exits_non_zero(capsys: pytest.CaptureFixture[str]) -> None:
    t0 = time.monotonic()
    rc, doc, err = run_monitor(capsys, "udpin:127.0.0.1:0", "--once", "--json", "--window", "0.3")
    assert rc == 1 and "no MAVLink message received" in err
    assert doc["heartbeat"] is None and doc["link"]["loss_percent"] is None
    assert 0.3 <= time.monotonic() - t0 < 3.0


@pytest.mark.timeout(20)
def test_json_lines_stream_until_interrupted(sitl: SitlProcess) -> None:
    argv = [sitl.connection_string, "--json", "--window", "0.6"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "qst_mav", "monitor", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        docs = [json.loads(proc.stdout.readline()) for _ in range(3)]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0
    finally:
        proc.kill()
        proc.wait(5)
    counts = [d["messages"]["ATTITUDE_QUATERNION"]["count"] for d in docs]
    assert counts[0] < counts[1] < counts[2]  # one snapshot per window, growing
    # About one window's worth of samples between lines (a loaded machine may bunch them).
    assert counts[2] - counts[1] == pytest.approx(0.6 * RATE_HZ, rel=0.25)


@pytest.mark.timeout(20)
def test_a_serial_device_is_read_and_greeted(capsys: pytest.CaptureFixture[str]) -> None:
    """A pseudo-terminal pair stands in for a serial line (pyserial opens the slave side)."""
    from pymavlink.dialects.v20 import common as mavlink2

    master, slave = os.openpty()
    tty.setraw(slave)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    stop = threading.Event()

    def vehicle() -> None:  # 250 Hz of attitude down the line
        i = 0
        while not stop.wait(0.004):
            os.write(
                master, mav.attitude_quaternion_encode(i, 1, 0, 0, 0, 0, 0, 0, [0] * 4).pack(mav)
            )
            mav.seq = (mav.seq + 1) % 256
            i += 1

    th = threading.Thread(target=vehicle, daemon=True)
    th.start()
    try:
        rc, doc, err = run_monitor(
            capsys, os.ttyname(slave), "--once", "--json", "--window", "0.8", "--baud", "921600"
        )
    finally:
        stop.set()
        th.join(2.0)
    assert rc == 0, err
    aq = doc["messages"]["ATTITUDE_QUATERNION"]
    assert aq["count"] > 0.5 * 0.8 * 250 and doc["link"]["loss_percent"] == 0.0
    # What the monitor wrote down the line: a ground station's heartbeat.
    os.set_blocking(master, False)
    reply = os.read(master, 4096)
    os.close(master)
    os.close(slave)
    parser = mavlink2.MAVLink(None)
    msgs = parser.parse_buffer(reply) or []
    hbs = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert hbs, reply
    assert (hbs[0].get_srcSystem(), hbs[0].get_srcComponent(), hbs[0].type) == (255, 190, 6)


_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


@pytest.mark.timeout(40)
def test_dashboard_in_a_pseudo_terminal_shows_attitude_and_rates(
    sitl: SitlProcess, tmp_path: Path
) -> None:
    tlog = tmp_path / "dash.tlog"
    child = pexpect.spawn(
        sys.executable,
        ["-m", "qst_mav", "monitor", sitl.connection_string, "--record", str(tlog)],
        dimensions=(60, 160),
        encoding="utf-8",
        # Ctrl-C can cut a frame inside a multi-byte box character, and the tty echoes "^C"
        # after it: what a terminal shows as one replacement character.
        codec_errors="replace",
        env={**os.environ, "TERM": "xterm-256color", "COLUMNS": "160", "LINES": "60"},
        timeout=5,
    )
    screen = ""
    rates: list[float] = []
    deadline = time.monotonic() + 15.0
    try:
        # Keep reading: a terminal nobody reads from blocks the writer.
        while time.monotonic() < deadline:
            try:
                screen += child.read_nonblocking(1 << 16, timeout=0.2)
            except pexpect.TIMEOUT:
                continue
            text = _ANSI.sub("", screen)
            rates = [float(r) for r in re.findall(r"ATTITUDE_QUATERNION\s+(\d+\.\d)\s", text)]
            if rates and abs(rates[-1] - RATE_HZ) < 0.1 * RATE_HZ and "euler deg" in text:
                break
        child.sendintr()
        child.expect(pexpect.EOF, timeout=10)
        screen += child.before or ""
    finally:
        child.close(force=True)
    text = _ANSI.sub("", screen)
    assert child.exitstatus == 0, text[-3000:]
    assert rates and rates[-1] == pytest.approx(RATE_HZ, rel=0.10), text[-3000:]
    frame = text[text.rfind("qst-mav monitor") :]
    euler = re.search(r"euler deg\s+([+-]\d+\.\d+)\s+([+-]\d+\.\d+)\s+([+-]\d+\.\d+)", frame)
    assert euler, frame
    assert [float(g) for g in euler.groups()] == pytest.approx(EULER0_DEG, abs=0.1)
    q = re.search(
        r"\bq\s+([+-]\d\.\d{4})\s+([+-]\d\.\d{4})\s+([+-]\d\.\d{4})\s+([+-]\d\.\d{4})", frame
    )
    assert q, frame
    expected_q = quat.from_euler(*(math.radians(a) for a in EULER0_DEG))
    assert [float(g) for g in q.groups()] == pytest.approx(expected_q, abs=2e-3)
    assert re.search(r"loss \d+\.\d\d %", frame)
    summary = re.search(r"(\d+) messages, (\d+) lost, .* (\d+) recorded to", text)
    assert summary, text[-500:]
    assert int(summary.group(2)) in (0, 2)  # the newcomer replay, see the first test
    # Ctrl-C stopped it between records: the .tlog is whole and holds every message.
    entries = _tlog_entries(tlog.read_bytes())
    assert len(entries) == int(summary.group(3)) == int(summary.group(1))


class Spray:
    """Seeded random datagrams (200 bytes, every 2 ms) at 127.0.0.1:PORT from a thread; with
    ``heartbeat_every`` n, every n-th datagram is instead one genuine HEARTBEAT from 1/1."""

    def __init__(self, port: int, seed: int, heartbeat_every: int = 0) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        self.addr = ("127.0.0.1", port)
        self.rng = np.random.default_rng(seed)
        self.every = heartbeat_every
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Spray:
        self.thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.done.set()
        self.thread.join(5.0)
        self.sock.close()

    def _run(self) -> None:
        n = 0
        while not self.done.wait(0.002):
            n += 1
            if self.every and n % self.every == 0:
                data = bytes(self.mav.heartbeat_encode(2, 12, 0, 0, 4).pack(self.mav))
            else:
                data = self.rng.integers(0, 256, 200, dtype=np.uint8).tobytes()
            self.sock.sendto(data, self.addr)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.timeout(20)
def test_random_bytes_alone_are_no_message_and_once_exits_non_zero(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Issue 15: on pure random bytes ``--once --json`` exited 0, counting the UNKNOWN_<id>
    frames pymavlink makes of them (no CRC can be checked for an unknown id) as messages."""
    port = _free_udp_port()
    argv = (f"udpin:127.0.0.1:{port}", "--once", "--json", "--window", "1", "--no-heartbeat")
    with Spray(port, seed=15):
        rc, doc, err = run_monitor(capsys, *argv)
    assert rc == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith(f"qst-mav monitor: error: no MAVLink message received on {argv[0]}")
    assert "unknown ids" in lines[0] and "bad CRC" in lines[0]
    assert doc["messages"] == {} and doc["heartbeat"] is None
    link = doc["link"]
    assert link["unknown"] > 0 and link["junk_bytes"] > 0 and link["bad_crc"] > 0


@pytest.mark.timeout(20)
def test_a_genuine_heartbeat_among_random_bytes_exits_zero(
    capsys: pytest.CaptureFixture[str],
) -> None:
    port = _free_udp_port()
    argv = (f"udpin:127.0.0.1:{port}", "--once", "--json", "--window", "1", "--no-heartbeat")
    with Spray(port, seed=16, heartbeat_every=5):
        rc, doc, err = run_monitor(capsys, *argv)
    assert rc == 0, err
    assert doc["heartbeat"] == {
        "system": 1,
        "component": 1,
        "type": "MAV_TYPE_QUADROTOR",
        "armed": False,
    }
    assert doc["messages"]["HEARTBEAT"]["count"] >= 10
    # the junk is counted as bad input, and none of it as a message
    assert doc["link"]["unknown"] > 0
    assert not [name for name in doc["messages"] if name.startswith("UNKNOWN_")]
