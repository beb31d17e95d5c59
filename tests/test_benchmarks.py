"""The benchmarks are one package registered in ``qst-mav bench`` (issue 14): every name
there is a module of ``qst_mav.bench`` with ``add_arguments`` and ``run``, and every module of
the package is registered. Timings are never asserted; the runs below only check that the
benchmarks run and report."""

from __future__ import annotations

import importlib
import json
import pkgutil

import pytest

import qst_mav.bench
from qst_mav.bench import BENCHMARKS
from qst_mav.cli import main


def test_every_benchmark_module_is_registered_and_every_name_is_a_module():
    modules = {m.name for m in pkgutil.iter_modules(qst_mav.bench.__path__)}
    assert modules == set(BENCHMARKS)
    for name in BENCHMARKS:
        mod = importlib.import_module(f"qst_mav.bench.{name}")
        assert callable(mod.add_arguments) and callable(mod.run), name


@pytest.mark.timeout(120)
def test_discretizations_benchmark_reports_each_discretization(capsys):
    assert main(["bench", "discretizations", "--config", "free_body", "--disc", "proper"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["discretization"] for r in rows] == ["proper"]
    assert rows[0].get("error") or rows[0]["settling_s"] > 0


@pytest.mark.timeout(120)
def test_monitor_benchmark_counts_what_it_sent(capsys):
    assert main(["bench", "monitor", "--rates", "500", "--duration", "0.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    (row,) = out["end_to_end"]
    assert row["sent"] > 0 and 0 <= row["received"] <= row["sent"]
    assert out["per_message"]["parse_us"] > 0
