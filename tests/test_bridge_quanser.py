"""The ``quanser`` backend. The real HIL SDK and a Q8-USB are not on this machine: these tests
check the clear error when the SDK is missing, and the calls the backend makes against a
stand-in ``quanser.hardware`` module that records them (the call shapes follow Quanser's HIL
Python API documentation). They do not show that the rig moves: that needs the hardware
(docs/QUANSER.md, first-run checklist)."""

import os
import sys
import types
from array import array
from typing import ClassVar

import pytest
from support import CONFIGS

from qst_mav import config
from qst_mav.bridge.quanser_rig import INSTALL_HINT, QuanserRig
from qst_mav.bridge.rig import RigError, open_rig
from qst_mav.cli import main

CFG = config.load(str(CONFIGS / "quanser_3dof.toml"))


class FakeHILError(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.error_code = code

    def get_error_message(self) -> str:
        return f"HIL error {self.error_code}"


class FakeHIL:
    """Records calls; ``counts[ch]`` is what encoder channel ch reads."""

    instances: ClassVar[list["FakeHIL"]] = []
    fail_open = False

    def __init__(self, card_type=None, card_identifier=None) -> None:
        if FakeHIL.fail_open:
            raise FakeHILError(-1043)
        self.opened = (card_type, card_identifier)
        self.calls: list[tuple] = []
        self.counts = {0: 0, 1: 0, 2: 0}
        self.analog: dict[int, float] = {}
        self.expired = False
        FakeHIL.instances.append(self)

    def _rec(self, name, *args):
        self.calls.append((name, *[list(a) if isinstance(a, array) else a for a in args]))

    def write_analog(self, channels, n, buf):
        assert len(channels) == n == len(buf)
        self._rec("write_analog", channels, n, buf)
        for c, v in zip(channels, buf, strict=True):
            self.analog[c] = v

    def read_encoder(self, channels, n, buf):
        assert buf.typecode == "i" and channels.typecode == "I"
        for i, c in enumerate(channels):
            buf[i] = self.counts[c]
        self._rec("read_encoder", channels, n)

    def set_encoder_counts(self, channels, n, buf):
        self._rec("set_encoder_counts", channels, n, buf)

    def watchdog_set_analog_expiration_state(self, channels, n, volts):
        self._rec("watchdog_set_analog_expiration_state", channels, n, volts)

    def watchdog_set_digital_expiration_state(self, channels, n, states):
        self._rec("watchdog_set_digital_expiration_state", channels, n, states)

    def set_digital_directions(self, inputs, n_in, outputs, n_out):
        self._rec("set_digital_directions", inputs, n_in, outputs, n_out)

    def write_digital(self, channels, n, buf):
        self._rec("write_digital", channels, n, buf)

    def watchdog_start(self, timeout):
        self._rec("watchdog_start", timeout)

    def watchdog_reload(self):
        self._rec("watchdog_reload")
        return not self.expired

    def watchdog_clear(self):
        self._rec("watchdog_clear")

    def watchdog_stop(self):
        self._rec("watchdog_stop")

    def close(self):
        self._rec("close")

    def names(self):
        return [c[0] for c in self.calls]


@pytest.fixture
def fake_sdk(monkeypatch):
    pkg = types.ModuleType("quanser")
    hw = types.ModuleType("quanser.hardware")
    hw.HIL = FakeHIL
    hw.HILError = FakeHILError
    hw.DigitalState = types.SimpleNamespace(LOW=0, HIGH=1, TRISTATE=2, NO_CHANGE=3)
    pkg.hardware = hw
    monkeypatch.setitem(sys.modules, "quanser", pkg)
    monkeypatch.setitem(sys.modules, "quanser.hardware", hw)
    FakeHIL.instances.clear()
    FakeHIL.fail_open = False
    return hw


@pytest.fixture
def no_sdk(monkeypatch):
    monkeypatch.setitem(sys.modules, "quanser", None)  # import quanser -> ImportError
    monkeypatch.setitem(sys.modules, "quanser.hardware", None)


def test_missing_sdk_is_a_clear_error_with_the_install_hint(no_sdk):
    with pytest.raises(RigError) as err:
        open_rig("quanser", CFG, lambda: 0.0)
    msg = str(err.value)
    assert "quanser.hardware" in msg and "not on PyPI" in msg
    assert "QUARC" in msg and "Quanser SDK" in msg and "--rig sim" in msg
    assert msg.startswith(INSTALL_HINT)


@pytest.mark.timeout(20)
def test_cli_without_the_sdk_exits_1_with_the_hint_and_no_traceback(no_sdk, capsys):
    master, slave = os.openpty()
    try:
        path = os.ttyname(slave)
        rc = main(["bridge", "--rig", "quanser", "--serial", path, "--baud", "115200"])
    finally:
        os.close(master)
        os.close(slave)
    err = capsys.readouterr().err
    assert rc == 1
    assert "qst-mav bridge: error:" in err and "not on PyPI" in err
    assert "Traceback" not in err


def test_open_configures_the_board_safely(fake_sdk):
    rig = QuanserRig.open(CFG, lambda: 1.0)
    card = FakeHIL.instances[0]
    assert card.opened == ("q8_usb", "0")
    names = card.names()
    # Outputs to 0 V and encoders zeroed before anything else, watchdog started last.
    assert names[0] == "write_analog" and card.calls[0][3] == [0.0] * 4
    assert ("set_encoder_counts", [0, 1, 2], 3, [0, 0, 0]) in card.calls
    assert ("watchdog_set_analog_expiration_state", [0, 1, 2, 3], 4, [0.0] * 4) in card.calls
    assert names[-1] == "watchdog_start" and card.calls[-1][1] == CFG.bridge.hil_watchdog_s
    assert "write_digital" not in names  # no enable line configured
    rig.close()


def test_reads_reload_the_watchdog_and_map_the_channels(fake_sdk):
    t = iter([10.0, 10.002])
    rig = QuanserRig.open(CFG, lambda: next(t))
    card = FakeHIL.instances[0]
    card.counts = {0: 111, 1: -222, 2: 333}  # yaw, pitch, roll channels
    r = rig.read_encoders()
    assert r.counts == (111, -222, 333)
    assert r.t_s == pytest.approx(10.001)  # midpoint of the read
    assert card.names()[-2:] == ["watchdog_reload", "read_encoder"]


def test_an_expired_board_watchdog_is_an_error(fake_sdk):
    rig = QuanserRig.open(CFG, lambda: 0.0)
    card = FakeHIL.instances[0]
    card.expired = True
    with pytest.raises(RigError, match="watchdog expired"):
        rig.read_encoders()
    assert "watchdog_clear" in card.names()


def test_voltages_are_divided_by_the_amplifier_gain_and_limited(fake_sdk):
    rig = QuanserRig.open(CFG, lambda: 0.0)
    card = FakeHIL.instances[0]
    rig.write_voltages((6.0, -3.0, 30.0, -100.0))
    gain = CFG.bridge.amplifier_gain
    lim = CFG.actuators.voltage_limit_v / gain  # 8 V of DAC = 24 V at the motor
    assert [card.analog[c] for c in range(4)] == pytest.approx([2.0, -1.0, lim, -lim])


def test_enable_line_and_close(fake_sdk):
    from dataclasses import replace

    cfg = replace(CFG, bridge=replace(CFG.bridge, amplifier_enable_channel=5))
    rig = QuanserRig.open(cfg, lambda: 0.0)
    card = FakeHIL.instances[0]
    assert ("set_digital_directions", None, 0, [5], 1) in card.calls
    assert ("watchdog_set_digital_expiration_state", [5], 1, [2]) in card.calls
    rig.enable()
    assert card.calls[-1] == ("write_digital", [5], 1, [1])
    rig.write_voltages((5.0, 5.0, 5.0, 5.0))
    rig.close()
    names = card.names()
    assert card.analog == {0: 0.0, 1: 0.0, 2: 0.0, 3: 0.0}
    assert ("write_digital", [5], 1, [0]) in card.calls
    assert names[-2:] == ["watchdog_stop", "close"]
    rig.close()  # idempotent
    assert card.names()[-1] == "close" and names.count("close") == 1


def test_a_board_that_does_not_open_is_named(fake_sdk):
    FakeHIL.fail_open = True
    with pytest.raises(RigError, match=r"cannot open the HIL board 'q8_usb' '0': HIL error -1043"):
        QuanserRig.open(CFG, lambda: 0.0)


def test_the_bridge_drives_the_board_through_the_allocation(fake_sdk):
    from pymavlink.dialects.v20 import common as mav2

    from qst_mav.bridge.vehicle import BridgeVehicle

    rig = QuanserRig.open(CFG, lambda: 0.0)
    card = FakeHIL.instances[0]
    out: list[bytes] = []
    v = BridgeVehicle(CFG, rig, lambda b, d: out.append(b), baud=921600, boot_s=0.0)
    v.start(0.0)
    comp = mav2.MAVLink(None, srcSystem=255, srcComponent=191)
    v.on_bytes(comp.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(comp), 0.0)
    msg = comp.set_actuator_control_target_encode(0, 0, 1, 1, [0.0, 0.5, 0.0, 0, 0, 0, 0, 0])
    v.on_bytes(msg.pack(comp), 0.001)
    # Pitch up: front motor above the bias, back below, by the same amount.
    gain = CFG.bridge.amplifier_gain
    front, back = card.analog[0] * gain, card.analog[1] * gain
    bias = CFG.actuators.bias_voltage_v
    assert front - bias == pytest.approx(bias - back, abs=1e-5) and front > bias
    v.shutdown("test")
    assert card.analog == {0: 0.0, 1: 0.0, 2: 0.0, 3: 0.0}
