"""The wiring from configuration to attitude law: ``controller.kind`` -> one object.

:class:`~qst_mav.pipeline.ControlPipeline.from_config` calls :func:`controller_from_config`,
so ``qst-mav run``, the experiments, the demo and the bridge fly whichever law the
configuration names; nothing swaps a pipeline's controller afterwards. The laws themselves
take plain numbers (no ``Config`` inside a law, docs/design: layer 2).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from qst_mav.config import CONTROLLER_KINDS, ConfigError
from qst_mav.control.reference import Reference, Sine, parse_reference

if TYPE_CHECKING:
    from qst_mav.config import Config
    from qst_mav.control.interface import AttitudeController


def _sta(cfg: Config) -> AttitudeController:
    from qst_mav.control.supertwisting import SuperTwistingController

    c = cfg.controller
    return SuperTwistingController(
        cfg.plant.inertia_kg_m2,
        c.lambda_,
        c.k1,
        c.k2,
        cfg.torque_limits_nm(),
        error=c.error,
        discretization=c.discretization,
        anti_windup=c.anti_windup,
        k3=c.k3,
        k4=c.k4,
        actuator_time_constant_s=cfg.actuators.time_constant_s,
        perturbation_filter_s=c.perturbation_filter_s,
        surface=c.surface,
        surface_accel_fraction=c.surface_accel_fraction,
        decoupled=c.decoupled,
    )


def _euler_sta(cfg: Config) -> AttitudeController:
    from qst_mav.control.euler_baseline import EulerSuperTwistingController

    c = cfg.controller
    return EulerSuperTwistingController(
        cfg.plant.inertia_kg_m2,
        c.lambda_,
        c.k1,
        c.k2,
        cfg.torque_limits_nm(),
        discretization=c.discretization,
        anti_windup=c.anti_windup,
    )


def _gains(cfg: Config, table: str) -> dict[str, Any]:
    """A baseline's ``[controller.TABLE]`` as the law's keyword arguments: the table's
    dataclass fields are named as the constructor's parameters."""
    g = getattr(cfg.controller, table)
    if g is None:
        # The loader already refuses this; a Config built by hand (dataclasses.replace) may not.
        raise ConfigError(
            f"{cfg.source}: [controller.{table}] missing required table: "
            f"controller.kind = {cfg.controller.kind!r} takes its gains from it"
        )
    return {f.name: getattr(g, f.name) for f in dataclasses.fields(g)}


def _px4_cascade(cfg: Config) -> AttitudeController:
    from qst_mav.control.px4_cascade import Px4CascadeController

    gains = _gains(cfg, "px4_cascade")
    return Px4CascadeController(cfg.plant.inertia_kg_m2, cfg.torque_limits_nm(), **gains)


def _lqr(cfg: Config) -> AttitudeController:
    from qst_mav.control.lqr import LqrController

    gains = _gains(cfg, "lqr")
    return LqrController(cfg.plant.inertia_kg_m2, cfg.torque_limits_nm(), **gains)


def _geometric(cfg: Config) -> AttitudeController:
    from qst_mav.control.geometric import GeometricController

    gains = _gains(cfg, "geometric")
    return GeometricController(cfg.plant.inertia_kg_m2, cfg.torque_limits_nm(), **gains)


_BUILDERS: dict[str, Callable[[Config], AttitudeController]] = {
    "sta": _sta,
    "euler-sta": _euler_sta,
    "px4-cascade": _px4_cascade,
    "lqr": _lqr,
    "geometric": _geometric,
}


def controller_from_config(cfg: Config) -> AttitudeController:
    """The attitude law ``cfg.controller.kind`` names, with its gains and the torque limits
    ``cfg.torque_limits_nm()``."""
    kind = cfg.controller.kind
    builder = _BUILDERS.get(kind)
    if builder is None:
        raise ConfigError(
            f"{cfg.source}: [controller.kind] {kind!r} is not allowed: expected one of "
            + ", ".join(repr(k) for k in CONTROLLER_KINDS)
        )
    return builder(cfg)


def reference_from_config(spec: str, cfg: Config) -> Reference:
    """:func:`~qst_mav.control.reference.parse_reference` with the config's tracking sine
    (``experiment.track_amplitude_deg``, ``track_frequency_hz``) as bare ``sine``."""
    e = cfg.experiment
    return parse_reference(spec, Sine(e.track_amplitude_rad, e.track_frequency_hz))
