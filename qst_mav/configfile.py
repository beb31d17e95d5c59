"""Configurations for the experiment runs: find the shipped ones, derive the one a run uses.

A run changes a few settings of the user's configuration (the discretization asked for on the
command line; no disturbance pulses outside the robustness experiment). The SITL and the
daemon are separate processes that read a file, so the derived configuration is written out
as TOML (``DIR/config.toml``, also the record of what ran) and validated by the same loader.
The edits are made on the parsed TOML, not on the SI dataclasses, so the file keeps the
user's keys and units.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import tomli_w

from qst_mav import config
from qst_mav.config import Config, ConfigError


def shipped_config(name: str) -> Path:
    """Path of a shipped configuration (``quanser_3dof``, ``free_body``, ``paper``):
    :func:`qst_mav.config.resolve_path` of the bare name (``qst_mav/data``, in a source
    tree a symlink to ``configs/``)."""
    if not config.is_name(name):
        raise ConfigError(f"{name!r} is not the name of a shipped configuration")
    return config.resolve_path(name)


def read_raw(path: Path) -> dict[str, Any]:
    """The parsed TOML of a configuration file, after checking that it loads."""
    config.load(path)  # validates, and raises ConfigError naming the file and key
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def edit(raw: Mapping[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``raw`` with dotted keys set (``{"controller.discretization": "explicit"}``);
    a value of None removes the key."""
    out = copy.deepcopy(dict(raw))
    for dotted, value in changes.items():
        *path, last = dotted.split(".")
        node = out
        for k in path:
            node = node.setdefault(k, {})
        if value is None:
            node.pop(last, None)
        else:
            node[last] = value
    return out


def _check_finite(node: Any, where: str) -> None:
    if isinstance(node, float) and not math.isfinite(node):
        raise ConfigError(f"{where}: cannot write the non-finite number {node!r} to TOML")
    if isinstance(node, Mapping):
        for k, v in node.items():
            _check_finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(node, list | tuple):
        for i, v in enumerate(node):
            _check_finite(v, f"{where}[{i}]")


def dumps(raw: Mapping[str, Any]) -> str:
    """TOML text of a parsed configuration (tomli-w: keys quoted and strings escaped as TOML
    needs). A NaN or infinity is refused: the loader would refuse the file it makes."""
    _check_finite(raw, "")
    return tomli_w.dumps(raw)


def derive(source: Path, changes: Mapping[str, Any], dest: Path) -> Config:
    """Write the configuration ``source`` with ``changes`` to ``dest`` and load it back."""
    raw = edit(read_raw(source), changes)
    text = f"# Derived by qst-mav experiment from {source}\n" + dumps(raw)
    dest.write_text(text, encoding="utf-8")
    return config.load(dest)
