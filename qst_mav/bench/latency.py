"""``qst-mav bench latency``: the daemon's timing against the SITL, at a chosen telemetry rate.

Three processes, as in deployment: the SITL (real time, attitude streamed at ``--rate``), the
daemon (``qst-mav run`` as a subprocess, exactly as a user starts it) and, in this process, a
UDP relay between them (:class:`qst_mav.testing.udp_relay.UdpRelay`). Reported:

* processing latency p50/p99: the daemon's own ``latency_us`` (telemetry datagram read ->
  SET_ACTUATOR_CONTROL_TARGET handed to the kernel), from its summary;
* end-to-end latency p50/p99: from the relay forwarding an ATTITUDE_QUATERNION to the relay
  receiving the command that answers it (matched by ``time_usec = time_boot_ms * 1000``). That
  is "SITL sends telemetry -> SITL receives the command" plus two extra loopback hops and the
  relay's own reading, reported beside it (one hop, ping-pong measured here);
* deadline misses: cycles whose processing took longer than one period, plus samples
  superseded by a newer one before they were answered (from the summary);
* CPU use of the daemon over its loop (``os.times`` in the daemon, printed in its log).

Targets at 1 kHz (the issue): p99 processing latency under 1 ms, no deadline misses over 60 s,
under 50 % of one core.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from qst_mav import cliargs

_CPU_RE = re.compile(
    r"loop: (\d+) cycles in ([\d.]+) s, cpu ([\d.]+) % of one core.*; (\d+) samples superseded"
    r".*deadline misses: (\d+) slow cycles, (\d+) superseded"
)
PAPER_Q0 = "0.96,0.2,0.2,-0.1"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ", help="attitude rate")
    p.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds to run")
    p.add_argument("--config", metavar="FILE", help="base config (default quanser_3dof)")
    p.add_argument("--log", action="store_true", help="daemon writes cycles.csv and .tlog too")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--rt-priority", type=int, metavar="N", help="pass to qst-mav run")
    p.add_argument("--cpu", type=int, metavar="N", help="pass to qst-mav run")


def measure(
    base: Path,
    rate_hz: float,
    duration_s: float,
    with_log: bool,
    work: Path,
    daemon_args: tuple[str, ...] = (),
) -> dict[str, Any]:
    from qst_mav.configfile import derive
    from qst_mav.sitl.process import SitlProcess
    from qst_mav.testing.udp_relay import UdpRelay, hop_ns

    cfg_path = work / "bench.toml"
    derive(
        base,
        {
            "sensors.attitude_rate_hz": rate_hz,
            "link.attitude_rate_hz": rate_hz,
            "controller.rate_hz": rate_hz,
        },
        cfg_path,
    )
    hop50, hop99 = hop_ns()
    summary_path = work / "summary.json"
    cmd = [sys.executable, "-m", "qst_mav", "run", "--config", str(cfg_path), "--arm"]
    cmd += ["--duration", str(duration_s), "--summary", str(summary_path)]
    if with_log:
        cmd += ["--log", str(work / "log")]
    cmd += list(daemon_args)
    with (
        SitlProcess(
            ["--config", str(cfg_path), "--initial-attitude", PAPER_Q0], timeout_s=30
        ) as sitl,
        UdpRelay(sitl.address, record=False, latency=True) as relay,
    ):
        cmd += ["--connect", f"udpout:127.0.0.1:{relay.port}"]
        t0 = time.monotonic()
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=duration_s + 120, check=False
        )
        wall = time.monotonic() - t0
        e2e_us = np.array(relay.e2e_ns, dtype=float) / 1000.0
    if proc.returncode != 0:
        raise RuntimeError(f"qst-mav run exited {proc.returncode}:\n{proc.stderr[-2000:]}")
    return _result(rate_hz, duration_s, with_log, wall, json.loads(summary_path.read_text()),
                   proc.stdout, e2e_us, (hop50, hop99))  # fmt: skip


def _result(
    rate_hz: float,
    duration_s: float,
    with_log: bool,
    wall: float,
    summary: dict[str, Any],
    stdout: str,
    e2e_us: Any,
    hops_ns: tuple[float, float],
) -> dict[str, Any]:
    """One measurement's numbers from the daemon's summary and stdout and the relay's times."""
    m = _CPU_RE.search(stdout)
    loop_s = float(m.group(2)) if m else None
    return {
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "log": with_log,
        "cycles": summary["cycles"],
        "cycles_per_s": summary["cycles"] / loop_s if loop_s else None,
        "processing_us_p50": summary["latency_us_p50"],
        "processing_us_p99": summary["latency_us_p99"],
        "e2e_us_p50": float(np.percentile(e2e_us, 50)) if e2e_us.size else None,
        "e2e_us_p99": float(np.percentile(e2e_us, 99)) if e2e_us.size else None,
        "e2e_us_max": float(e2e_us.max()) if e2e_us.size else None,
        "e2e_matched": int(e2e_us.size),
        "relay_hop_us_p50": hops_ns[0] / 1000.0,
        "relay_hop_us_p99": hops_ns[1] / 1000.0,
        "deadline_misses": summary["deadline_misses"],
        "superseded": int(m.group(4)) if m else None,
        "misses_slow_cycles": int(m.group(5)) if m else None,
        "misses_superseded_waited": int(m.group(6)) if m else None,
        "stale_events": summary["stale_events"],
        "rejected_samples": summary["rejected_samples"],
        "daemon_cpu_percent": float(m.group(3)) if m else None,
        "wall_s": wall,
    }


