"""A plain MAVSDK-Python 4.x client, as a user's script would be (issue 16): it finds the
bundled SITL as an autopilot, reads its attitude quaternion through Telemetry, and arms and
disarms it through Action. MAVSDK listens (``udpin://``), so the SITL streams to it with
``--out``, as PX4 SITL streams to 14540 (a free port here: the machine is shared)."""

from __future__ import annotations

import itertools
import math
import threading
from typing import Any

import pytest
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.telemetry import Telemetry
from test_peers_ports import free_udp_port

from qst_mav import quat
from qst_mav.sitl.process import SitlProcess

pytestmark = pytest.mark.slow


class Latest:
    """The values a MAVSDK subscription delivered (its callbacks run on MAVSDK's thread)."""

    def __init__(self) -> None:
        self.values: list[Any] = []
        self._cond = threading.Condition()

    def __call__(self, value: Any, _user_data: Any) -> None:
        with self._cond:
            self.values.append(value)
            self._cond.notify_all()

    def wait_until(self, pred: Any, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: bool(self.values) and pred(self.values), timeout_s)


@pytest.mark.timeout(60)
def test_a_mavsdk_client_reads_the_attitude_and_arms_the_sitl(tmp_path):
    port, gt = free_udp_port(), tmp_path / "gt.csv"
    q0 = quat.from_euler(math.radians(10.0), math.radians(-20.0), math.radians(30.0))
    args = ["--config", "free_body", "--initial-euler-deg", "10,-20,30", "--log", str(gt)]
    args += ["--out", f"127.0.0.1:{port}"]
    with (
        SitlProcess(args, timeout_s=20) as sitl,
        Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk,
    ):
        assert sdk.add_any_connection(f"udpin://127.0.0.1:{port}").value == 0  # SUCCESS
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel, action = Telemetry(system), Action(system)
        quats, armed = Latest(), Latest()
        tel.subscribe_attitude_quaternion(quats)
        tel.subscribe_armed(armed)
        assert quats.wait_until(lambda v: len(v) >= 50, 5.0), f"{len(quats.values)} quaternions"
        for q in quats.values[:50]:  # the body at rest where it was put
            got = (q.w, q.x, q.y, q.z)
            assert math.degrees(quat.angle_between(got, q0)) < 0.5, got
        assert armed.wait_until(lambda v: v[-1] is False, 5.0)  # HEARTBEAT: standby
        action.arm()  # raises ActionError unless the vehicle ACKs MAV_RESULT_ACCEPTED
        assert armed.wait_until(lambda v: v[-1] is True, 5.0), armed.values
        action.disarm()
        assert armed.wait_until(lambda v: v[-1] is False, 5.0), armed.values
        assert sitl.poll() is None
    # the vehicle's own record: disarmed, armed for a while, disarmed again
    with open(gt, encoding="ascii") as f:
        col = f.readline().strip().split(",").index("armed")
        flags = [ln.rstrip().split(",")[col] for ln in f]
    changes = [a for a, b in itertools.pairwise(flags) if a != b]
    assert flags[0] == "0" and changes == ["0", "1"] and flags[-1] == "0", changes
