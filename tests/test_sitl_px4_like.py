"""The SITL as PX4's looks from outside (issue 16): its default destinations (14550, 14540;
no test listens there) and the MAVLink parameter protocol, a PARAM_SET changing the plant."""

from __future__ import annotations

import math
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from qst_mav.sitl.cli import PX4_OUTS, stream_outs
from qst_mav.sitl.process import SitlProcess
from qst_mav.testing.mavclient import MavClient

NAMES = [
    "COM_OF_LOSS_T",
    "QST_DIST_X",
    "QST_DIST_Y",
    "QST_DIST_Z",
    "QST_ATT_NOISE",
    "QST_OBL_DISARM",
]


def test_streams_to_px4s_ports_unless_switched_off():
    assert PX4_OUTS == (("127.0.0.1", 14550), ("127.0.0.1", 14540))
    mine = ("127.0.0.1", 20001)
    assert stream_outs([mine], True) == (*PX4_OUTS, mine)
    assert stream_outs([mine, ("127.0.0.1", 14550)], True) == (*PX4_OUTS, mine)  # once
    assert stream_outs([mine], False) == (mine,)
    assert stream_outs([], False) == ()


def test_the_harness_switches_them_off_unless_asked():
    assert "--no-px4-ports" in SitlProcess(["--config", "free_body"]).args
    assert "--no-px4-ports" not in SitlProcess(["--config", "free_body"], px4_ports=True).args


def _name(m: Any) -> str:
    pid = m.param_id
    return (pid.decode() if isinstance(pid, bytes) else pid).rstrip("\x00")


def _values(c: MavClient, n: int, timeout_s: float = 5.0) -> dict[str, Any]:
    got: dict[str, Any] = {}
    while len(got) < n:
        m = c.wait_type("PARAM_VALUE", timeout_s)
        got[_name(m)] = m
    return got


def _set(c: MavClient, name: str, value: float) -> Any:
    c.send(c.mav.param_set_encode(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32))
    return c.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and _name(m) == name, 5.0)


@pytest.mark.timeout(60)
def test_parameter_protocol_list_read_set_and_the_plant_follows():
    args = ["--config", "free_body", "--initial-euler-deg", "0,0,0"]
    with SitlProcess(args) as sitl, MavClient(sitl.address) as c:
        c.heartbeat()
        c.send(c.mav.param_request_list_encode(1, 1))
        got = _values(c, len(NAMES))
        assert sorted(got) == sorted(NAMES)
        assert {m.param_count for m in got.values()} == {len(NAMES)}
        assert sorted(m.param_index for m in got.values()) == list(range(len(NAMES)))
        assert got["COM_OF_LOSS_T"].param_value == pytest.approx(0.1, rel=1e-6)
        assert got["QST_DIST_Y"].param_value == 0.0
        # read by name and by index
        c.send(c.mav.param_request_read_encode(1, 1, b"QST_DIST_Y", -1))
        m = c.wait_type("PARAM_VALUE", 5.0)
        assert _name(m) == "QST_DIST_Y" and m.param_index == got["QST_DIST_Y"].param_index
        c.send(c.mav.param_request_read_encode(1, 1, b"", got["COM_OF_LOSS_T"].param_index))
        assert _name(c.wait_type("PARAM_VALUE", 5.0)) == "COM_OF_LOSS_T"
        # a bad value is refused: the answer is the unchanged value
        assert _set(c, "COM_OF_LOSS_T", -1.0).param_value == pytest.approx(0.1, rel=1e-6)
        assert _set(c, "QST_DIST_Y", math.nan).param_value == 0.0
        # at rest before; a 0.5 N m pitch torque on the free body spins it up
        q = c.wait_type("ATTITUDE_QUATERNION", 5.0)
        assert abs(q.pitchspeed) < 0.05
        assert _set(c, "QST_DIST_Y", 0.5).param_value == pytest.approx(0.5)
        spun = c.wait_for(
            lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.pitchspeed > 1.0, 10.0
        )
        assert abs(spun.rollspeed) < 0.2 * spun.pitchspeed
