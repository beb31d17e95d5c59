"""MAVSDK-Python 4.x (the ctypes binding over libcmavsdk) against the SITL: telemetry, and
actuator control through Offboard. MAVSDK listens (``udpin://``), so the SITL sends to it
with ``--out``."""

from __future__ import annotations

import itertools
import math
import re
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.offboard import ActuatorControl, ActuatorControlGroup, Offboard
from mavsdk.plugins.telemetry import Telemetry
from support import REPO as REPO_ROOT

from qst_mav import quat
from qst_mav.sitl.process import SitlProcess

FREE = str(REPO_ROOT / "configs" / "free_body.toml")
RIG = str(REPO_ROOT / "configs" / "quanser_3dof.toml")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Collector:
    """Thread-safe list filled by MAVSDK callbacks, with a wait for n items."""

    def __init__(self) -> None:
        self.items: list[Any] = []
        self._cond = threading.Condition()

    def __call__(self, item: Any, _user_data: Any) -> None:
        with self._cond:
            self.items.append(item)
            self._cond.notify_all()

    def wait_for(self, n: int, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.items) >= n, timeout_s)


@contextmanager
def mavsdk_vehicle(sitl_args: list[str]) -> Iterator[tuple[SitlProcess, Any]]:
    port = free_udp_port()
    with (
        SitlProcess([*sitl_args, "--out", f"127.0.0.1:{port}"]) as sitl,
        Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)) as m,
    ):
        assert m.add_any_connection(f"udpin://127.0.0.1:{port}").value == 0  # SUCCESS
        system = m.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot"
        yield sitl, system


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("config", "has_gyro"), [(FREE, True), (RIG, False)])
def test_mavsdk_reads_attitude_quaternion_and_imu(config, has_gyro):
    q0 = quat.from_euler(math.radians(10.0), math.radians(-20.0), math.radians(30.0))
    with mavsdk_vehicle(["--config", config, "--initial-euler-deg", "10,-20,30"]) as (_, system):
        tel = Telemetry(system)
        quats, imus = Collector(), Collector()
        tel.subscribe_attitude_quaternion(quats)
        tel.subscribe_imu(imus)
        # 250 Hz from the vehicle: 100 samples arrive within well under a second.
        assert quats.wait_for(100, 5.0), f"only {len(quats.items)} quaternions"
        if has_gyro:
            assert imus.wait_for(100, 5.0), f"only {len(imus.items)} IMU samples"
        else:
            assert not imus.items  # the rig has no gyro: no HIGHRES_IMU
    for q in quats.items[:100]:
        qt = (q.w, q.x, q.y, q.z)
        assert quat.norm(qt) == pytest.approx(1.0, abs=1e-6)
        # Free body: 0.5 mrad noise; rig: within one encoder count per axis. Nothing moves.
        assert quat.angle_between(qt, q0) < math.radians(0.2)
    stamps = [q.timestamp_us for q in quats.items[:100]]
    assert all(b > a for a, b in itertools.pairwise(stamps))
    if has_gyro:
        w = imus.items[-1].angular_velocity_frd
        # At rest: the reading is noise (0.0003 rad/s/sqrt(Hz) * sqrt(250)) plus a tiny bias.
        assert max(abs(w.forward_rad_s), abs(w.right_rad_s), abs(w.down_rad_s)) < 0.05


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("controls", "axis", "sign"), [((0.0, 0.3, 0.0), 1, 1), ((-0.3, 0.0, 0.0), 0, -1)]
)
def test_mavsdk_offboard_actuator_control_turns_the_body_the_commanded_way(controls, axis, sign):
    with mavsdk_vehicle(["--config", FREE, "--armed"]) as (sitl, system):
        tel = Telemetry(system)
        quats = Collector()
        tel.subscribe_attitude_quaternion(quats)
        assert quats.wait_for(10, 5.0)
        start = quats.items[-1]
        off = Offboard(system)
        off.set_actuator_control(
            ActuatorControl([ActuatorControlGroup([*controls, 0.0] + [0.0] * 4)])
        )
        off.start()
        # 0.6 N m on 0.0552 kg m^2 for a few tenths of a second: tens of degrees.
        n = len(quats.items)
        assert quats.wait_for(n + 100, 5.0)
        end = quats.items[-1]
    e0 = quat.to_euler((start.w, start.x, start.y, start.z))
    e1 = quat.to_euler((end.w, end.x, end.y, end.z))
    moved = [math.degrees(b - a) for a, b in zip(e0, e1, strict=True)]
    assert sign * moved[axis] > 5.0, moved
    others = [abs(moved[i]) for i in range(3) if i != axis]
    assert max(others) < 0.2 * abs(moved[axis]), moved
    # The vehicle saw MAVSDK's SET_ACTUATOR_CONTROL_TARGET stream (group 0) and applied it.
    applied = re.search(r"commands_applied=(\d+)", sitl.lines[-1])
    assert applied is not None and int(applied.group(1)) >= 5
    assert "unsupported_group=0" in sitl.lines[-1] and "rejected_controls=0" in sitl.lines[-1]
