"""The ``sim`` rig: the SITL plant behind the rig interface, in real time.

The plant is stepped at ``cfg.plant.step_s`` up to the bridge clock whenever the rig is touched,
with the voltages last written held over those steps (what a DAC does). Encoder reads report
the plant's true ZYX gimbal angles quantized at ``cfg.sensors.encoder_counts_per_rev``
(:func:`qst_mav.encoder_model.encoder_counts`, the one encoder model the SITL plant and the
bridge's geometry use) and multiplied by the
configured encoder signs, as the real encoders would report them; yaw counts are unwrapped so
they count turns like a real incremental encoder. Voltages go in through
``Plant.command_voltages``, the same lag and Quanser forward model as the SITL's own actuators.
Each reading is stamped with the plant time of the state it reports (on the bridge clock).
"""

from __future__ import annotations

import numpy as np

from qst_mav.bridge.rig import Clock, Counts3, EncoderReading, RigError, Volts4
from qst_mav.config import Config, ConfigError
from qst_mav.encoder_model import encoder_counts
from qst_mav.quat import Quat
from qst_mav.sitl.plant import Plant


class SimRig:
    """The simulated 3-DOF Hover (see the module docstring)."""

    name = "sim"

    def __init__(
        self, plant: Plant, cfg: Config, clock: Clock, log_path: str | None = None
    ) -> None:
        if cfg.actuators.kind != "quanser":
            raise ConfigError(
                f"{cfg.source}: the sim rig needs actuators.kind = 'quanser' (four motor "
                f"voltages), got {cfg.actuators.kind!r}"
            )
        n = cfg.sensors.encoder_counts_per_rev
        if n <= 0:
            raise ConfigError(
                f"{cfg.source}: the sim rig needs sensors.encoder_counts_per_rev > 0 (8192 for "
                "the 3-DOF Hover)"
            )
        self.plant = plant
        self._clock = clock
        self._n = n
        s = cfg.bridge.encoder_sign
        self._sign = (int(s[0]), int(s[1]), int(s[2]))
        self._h = plant.step_s
        self.t0_s = clock() - plant.t_s
        self.enabled = False
        self._last_yaw: int | None = None
        self._log = None
        if log_path is not None:
            from qst_mav.sitl.plant.truth_log import GroundTruthLog

            try:
                self._log = GroundTruthLog(log_path)
            except OSError as exc:
                raise RigError(f"--log: cannot write {log_path}: {exc.strerror or exc}") from None
        self._closed = False

    @classmethod
    def from_config(
        cls,
        cfg: Config,
        clock: Clock,
        *,
        seed: int = 0,
        initial_attitude: Quat | None = None,
        log_path: str | None = None,
    ) -> SimRig:
        plant = Plant.from_config(cfg, np.random.default_rng(seed))
        if initial_attitude is not None:
            plant.set_state(initial_attitude, plant.omega_rad_s)
        return cls(plant, cfg, clock, log_path)

    def _sync(self) -> None:
        """Step the plant up to the bridge clock (whole steps; the remainder waits)."""
        t_goal = self._clock() - self.t0_s
        p, h, log = self.plant, self._h, self._log
        while (p.steps + 1) * h <= t_goal:
            p.step()
            if log is not None:
                log.write(p.log_values(self.enabled))

    def read_encoders(self) -> EncoderReading:
        self._sync()
        yaw, pitch, roll = encoder_counts(self.plant.q, self._n)
        # to_euler wraps yaw at +/-180 deg; a real encoder keeps counting turns.
        last = self._last_yaw
        if last is not None:
            turns = round((last - yaw) / self._n)
            yaw += turns * self._n
        self._last_yaw = yaw
        s = self._sign
        counts: Counts3 = (s[0] * yaw, s[1] * pitch, s[2] * roll)
        return EncoderReading(self.t0_s + self.plant.t_s, counts)

    def write_voltages(self, v: Volts4) -> None:
        self._sync()
        self.plant.command_voltages(v)

    def enable(self) -> None:
        self._sync()
        self.enabled = True

    def disable(self) -> None:
        self._sync()
        self.plant.motors_off()
        self.enabled = False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._sync()
        self.plant.motors_off()
        self.enabled = False
        if self._log is not None:
            # One more step so the log's last row shows the state the rig was left in.
            self.plant.step()
            self._log.write(self.plant.log_values(self.enabled))
            self._log.close()
