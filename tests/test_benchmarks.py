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


def test_relay_link_holds_each_datagram_and_sends_it_the_right_way():
    """``bench relay_link``'s link: every datagram leaves no earlier than its hold, in due
    order (jittered ones may overtake), upstream to the vehicle, downstream to the daemon."""
    import time

    from qst_mav.bench.relay_link import HeldLink

    class Sock:
        def __init__(self) -> None:
            self.sent: list[tuple[bytes, object, float]] = []

        def sendto(self, data: bytes, addr: object) -> None:
            self.sent.append((data, addr, time.monotonic()))

    class FakeRelay:
        upstream = ("127.0.0.1", 1)
        daemon_addr = ("127.0.0.1", 2)
        up, listen = Sock(), Sock()

    link = HeldLink(0.03, 0.0, seed=1)
    relay = FakeRelay()
    link.start(relay)  # type: ignore[arg-type]
    t0 = time.monotonic()
    assert link.hook("up")([], b"u1", 0) is None and link.hook("down")([], b"d1", 0) is None
    link.hook("up")([], b"u2", 0)
    deadline = t0 + 5.0
    while len(relay.up.sent) + len(relay.listen.sent) < 3 and time.monotonic() < deadline:
        time.sleep(0.005)
    link.stop()
    assert [(d, a) for d, a, _ in relay.up.sent] == [
        (b"u1", relay.upstream),
        (b"u2", relay.upstream),
    ]
    assert [(d, a) for d, a, _ in relay.listen.sent] == [(b"d1", relay.daemon_addr)]
    assert all(t - t0 >= 0.03 for _, _, t in relay.up.sent + relay.listen.sent)
    jittered = HeldLink(0.01, 0.05, seed=3)  # not started: look at the queue only
    t1 = time.monotonic()
    for k in range(20):
        jittered.hook("up")([], bytes([k]), 0)
    t2 = time.monotonic()
    queued = sorted(jittered._heap)
    assert all(t1 + 0.01 <= due <= t2 + 0.06 for due, *_ in queued)
    order = [data[0] for *_, data in queued]
    assert sorted(order) == list(range(20)) and order != list(range(20))  # some overtake


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--delay-ms", "-1"], "--delay-ms and --jitter-ms must be in [0, 1e4)"),
        (["--jitter-ms", "nan"], "--delay-ms and --jitter-ms must be in [0, 1e4)"),
        (["--seconds", "0"], "--seconds in (0, 600]"),
        (["--config", "nope"], "'nope' is not a shipped configuration"),
    ],
)
def test_relay_link_refuses_bad_arguments_in_one_line(capsys, argv, message):
    assert main(["bench", "relay_link", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err, err
