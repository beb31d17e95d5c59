"""``qst-mav bench relay_link``: the real-time SITL and the daemon through a UDP relay that
holds every datagram.

The comparison's link scenarios (``delay-15ms``, ``jitter-30ms``) model the link in vehicle
time, in lockstep. This is the same question asked the way the issue first measured it: the
SITL in real time, ``run_daemon`` as ``qst-mav run`` would run, and between them
:class:`qst_mav.testing.udp_relay.UdpRelay` holding each datagram ``--delay-ms`` plus a uniform
``[0, --jitter-ms]`` in both directions (jittered datagrams overtake each other, as on a real
link)::

    qst-mav bench relay_link --config quanser_3dof_designed --delay-ms 15
    qst-mav bench relay_link --config quanser_3dof_designed --jitter-ms 30

Flies ``--seconds`` (14: the shipped rig configs' first pulse is at 15 s) from the config's
``experiment.initial_attitude`` and prints one JSON line: the true error (the SITL's ground
truth) averaged over the last 2 s and its largest over the last 5 s, and the daemon's cycles,
median latency, deadline misses and stale events. Real time on a shared machine: the numbers
move a little from run to run.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import random
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from qst_mav import cliargs, config, quat
from qst_mav.daemon import run_daemon
from qst_mav.sitl.process import SitlProcess
from qst_mav.testing.udp_relay import UdpRelay


class HeldLink:
    """The relay's hooks hold every datagram until its due time; one thread sends them."""

    def __init__(self, delay_s: float, jitter_s: float, seed: int) -> None:
        self.delay_s, self.jitter_s = delay_s, jitter_s
        self._rng = random.Random(seed)
        self._heap: list[tuple[float, int, str, bytes]] = []
        self._cv = threading.Condition()
        self._n = 0
        self._stop = threading.Event()
        self.relay: UdpRelay | None = None
        self._thread = threading.Thread(target=self._send_due, name="held-link", daemon=True)

    def hook(self, direction: str) -> Any:
        def hold(_msgs: list[Any], data: bytes, _t_ns: int) -> None:
            due = time.monotonic() + self.delay_s + self._rng.uniform(0.0, self.jitter_s)
            with self._cv:
                self._n += 1
                heapq.heappush(self._heap, (due, self._n, direction, data))
                self._cv.notify()

        return hold

    def start(self, relay: UdpRelay) -> None:
        self.relay = relay
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify()
        self._thread.join(2.0)

    def _send_due(self) -> None:
        while not self._stop.is_set():
            with self._cv:
                if not self._heap:
                    self._cv.wait(0.05)
                    continue
                due, _, direction, data = self._heap[0]
                wait = due - time.monotonic()
                if wait > 0.0:
                    self._cv.wait(wait)
                    continue
                heapq.heappop(self._heap)
            self._forward(direction, data)

    def _forward(self, direction: str, data: bytes) -> None:
        relay = self.relay
        if relay is None:
            return
        if direction == "up":
            relay.up.sendto(data, relay.upstream)
        elif relay.daemon_addr is not None:
            relay.listen.sendto(data, relay.daemon_addr)


def fly(cfg_path: Path, delay_s: float, jitter_s: float, seconds: float) -> dict[str, Any]:
    cfg = config.load(cfg_path)
    q0 = ",".join(f"{v:.9f}" for v in cfg.experiment.initial_attitude)
    work = Path(tempfile.mkdtemp(prefix="relay-link-"))
    truth = work / "truth.csv"
    link = HeldLink(delay_s, jitter_s, seed=1)
    args = ["--config", str(cfg_path), "--seed", "1", "--initial-attitude", q0, "--log", str(truth)]
    with SitlProcess(args, timeout_s=20) as sitl:
        relay = UdpRelay(
            sitl.address, down_hook=link.hook("down"), up_hook=link.hook("up"), record=False
        )
        with relay:
            link.start(relay)
            try:
                with _progress(seconds) as report:
                    s = run_daemon(
                        cfg,
                        connect=f"udpout:127.0.0.1:{relay.port}",
                        vehicle_time_s=seconds,
                        log_dir=work,
                        handle_signals=False,
                        arm=True,
                        wall_timeout_s=seconds + 30.0,
                        progress=report,
                    )
            finally:
                link.stop()
    t, err = _true_error(truth)
    return {
        "config": str(cfg_path),
        "delay_ms": delay_s * 1e3,
        "jitter_ms": jitter_s * 1e3,
        "final_error_deg": round(float(err[t >= t[-1] - 2.0].mean()), 4),
        "max_error_last5s_deg": round(float(err[t >= t[-1] - 5.0].max()), 4),
        "cycles": s["cycles"],
        "latency_us_p50": s["latency_us_p50"],
        "deadline_misses": s["deadline_misses"],
        "stale_events": s["stale_events"],
    }


@contextlib.contextmanager
def _progress(seconds: float) -> Iterator[Callable[[float], None]]:
    """A bar on stderr (stdout keeps the one JSON line): vehicle seconds flown."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(
        TextColumn("relay_link"),
        BarColumn(),
        TextColumn("{task.completed:5.1f}/{task.total:g} s"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        auto_refresh=False,  # drawn from the daemon's loop between cycles: no render thread
    )
    task = bar.add_task("flying", total=seconds)
    with bar:
        yield lambda t_s: bar.update(task, completed=min(t_s, seconds), refresh=True)


def _true_error(truth: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t, error deg) from the SITL's ground-truth log, against the level hold flown."""
    with open(truth, encoding="ascii") as f:
        head = f.readline().strip().split(",")
    data = np.loadtxt(truth, delimiter=",", skiprows=1, ndmin=2)
    q = data[:, [head.index(k) for k in ("q_w", "q_x", "q_y", "q_z")]]
    return data[:, head.index("t_s")], np.degrees(quat.angle_between_batch(q, quat.IDENTITY))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="quanser_3dof_designed", help="a shipped name or a path")
    p.add_argument("--delay-ms", type=float, default=0.0, help="held each way (ms)")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="plus U(0, this) each way (ms)")
    p.add_argument("--seconds", type=float, default=14.0, help="vehicle seconds to fly")


def run(a: argparse.Namespace) -> int:
    if not (0.0 <= a.delay_ms < 1e4 and 0.0 <= a.jitter_ms < 1e4 and 0.0 < a.seconds <= 600.0):
        print(
            "qst-mav bench relay_link: error: --delay-ms and --jitter-ms must be in [0, 1e4), "
            "--seconds in (0, 600]",
            file=sys.stderr,
        )
        return 2
    path = cliargs.config_file(a.config)
    print(json.dumps(fly(path, a.delay_ms / 1e3, a.jitter_ms / 1e3, a.seconds)), flush=True)
    return 0
