"""One run of the comparison: a controller flying a scenario with a seed, in process.

A :class:`Task` is plain data (picklable: it crosses to process-pool and Dask workers);
:func:`run_task` flies it and returns its row of metrics (:mod:`.metrics`), a JSON-able dict.
The controller is chosen the way a user chooses it, by the configuration override
``controller.kind = NAME`` on the scenario's shipped configuration (with the law's gains
table from its own shipped configuration, :func:`controller_changes`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from qst_mav import config, configfile
from qst_mav.compare import metrics
from qst_mav.compare.scenarios import RIG, SCENARIOS, Spec, spec_of
from qst_mav.config import CONTROLLER_KINDS, Config, ConfigError, ControllerConfig
from qst_mav.experiments import inprocess
from qst_mav.experiments.trace import Trace

KEY_FIELDS = ("controller", "scenario", "seed", "duration_s")


@dataclass(frozen=True)
class Task:
    """One run: which law, which scenario, which seed, for how long (simulated seconds)."""

    controller: str
    scenario: str
    seed: int
    duration_s: float

    @property
    def key(self) -> tuple[str, str, int, float]:
        return (self.controller, self.scenario, self.seed, self.duration_s)


def check_names(controllers: list[str], scenarios: list[str]) -> None:
    """ValueError naming the first unknown controller (or variant config) or scenario."""
    for c in controllers:
        controller_changes(c)
    for s in scenarios:
        if s not in SCENARIOS:
            raise ValueError(f"unknown scenario {s!r}: expected one of {', '.join(SCENARIOS)}")


# The [controller] keys a variant takes from its configuration; the torque limits stay the
# scenario's (they are the plant's authority, not the law's).
_VARIANT_KEYS = tuple(
    f.metadata.get("key") or f.name
    for f in fields(ControllerConfig)
    if f.name not in ("kind", "torque_limit_nm")
)


def split_name(name: str) -> tuple[str, str | None]:
    """``(kind, config)`` of a controller name: ``KIND``, ``KIND@CONFIG`` (CONFIG a shipped
    configuration's name, ``quanser_3dof_CONFIG``'s short name, or a TOML path) or
    ``KIND-VARIANT`` for ``KIND@quanser_3dof_VARIANT`` (when ``KIND-VARIANT`` is no kind
    itself: ``sta-proper`` is ``sta`` with configs/quanser_3dof_proper.toml's gains).
    ValueError for an unknown kind."""
    kind, at, cfg = name.partition("@")
    if at:
        if kind not in CONTROLLER_KINDS or not cfg:
            raise ValueError(
                f"unknown controller {name!r}: expected KIND@CONFIG with KIND one of "
                f"{', '.join(CONTROLLER_KINDS)}"
            )
        return kind, cfg
    if name in CONTROLLER_KINDS:
        return name, None
    for k in sorted(CONTROLLER_KINDS, key=len, reverse=True):
        if name.startswith(k + "-") and len(name) > len(k) + 1:
            return k, "quanser_3dof_" + name[len(k) + 1 :]
    raise ValueError(
        f"unknown controller {name!r}: expected one of {', '.join(CONTROLLER_KINDS)}, "
        "KIND@CONFIG or KIND-VARIANT"
    )


def variant_path(name: str, cfg: str) -> Path:
    """The configuration file a variant's gains come from (see :func:`split_name`)."""
    if cfg.endswith(".toml") or "/" in cfg:
        path = Path(cfg)
        if path.is_file():
            return path.resolve()
        raise ValueError(f"controller {name!r}: no configuration file {cfg}")
    for candidate in (cfg, f"quanser_3dof_{cfg}"):
        try:
            return configfile.shipped_config(candidate)
        except ConfigError:
            continue
    raise ValueError(f"controller {name!r}: no shipped configuration {cfg}.toml")


@functools.cache
def controller_changes(name: str) -> dict[str, Any]:
    """The override that selects controller ``name`` (:func:`split_name`).

    A plain kind: ``controller.kind = NAME`` and, for a law with its own gains table
    (``[controller.px4_cascade]``, ...), that table from the law's shipped rig configuration
    ``quanser_3dof_<table>.toml``; the super-twisting laws (``sta``, ``euler-sta``) fly the
    scenario's own ``[controller]`` gains. A variant ``KIND@CONFIG``: ``controller.kind =
    KIND`` and every ``[controller]`` key of CONFIG but ``torque_limit_nm`` (gains,
    discretization, error, law sub-tables), a key CONFIG lacks reset to its default, so the
    variant flies CONFIG's law whatever the scenario's file says. ValueError (one line) for
    an unknown name or configuration, or one that does not load."""
    kind, cfg = split_name(name)
    changes: dict[str, Any] = {"controller.kind": kind}
    if cfg is not None:
        path = variant_path(name, cfg)
        try:
            raw = configfile.read_raw(path)
            config.load_dict(configfile.edit(raw, {"controller.kind": kind}), str(path))
        except ConfigError as exc:
            raise ValueError(f"controller {name!r}: {exc}") from None
        table = raw.get("controller", {})
        for key in _VARIANT_KEYS:
            changes[f"controller.{key}"] = table.get(key)
        return changes
    table_name = kind.replace("-", "_")
    if table_name in {f.name for f in fields(ControllerConfig)}:
        raw = configfile.read_raw(configfile.shipped_config(f"quanser_3dof_{table_name}"))
        changes[f"controller.{table_name}"] = raw["controller"][table_name]
    return changes


# Laws that read only lambda, k1, k2 of the super-twisting [controller] fly, on the rig, the
# gains they were written for (the designer's k2 is a floor, its k3 and k4 carry the integral).
_OWN_GAINS = {"euler-sta": "quanser_3dof_tuned"}


def configs(
    task: Task, spec: Spec, overrides: dict[str, Any] | None = None
) -> tuple[Config, Config]:
    """The companion's configuration and the vehicle's for one run; ``overrides`` (dotted keys)
    go on both last, over the scenario's and the controller's own changes. Plain ``sta`` on a
    base other than the rig (the free body) flies the rig default's [controller]; plain
    ``euler-sta`` on the rig the tuned file's (:data:`_OWN_GAINS`)."""
    source = configfile.shipped_config(spec.base)
    raw = configfile.read_raw(source)
    law = task.controller
    if law == "sta" and spec.base != RIG:
        law = f"sta@{RIG}"  # the default law on every plant: the free body has the rig's inertia
    elif law in _OWN_GAINS and spec.base == RIG:
        law = f"{law}@{_OWN_GAINS[law]}"
    both = {**spec.changes, **controller_changes(law), **(overrides or {})}
    if not any(k == "disturbance.pulses" for k in spec.plant_changes):
        both["disturbance.pulses"] = []  # the shipped rig file carries the paper's pulses
    label = f"{source} [{task.controller}, {task.scenario}]"
    cfg = config.load_dict(configfile.edit(raw, both), label)
    if not spec.plant_changes:
        return cfg, cfg
    vehicle = configfile.edit(raw, {**both, **spec.plant_changes, **(overrides or {})})
    return cfg, config.load_dict(vehicle, label + " (vehicle)")


def fly(
    task: Task, spec: Spec | None = None, overrides: dict[str, Any] | None = None
) -> tuple[Trace, Config, Spec]:
    """Fly one task in process; its trace (ground truth per cycle), vehicle config, spec.
    ``spec`` replaces the task's scenario spec; ``overrides`` as in :func:`configs` (one
    change to an otherwise equal run, as ``bench sta_noise`` flies them)."""
    if spec is None:
        spec = spec_of(task.scenario, task.seed, task.duration_s)
    cfg, vehicle = configs(task, spec, overrides)
    res = inprocess.run(
        cfg,
        reference_spec=spec.reference,
        initial_q=spec.initial_q,
        duration_s=task.duration_s,
        seed=task.seed,
        plant_cfg=vehicle,
        link=spec.link,
    )
    return res.trace, vehicle, spec


def run_task(task: Task) -> dict[str, Any]:
    """The row of one run: the task's fields and its metrics."""
    trace, vehicle, spec = fly(task)
    row: dict[str, Any] = {
        "controller": task.controller,
        "scenario": task.scenario,
        "seed": task.seed,
        "duration_s": task.duration_s,
    }
    row.update(metrics.row(trace, vehicle, spec))
    return row
