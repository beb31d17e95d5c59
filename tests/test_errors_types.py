"""One exception root and types defined once (issue 14), checked over the whole package."""

from __future__ import annotations

import ast
import importlib
import os
from pathlib import Path

import pytest

import qst_mav
from qst_mav.errors import LinkError, QstMavError

PACKAGE = Path(qst_mav.__file__).resolve().parent
TYPE_NAMES = {"Quat", "Vec3", "Mat3", "Volts4", "FloatArray"}


def _modules() -> list[tuple[str, ast.Module]]:
    out = []
    paths = [
        Path(d, f)
        for d, _, files in os.walk(PACKAGE, followlinks=True)  # qst_mav/sitl is a symlink
        for f in files
        if f.endswith(".py")
    ]
    for path in sorted(paths):
        rel = path.relative_to(PACKAGE).with_suffix("")
        name = ".".join(("qst_mav", *rel.parts)).removesuffix(".__init__")
        out.append((name, ast.parse(path.read_text(encoding="utf-8"))))
    return out


MODULES = _modules()


def test_the_package_includes_the_sitl():
    assert any(name.startswith("qst_mav.sitl.") for name, _ in MODULES)


def test_every_project_exception_derives_from_the_one_root():
    found = []
    for name, tree in MODULES:
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and node.name.endswith(("Error", "Exception")):
                cls = getattr(importlib.import_module(name), node.name)
                found.append(cls)
                assert issubclass(cls, QstMavError), f"{name}.{node.name} is not a QstMavError"
    assert len(found) >= 15  # the walk saw the package, not an empty folder


def test_one_link_error_for_every_link():
    from qst_mav.bridge import serial_link
    from qst_mav.monitor import source

    assert source.LinkError is LinkError and serial_link.LinkError is LinkError
    assert issubclass(LinkError, RuntimeError)  # callers catching RuntimeError still catch it


@pytest.mark.parametrize("type_name", sorted(TYPE_NAMES))
def test_shared_types_are_assigned_only_in_qst_mav_types(type_name):
    where = [
        name
        for name, tree in MODULES
        for node in tree.body
        if isinstance(node, ast.Assign | ast.AnnAssign)
        and any(
            isinstance(t, ast.Name) and t.id == type_name
            for t in (node.targets if isinstance(node, ast.Assign) else [node.target])
        )
    ]
    assert where == ["qst_mav.types"], f"{type_name} defined in {where}"
