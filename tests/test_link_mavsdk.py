"""The MAVSDK backend: its closed loop against the SITL (``--out`` to MAVSDK's ``udpin://``),
and the measured reason it sends the per-cycle command through MavlinkDirect."""

from __future__ import annotations

import csv
import json
import socket
import threading
import time
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink
from support import REPO as REPO_ROOT

from qst_mav import config
from qst_mav.control.factory import reference_from_config
from qst_mav.daemon import Daemon, DaemonOptions
from qst_mav.link import LinkError
from qst_mav.link.mavsdk_link import MavsdkLink, mavsdk_url
from qst_mav.pipeline import ControlPipeline
from qst_mav.sitl.process import SitlProcess

pytestmark = [pytest.mark.slow, pytest.mark.timeout(60)]

BASE = REPO_ROOT / "configs" / "quanser_3dof.toml"


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_connection_strings_translate():
    assert mavsdk_url("udpin:0.0.0.0:14540", 57600) == "udpin://0.0.0.0:14540"
    assert mavsdk_url("udpout:10.0.0.2:14550", 57600) == "udpout://10.0.0.2:14550"
    assert mavsdk_url("tcp:10.0.0.2:5760", 57600) == "tcpout://10.0.0.2:5760"
    assert mavsdk_url("/dev/ttyACM0", 921600) == "serial:///dev/ttyACM0:921600"
    assert mavsdk_url("/dev/ttyUSB0,57600", 921600) == "serial:///dev/ttyUSB0:57600"
    assert mavsdk_url("serial:///dev/ttyS1:115200", 1) == "serial:///dev/ttyS1:115200"


def test_signing_is_refused_with_a_clear_error():
    with pytest.raises(LinkError, match="--signing-key is not available with --backend mavsdk"):
        MavsdkLink("udpin://127.0.0.1:1", signing_key=b"k" * 32)


def test_mavsdk_closed_loop_lockstep_against_the_sitl(tmp_path):
    port = _free_udp_port()
    cfg = config.load(BASE)
    args = ["--config", str(BASE), "--lockstep", "--armed", "--seed", "1"]
    args += ["--initial-attitude", "0.96,0.2,0.2,-0.1", "--out", f"127.0.0.1:{port}"]
    with SitlProcess(args, timeout_s=20):
        link = MavsdkLink(f"udpin://127.0.0.1:{port}")
        pipe = ControlPipeline.from_config(cfg, reference_from_config("hold", cfg))
        d = Daemon(
            cfg, link, pipe, DaemonOptions(vehicle_time_s=4.0, log_dir=tmp_path, wall_timeout_s=30)
        )
        s = d.run()
    assert link.offboard_started  # the handshake: setpoint first, then Offboard.start
    # lockstep is only possible because every command carries its sample's time
    assert s["cycles"] == 1001 and s["vehicle_time_s"] == pytest.approx(4.0)
    with open(tmp_path / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    err = [float(r["error_deg"]) for r in rows]
    assert err[0] > 30.0 and max(err[-250:]) < 5.0


class _Vehicle:
    """A bare vehicle for MAVSDK: heartbeat, attitude at 250 Hz, ACKs everything, records."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.002)
        self.dest = ("127.0.0.1", port)
        self.out = mavlink.MAVLink(self, srcSystem=1, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.got: list[tuple[float, Any]] = []
        self.stop = False
        self.th = threading.Thread(target=self._run, daemon=True)

    def write(self, b: bytes) -> None:
        self.sock.sendto(b, self.dest)

    def _run(self) -> None:
        t0 = time.monotonic()
        next_hb = next_att = 0.0
        while not self.stop:
            now = time.monotonic() - t0
            if now >= next_hb:
                self.out.send(self.out.heartbeat_encode(2, 12, 128, 0, 4))
                next_hb = now + 0.5
            if now >= next_att:
                self.out.send(
                    self.out.attitude_quaternion_encode(int(now * 1000), 1, 0, 0, 0, 0, 0, 0)
                )
                next_att += 0.004
            try:
                data, _ = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            for m in self.parser.parse_buffer(data) or []:
                self.got.append((time.monotonic(), m))
                if m.get_type() == "COMMAND_LONG":
                    self.out.send(self.out.command_ack_encode(m.command, 0, 0, 0, 0, 0))

    def commands(self, t0: float, t1: float) -> list[Any]:
        return [
            m
            for t, m in list(self.got)
            if t0 <= t < t1 and m.get_type() == "SET_ACTUATOR_CONTROL_TARGET" and m.group_mlx == 0
        ]


def test_offboard_alone_cannot_carry_the_loop_mavlinkdirect_can():
    """The measurement behind the backend's design (mavsdk 4.1.0): Offboard.set_actuator_control
    called at 250 Hz transmits nothing while it is called (each call restarts MAVSDK's 20 Hz
    resend timer) and stamps with MAVSDK's clock; MavlinkDirect sends each one at once."""
    from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkMessage
    from mavsdk.plugins.offboard.offboard import ActuatorControl, ActuatorControlGroup

    port = _free_udp_port()
    v = _Vehicle(port)
    v.th.start()
    link = MavsdkLink(f"udpin://127.0.0.1:{port}")
    try:
        link.wait_vehicle(10.0)
        link.begin_control(0)
        assert link.offboard_started
        time.sleep(0.2)
        n = 125  # 0.5 s at 250 Hz
        t0 = time.monotonic()
        for k in range(n):
            link.offboard.set_actuator_control(
                ActuatorControl([ActuatorControlGroup([0.001 * (k + 1), 0, 0, 0, 0, 0, 0, 0])])
            )
            time.sleep(0.004)
        t1 = time.monotonic()
        time.sleep(0.2)
        offboard = v.commands(t0, t1)
        t2 = time.monotonic()
        for k in range(n):
            link.direct.send_message(
                MavlinkMessage(
                    "SET_ACTUATOR_CONTROL_TARGET",
                    1,
                    191,
                    1,
                    1,
                    json.dumps(
                        {
                            "time_usec": 1000 * k,
                            "group_mlx": 0,
                            "target_system": 1,
                            "target_component": 1,
                            "controls": [0.5, 0, 0, 0, 0, 0, 0, 0],
                        }
                    ),
                )
            )
            link.offboard.set_actuator_control(
                ActuatorControl([ActuatorControlGroup([0.5, 0, 0, 0, 0, 0, 0, 0])])
            )
            time.sleep(0.004)
        time.sleep(0.2)
        direct = [m for m in v.commands(t2, time.monotonic()) if m.time_usec < 1000 * n]
    finally:
        link.close()
        v.stop = True
        v.th.join(2)
    # Offboard alone: fewer than 1 in 10 of the 125 setpoints reached the wire
    print("offboard-only setpoints on the wire:", len(offboard), "of", n)
    assert len(offboard) < n // 10, len(offboard)
    # MavlinkDirect: every one, in order, with our time stamps
    assert [m.time_usec for m in direct] == [1000 * k for k in range(n)]
