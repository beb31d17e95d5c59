"""``qst-mav bench bridge``: what the bridge costs and what the serial loop's latency is.

1. The vehicle side in this process with a rig that does nothing: the time of one control cycle
   as the bridge sees it (parse one SET_ACTUATOR_CONTROL_TARGET, check it, allocate, write the
   voltages; read the encoders, build and encode one ATTITUDE_QUATERNION), per cycle.
2. For each baud rate: the sim rig behind the paced pseudo-terminal relay, flown by
   ``qst-mav run`` from the paper's start for ``--duration`` s. The bridge measures, for every
   command it applies, the time from the encoder read the command answers to the voltages being
   written: sample on the wire, the companion's cycle, command on the wire, all of it.

The daemon's stale-telemetry timeout is set to 50 ms for these runs, so that the slower rate the
budget grants at 115200 baud does not trip it (docs/QUANSER.md, the serial link budget).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from qst_mav import config
from qst_mav.bridge.rig import SAFE_VOLTAGES, EncoderReading, Volts4
from qst_mav.testing.bridge_pty import SimBridgePty

CONFIG = config.resolve_path("quanser_3dof")
Q0 = "0.96,0.2,0.2,-0.1"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=10.0, help="seconds per closed-loop run")
    p.add_argument("--bauds", default="115200,921600", help="comma-separated baud rates")
    p.add_argument("--cycles", type=int, default=20000, help="in-process cycles to time")
    p.add_argument("--json", action="store_true", help="one JSON document instead of text")


class _NullRig:
    name = "null"

    def __init__(self) -> None:
        self.t = 0.0
        self.v: Volts4 = SAFE_VOLTAGES

    def read_encoders(self) -> EncoderReading:
        return EncoderReading(self.t, (10, -20, 30))

    def write_voltages(self, v: Volts4) -> None:
        self.v = v

    def enable(self) -> None:
        pass

    def disable(self) -> None:
        pass

    def close(self) -> None:
        pass


def in_process(cycles: int) -> dict[str, float]:
    """Microseconds per control cycle of the vehicle side (median, p99, mean)."""
    from pymavlink.dialects.v20 import common as mav2

    from qst_mav.bridge.vehicle import BridgeVehicle

    cfg = config.load(CONFIG)
    rig = _NullRig()
    sink: list[bytes] = []
    v = BridgeVehicle(cfg, rig, lambda b, d: sink.append(b), baud=921600, boot_s=0.0)
    v.start(0.0)
    comp = mav2.MAVLink(None, srcSystem=255, srcComponent=191)
    v.on_bytes(comp.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(comp), 0.0)
    period = 1.0 / cfg.sensors.attitude_rate_hz
    frames = []
    for k in range(cycles):
        t = (k + 1) * period
        c = [0.1 * ((k % 7) - 3) / 3, 0.05, -0.02, 0.0, 0.0, 0.0, 0.0, 0.0]
        frames.append(
            (t, comp.set_actuator_control_target_encode(round(t * 1e6), 0, 1, 1, c).pack(comp))
        )
    per_us = []
    clock = time.perf_counter_ns
    for t, frame in frames:
        rig.t = t
        sink.clear()
        t0 = clock()
        v.step(t)  # encoder read + ATTITUDE_QUATERNION
        v.on_bytes(frame, t + 0.0005)  # the answer: parse, check, allocate, write
        per_us.append((clock() - t0) / 1e3)
    per_us.sort()
    return {
        "cycle_us_median": per_us[len(per_us) // 2],
        "cycle_us_p99": per_us[int(0.99 * len(per_us))],
        "cycle_us_mean": statistics.fmean(per_us),
        "applied": float(v.stats.commands_applied),
    }


def closed_loop(baud: int, duration_s: float, work: Path) -> dict[str, Any]:
    cfg_path = work / f"quanser_{baud}.toml"
    text = CONFIG.read_text(encoding="utf-8")
    cfg_path.write_text(text.replace("\n[failsafe]\n", "\n[failsafe]\nstale_timeout_s = 0.05\n"))
    summary = work / f"summary_{baud}.json"
    with SimBridgePty(cfg_path, baud, bridge_args=["--initial-attitude", Q0]) as bridge:
        cmd = [sys.executable, "-m", "qst_mav", "run", "--config", str(cfg_path)]
        cmd += ["--connect", bridge.connection_string, "--arm", "--duration", str(duration_s)]
        cmd += ["--summary", str(summary)]
        p = subprocess.run(cmd, cwd=work, capture_output=True, text=True, timeout=duration_s + 60)
        if p.returncode != 0:
            raise RuntimeError(f"qst-mav run exited with {p.returncode}: {p.stderr[-2000:]}")
        granted = bridge.wait_for_line("link budget at", 0.5)
    s = bridge.bridge_stats
    d = json.loads(summary.read_text())
    rate = d["cycles"] / d["duration_s"]
    return {
        "baud": baud,
        "granted": granted.split(": ", 1)[-1] if granted else "250 Hz as asked",
        "cycles_per_s": rate,
        "read_to_apply_ms_p50": s.get("read_to_apply_ms_p50"),
        "read_to_apply_ms_p99": s.get("read_to_apply_ms_p99"),
        "daemon_latency_us_p50": d.get("latency_us_p50"),
        "daemon_latency_us_p99": d.get("latency_us_p99"),
        "commands_applied": s.get("commands_applied"),
        "tx_dropped": s.get("tx_dropped"),
        "final_error_est_deg": d.get("final_error_est_deg"),
    }


def run(args: argparse.Namespace) -> int:
    try:
        bauds = [int(b) for b in args.bauds.split(",") if b]
    except ValueError:
        print(f"qst-mav bench bridge: error: --bauds {args.bauds!r} is not a list of integers")
        return 2
    if not bauds or args.duration <= 0 or args.cycles <= 0:
        print("qst-mav bench bridge: error: need baud rates, a positive duration and cycles")
        return 2
    out: dict[str, Any] = {"in_process": in_process(args.cycles), "serial": []}
    if not args.json:
        ip = out["in_process"]
        print(
            f"vehicle side, in process: {ip['cycle_us_median']:.1f} us per cycle median, "
            f"{ip['cycle_us_p99']:.1f} us p99 (command parse+check+allocate+write, encoder "
            f"read+ATTITUDE_QUATERNION), {args.cycles} cycles",
            flush=True,
        )
    with tempfile.TemporaryDirectory() as tmp:
        for baud in bauds:
            if not args.json:
                print(f"closed loop at {baud} baud for {args.duration:g} s ...", flush=True)
            r = closed_loop(baud, args.duration, Path(tmp))
            out["serial"].append(r)
            if not args.json:
                print(
                    f"  {r['granted']}; {r['cycles_per_s']:.1f} cycles/s; encoder read -> "
                    f"voltages {r['read_to_apply_ms_p50']:.2f} ms p50, "
                    f"{r['read_to_apply_ms_p99']:.2f} ms p99 (daemon's own part "
                    f"{r['daemon_latency_us_p50']:.0f} / {r['daemon_latency_us_p99']:.0f} us); "
                    f"final error {r['final_error_est_deg']:.2f} deg; dropped {r['tx_dropped']}",
                    flush=True,
                )
    if args.json:
        print(json.dumps(out, indent=2))
    return 0