def run(args: argparse.Namespace) -> int:
    if not (args.rate > 0 and args.duration > 0):
        print(
            "qst-mav bench latency: error: --rate and --duration must be positive", file=sys.stderr
        )
        return 2
    if args.config:
        base = cliargs.config_file(args.config)
    else:
        from qst_mav.configfile import shipped_config

        base = shipped_config("quanser_3dof")
    from rich.console import Console

    console = Console(stderr=True)
    with (
        tempfile.TemporaryDirectory(prefix="qst-bench-latency-") as tmp,
        console.status(f"daemon at {args.rate:g} Hz against the SITL for {args.duration:g} s ..."),
    ):
        try:
            extra: list[str] = []
            if args.rt_priority is not None:
                extra += ["--rt-priority", str(args.rt_priority)]
            if args.cpu is not None:
                extra += ["--cpu", str(args.cpu)]
            r = measure(base, args.rate, args.duration, args.log, Path(tmp), tuple(extra))
        except (RuntimeError, subprocess.TimeoutExpired, OSError) as exc:
            print(f"qst-mav bench latency: error: {exc}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    _print_table(args, r)
    return 0


def _print_table(args: argparse.Namespace, r: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"qst-mav bench latency --rate {args.rate:g} --duration {args.duration:g}")
    t.add_column("measure")
    t.add_column("value", justify="right")
    period_us = 1e6 / args.rate

    def us(v: float | None) -> str:
        return "-" if v is None else f"{v:,.0f} us"

    rows = [
        ("cycles (per s)", f"{r['cycles']:,} ({r['cycles_per_s'] or 0:,.0f}/s)"),
        (
            "processing latency p50 / p99",
            f"{us(r['processing_us_p50'])} / {us(r['processing_us_p99'])}",
        ),
        (
            "end-to-end latency p50 / p99 / max",
            f"{us(r['e2e_us_p50'])} / {us(r['e2e_us_p99'])} / {us(r['e2e_us_max'])}",
        ),
        ("  of which relay, one hop p50 (x2)", us(r["relay_hop_us_p50"])),
        (
            f"deadline misses (> {period_us:,.0f} us, or superseded)",
            f"{r['deadline_misses']} ({r['misses_slow_cycles']} slow cycles, "
            f"{r['misses_superseded_waited']} samples waited; {r['superseded']} superseded)",
        ),
        ("stale events / rejected samples", f"{r['stale_events']} / {r['rejected_samples']}"),
        (
            "daemon CPU (one core)",
            "-" if r["daemon_cpu_percent"] is None else f"{r['daemon_cpu_percent']:.1f} %",
        ),
    ]
    for a, b in rows:
        t.add_row(a, b)
    Console().print(t)
