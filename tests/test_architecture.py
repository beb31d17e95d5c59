"""The house rules of issue 14 that a reader cannot see from one file: no function over 60
lines anywhere in the package (the SITL included, through its symlink)."""

from __future__ import annotations

import ast
import os
from pathlib import Path

import qst_mav

PACKAGE = Path(qst_mav.__file__).resolve().parent
MAX_LINES = 60


def _functions() -> list[tuple[str, int, str, int]]:
    out = []
    for folder, _, files in os.walk(PACKAGE, followlinks=True):
        for name in files:
            if not name.endswith(".py"):
                continue
            path = Path(folder, name)
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for node in ast.walk(tree):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    assert node.end_lineno is not None
                    lines = node.end_lineno - node.lineno + 1
                    out.append((str(path.relative_to(PACKAGE)), node.lineno, node.name, lines))
    return out


def test_the_walk_sees_the_whole_package():
    files = {f for f, *_ in _functions()}
    assert any(f.startswith("sitl/") for f in files) and "daemon" in " ".join(files)
    assert len(files) > 60


def test_no_function_is_longer_than_sixty_lines():
    long = [f"{f}:{line} {name} ({n} lines)" for f, line, name, n in _functions() if n > MAX_LINES]
    assert not long, "functions over 60 lines:\n" + "\n".join(sorted(long))
