"""On the real rig only (``QST_MAV_HARDWARE=1``, Quanser's HIL SDK installed, the Q8-USB
connected, the rig level, the amplifier OFF): the backend opens the board, reads the encoders,
writes 0 V and closes. No motor is driven. Skipped everywhere else, including CI."""

import os
import time

import pytest
from support import CONFIGS

from qst_mav import config
from qst_mav.bridge.encoders import EncoderGeometry
from qst_mav.bridge.rig import SAFE_VOLTAGES

pytestmark = [
    pytest.mark.hardware,
    pytest.mark.skipif(
        os.environ.get("QST_MAV_HARDWARE") != "1",
        reason="needs the Quanser rig (set QST_MAV_HARDWARE=1 on the rig host)",
    ),
]


@pytest.mark.timeout(30)
def test_board_opens_reads_level_encoders_and_closes_safe():
    from qst_mav.bridge.quanser_rig import QuanserRig

    cfg = config.load(os.environ.get("QST_MAV_CONFIG", str(CONFIGS / "quanser_3dof.toml")))
    rig = QuanserRig.open(cfg, time.monotonic)
    try:
        first = rig.read_encoders()
        for _ in range(100):
            r = rig.read_encoders()
        assert r.t_s > first.t_s
        geo = EncoderGeometry.from_config(cfg)
        assert geo.range_fault(r.counts) is None
        # Zeroed at open with the rig level: still near zero unless someone moved it.
        _, pitch, roll = geo.angles(r.counts)
        assert abs(pitch) < 0.05 and abs(roll) < 0.05
        rig.write_voltages(SAFE_VOLTAGES)
    finally:
        rig.close()
