"""Fuzz harness (issue 15): hostile packets at the SITL, the daemon and the bridge.

    python tests/fuzz_links.py --component sitl|daemon|bridge|all --packets N --seed S [--signed]

Packets come from :class:`fuzz_gen.FuzzGenerator` (docs/RELIABILITY.md lists what it sends).
Each driver feeds one component its real receive path, interleaved with a genuine peer, checks
the invariants as it goes, and returns a JSON-able result whose ``violations`` list is empty when
every invariant held. Without ``--signed`` and ``--unsigned`` both modes run.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import random
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from qst_mav.control.factory import reference_from_config

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "tests") not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(REPO / "tests"))

from fuzz_gen import FuzzGenerator  # noqa: E402

RIG = REPO / "configs" / "quanser_3dof.toml"
PASSPHRASE = b"fuzz links"
KEY = hashlib.sha256(PASSPHRASE).digest()
MAX_VIOLATIONS = 20  # kept (all are counted)
Q_NORM_TOL = 1e-3

# Fields a vehicle sends as NaN on purpose ("unknown"): the rig has no gyro.
NAN_ALLOWED: dict[str, frozenset[str]] = {
    "ATTITUDE_QUATERNION": frozenset({"rollspeed", "pitchspeed", "yawspeed"}),
    "ATTITUDE": frozenset({"rollspeed", "pitchspeed", "yawspeed"}),
}
_HIGHRES_BITS = [
    "xacc",
    "yacc",
    "zacc",
    "xgyro",
    "ygyro",
    "zgyro",
    "xmag",
    "ymag",
    "zmag",
    "abs_pressure",
    "diff_pressure",
    "pressure_alt",
    "temperature",
]


class Violations:
    """Broken invariants: counted by name, the first :data:`MAX_VIOLATIONS` kept in full."""

    def __init__(self) -> None:
        self.count: dict[str, int] = {}
        self.first: list[str] = []

    def add(self, name: str, detail: str) -> None:
        self.count[name] = self.count.get(name, 0) + 1
        if len(self.first) < MAX_VIOLATIONS:
            self.first.append(f"{name}: {detail}")

    def check(self, ok: bool, name: str, detail: str | Callable[[], str]) -> bool:
        if not ok:
            self.add(name, detail() if callable(detail) else detail)
        return ok


def message_problem(m: Any) -> str | None:
    """Why a message a vehicle sent breaks the output invariant (``None`` if it does not):
    it did not parse, a numeric field is not finite (except the documented NaN "unknown"
    fields), or an attitude quaternion is not of unit norm."""
    t = m.get_type()
    if t == "BAD_DATA":
        return f"an unparsable frame ({getattr(m, 'reason', '')})"
    allowed = NAN_ALLOWED.get(t, frozenset())
    if t == "HIGHRES_IMU":
        allowed = frozenset(n for i, n in enumerate(_HIGHRES_BITS) if not m.fields_updated >> i & 1)
    for name in m.fieldnames:
        v = getattr(m, name)
        vals = v if isinstance(v, list) else [v]
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x) and name not in allowed:
                return f"{t}.{name} = {x}"
    if t == "ATTITUDE_QUATERNION":
        n = math.sqrt(m.q1**2 + m.q2**2 + m.q3**2 + m.q4**2)
        if abs(n - 1.0) > Q_NORM_TOL:
            return f"ATTITUDE_QUATERNION |q| = {n}"
    return None


def controls_problem(time_usec: int, c: Any) -> str | None:
    """Why a SET_ACTUATOR_CONTROL_TARGET the daemon sends is wrong (``None`` if it is not)."""
    if not (isinstance(time_usec, int) and 0 <= time_usec < 1 << 64):
        return f"time_usec {time_usec!r}"
    if len(c) != 3 or not all(math.isfinite(x) and -1.0 <= x <= 1.0 for x in c):
        return f"controls {tuple(c)!r}"
    return None


def voltages_problem(v: Any, vmax: float) -> str | None:
    """Why four motor voltages break the amplifier limit (``None`` if they do not)."""
    if len(v) != 4 or not all(math.isfinite(x) and abs(x) <= vmax for x in v):
        return f"voltages {tuple(v)!r} (limit {vmax} V)"
    return None


def signer(mav: Any, link_id: int, key: bytes = KEY) -> Any:
    """Make a pymavlink encoder sign with ``key`` on ``link_id``, stamped now."""
    from qst_mav.signing import timestamp_now

    s = mav.signing
    s.secret_key = key
    s.sign_outgoing = True
    s.link_id = link_id
    s.timestamp = timestamp_now()
    s.allow_unsigned_callback = lambda _mav, _mid: False
    return mav


def frame(mav: Any, msg: Any) -> bytes:
    buf = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return buf


class Progress:
    """A line every ``every_s`` seconds on stderr (quiet when ``enabled`` is False)."""

    def __init__(self, what: str, total: int, enabled: bool, every_s: float = 5.0) -> None:
        self.what, self.total, self.enabled, self.every_s = what, total, enabled, every_s
        self.t0 = time.monotonic()
        self.next = self.t0 + every_s

    def __call__(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now >= self.next or done >= self.total:
            self.next = now + self.every_s
            rate = done / max(now - self.t0, 1e-9)
            print(
                f"[{self.what}] {done}/{self.total} packets ({100 * done / self.total:.0f} %), "
                f"{rate:.0f}/s",
                file=sys.stderr,
                flush=True,
            )


def result(
    component: str, signed: bool, gen: FuzzGenerator, t0: float, v: Violations, **extra: Any
) -> dict[str, Any]:
    return {
        "component": component,
        "signed": signed,
        "packets": sum(gen.counts.values()),
        "seconds": round(time.monotonic() - t0, 2),
        "kinds": dict(sorted(gen.counts.items())),
        "message_types_sent": len(gen.types_sent),
        "message_types_total": len(gen.ids),
        **extra,
        "violations": dict(v.count),
        "first_violations": v.first,
        "ok": not v.count,
    }


# ---- the daemon ------------------------------------------------------------------------------

FUZZ_PER_SAMPLE = 10  # hostile datagrams between two genuine samples (4 ms of vehicle time)
DAEMON_ADDRS = [("127.0.0.1", 40000 + k) for k in range(8)]
VEHICLE_ADDR = ("127.0.0.1", 14560)


class _DaemonRig:
    """A Daemon with the real PymavlinkLink receive path, a fake clock, and the genuine
    vehicle (1/1, signing on link 0 when signed) beside the fuzzer."""

    def __init__(self, signed: bool) -> None:
        from qst_mav import config
        from qst_mav.daemon import Daemon, DaemonOptions
        from qst_mav.link.pymavlink_link import PymavlinkLink
        from qst_mav.pipeline import ControlPipeline
        from qst_mav.signing import Signing

        cfg = config.load(RIG)
        # One fake clock for the daemon and its link: receive and send stamps on one time base
        # (with the link on the real clock, the latency was negative on a host up < 1000 s).
        self.t_ns = 10**12
        self.link = PymavlinkLink(
            "udpin:127.0.0.1:0",
            signing_key=Signing(KEY) if signed else None,
            clock_ns=lambda: self.t_ns,
        )
        self.link.target_system, self.link.target_component = 1, 1
        pipe = ControlPipeline.from_config(cfg, reference_from_config("hold", cfg))
        self.daemon = Daemon(
            cfg, self.link, pipe, DaemonOptions(handshake=False), clock_ns=lambda: self.t_ns
        )
        self.vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        if signed:
            signer(self.vehicle, 0)
        self.sent: list[tuple[int, tuple[float, ...]]] = []
        real = self.link.send_controls

        def send_controls(time_usec: int, controls: Any) -> None:
            self.sent.append((time_usec, tuple(controls)))
            real(time_usec, controls)

        self.link.send_controls = send_controls  # type: ignore[method-assign]

    def datagrams(self, items: list[tuple[bytes, tuple[str, int]]]) -> None:
        """One poll's worth: each datagram parsed by its source's parser, then processed."""
        out: list[tuple[int, object]] = []
        for data, addr in items:
            self.link._dispatch_all(self.link._parsers.parse(data, addr), self.t_ns, out)
        if out:
            self.daemon.process(out)
        self.daemon.tick(self.t_ns)

    def attitude(self, k: int) -> bytes:
        q = (math.cos(0.01 * math.sin(k / 50)), math.sin(0.01 * math.sin(k / 50)), 0.0, 0.0)
        return frame(
            self.vehicle, self.vehicle.attitude_quaternion_encode(1000 + 4 * k, *q, 0, 0, 0)
        )

    def heartbeat(self, armed: bool) -> bytes:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return frame(self.vehicle, self.vehicle.heartbeat_encode(2, 0, base, 0, 4))


def _daemon_armed_at(step: int, steps: int) -> bool:
    """The genuine vehicle's schedule: disarmed, armed for the middle third, disarmed."""
    return steps // 3 <= step < 2 * steps // 3


def fuzz_daemon(packets: int, seed: int, signed: bool, progress: bool = False) -> dict[str, Any]:
    """The daemon with the fuzz in its log quietened (the fuzzer arms and disarms it a lot
    when unsigned)."""
    import logging

    lg = logging.getLogger("qst_mav")
    level = lg.level
    lg.setLevel(logging.ERROR)
    try:
        return _fuzz_daemon(packets, seed, signed, progress)
    finally:
        lg.setLevel(level)


def _fuzz_daemon(packets: int, seed: int, signed: bool, progress: bool) -> dict[str, Any]:
    t0 = time.monotonic()
    gen, rig, v = FuzzGenerator(seed), _DaemonRig(signed), Violations()
    rng = random.Random(seed + 1)
    steps = max(3, packets // FUZZ_PER_SAMPLE)
    prog = Progress(f"daemon {'signed' if signed else 'unsigned'}", packets, progress)
    genuine_armed, answered, missed, sent_fuzz = False, 0, 0, 0
    for step in range(steps):
        want = _daemon_armed_at(step, steps)
        items: list[tuple[bytes, tuple[str, int]]] = []
        n = min(FUZZ_PER_SAMPLE, packets - sent_fuzz) if step < steps - 1 else packets - sent_fuzz
        for _ in range(n):
            addr = VEHICLE_ADDR if rng.random() < 0.1 else rng.choice(DAEMON_ADDRS)
            items.append((gen.packet()[1], addr))
        sent_fuzz += n
        genuine = [rig.heartbeat(want)] if want != genuine_armed or step % 250 == 0 else []
        genuine.append(rig.attitude(step))  # encoded in send order: signing stamps ascend
        for g in genuine:
            gen.capture(g)
        # the genuine sample comes last in its poll (else it may be superseded, legitimately)
        items += [(g, VEHICLE_ADDR) for g in genuine]
        before = len(rig.sent)
        try:
            rig.datagrams(items)
        except Exception as exc:
            v.add("no_exception", f"step {step}: {type(exc).__name__}: {exc}")
            break
        genuine_armed = want
        new = rig.sent[before:]
        _check_daemon_commands(v, new, genuine_armed, signed, step)
        if signed and genuine_armed:
            ok = any(u == 4000 * step + 1_000_000 for u, _ in new)
            answered, missed = answered + ok, missed + (not ok)
        rig.t_ns += 4_000_000
        prog(sent_fuzz)
    try:
        final = _daemon_final(rig, steps)
    except Exception as exc:
        v.add("no_exception", f"at the end: {type(exc).__name__}: {exc}")
        final = 100
    v.check(final == 0, "genuine_served_at_end", f"{final} of 100 final samples unanswered")
    if signed:
        v.check(missed == 0, "genuine_answered_while_armed", f"{missed} samples unanswered")
        v.check(rig.daemon.stale.events == 0, "never_stale", f"{rig.daemon.stale.events} events")
    st = rig.link.stats()
    v.check(st.handler_errors == 0, "no_handler_errors", f"{st.handler_errors} handler errors")
    rig.link.close()
    counters = {k: getattr(st, k) for k in st.__dataclass_fields__}
    return result(
        "daemon", signed, gen, t0, v, counters=counters, commands_sent=len(rig.sent),
        answered_while_armed=answered, rejected_samples=rig.daemon.rejected_by_reason,
    )  # fmt: skip


def _check_daemon_commands(
    v: Violations, new: list[tuple[int, tuple[float, ...]]], armed: bool, signed: bool, step: int
) -> None:
    for u, c in new:
        why = controls_problem(u, c)
        v.check(why is None, "commands_finite_in_range", lambda u=u, w=why: f"step {step}: {w}")
        if signed:
            v.check(armed, "nothing_while_disarmed", lambda u=u, c=c: f"step {step}: {u} {c}")


def _daemon_final(rig: _DaemonRig, steps: int) -> int:
    """Two seconds of the genuine vehicle alone, armed; how many of the last 100 samples went
    unanswered (after a spoofed vehicle time the gate may legitimately hold for up to
    ``failsafe.max_time_jump_s``)."""
    unanswered = 0
    k0 = steps + 10
    for k in range(k0, k0 + 500):
        before = len(rig.sent)
        items = [(rig.heartbeat(True), VEHICLE_ADDR)] if k == k0 or k % 250 == 0 else []
        items.append((rig.attitude(k), VEHICLE_ADDR))
        rig.datagrams(items)
        rig.t_ns += 4_000_000
        if k >= k0 + 400 and not any(u == 4000 * k + 1_000_000 for u, _ in rig.sent[before:]):
            unanswered += 1
    return unanswered


# ---- the bridge ------------------------------------------------------------------------------


class _Clock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class _Rig:
    """A fake Quanser rig: encoders at rest, every voltage write checked by the driver."""

    name = "fuzz"

    def __init__(self, clock: _Clock, on_write: Callable[[Any], None]) -> None:
        from qst_mav.bridge.rig import SAFE_VOLTAGES

        self.clock = clock
        self.on_write = on_write
        self.v: Any = SAFE_VOLTAGES
        self.enabled = False

    def read_encoders(self) -> Any:
        from qst_mav.bridge.rig import EncoderReading

        return EncoderReading(self.clock(), (0, 0, 0))

    def write_voltages(self, v: Any) -> None:
        self.v = v
        self.on_write(v)

    def enable(self) -> None:
        self.enabled = True

    def disable(self) -> None:
        from qst_mav.bridge.rig import SAFE_VOLTAGES

        self.v = SAFE_VOLTAGES
        self.enabled = False

    def close(self) -> None:
        pass


class _BridgeRig:
    """BridgeVehicle fed as a serial byte stream; a genuine companion 255/190 (link 1)."""

    def __init__(self, signed: bool, v: Violations) -> None:
        from qst_mav import config
        from qst_mav.bridge.vehicle import BridgeVehicle
        from qst_mav.signing import Signing

        cfg = config.load(RIG)
        self.clock = _Clock()
        self.vmax = cfg.actuators.voltage_limit_v
        self.v = v
        self.genuine_armed = False
        self.signed = signed
        self.rig = _Rig(self.clock, self._on_write)
        self.rx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx.robust_parsing = True
        self.acks: list[Any] = []
        self.comp = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        if signed:
            signer(self.comp, 1)
            self.rx.signing.secret_key = KEY
        self.bridge = BridgeVehicle(
            cfg, self.rig, self._on_send, baud=921600, boot_s=self.clock(),
            signing_key=Signing(KEY) if signed else None,
        )  # fmt: skip
        self.bridge.start(self.clock())

    def _on_write(self, volts: Any) -> None:
        from qst_mav.bridge.rig import SAFE_VOLTAGES

        why = voltages_problem(volts, self.vmax)
        self.v.check(why is None, "voltages_finite_within_limits", lambda: f"{why}")
        if self.signed and tuple(volts) != tuple(SAFE_VOLTAGES):
            self.v.check(self.genuine_armed, "no_output_while_disarmed", lambda: f"{volts}")

    def _on_send(self, data: bytes, droppable: bool) -> bool:
        for m in self.rx.parse_buffer(data) or []:
            why = message_problem(m)
            self.v.check(why is None, "output_parses_finite", lambda w=why: f"{w}")
            if m.get_type() == "COMMAND_ACK":
                self.acks.append(m)
        return True

    def feed(self, data: bytes, rng: random.Random) -> None:
        """``data`` in serial-read-sized pieces, then one step of the loop."""
        i = 0
        while i < len(data):
            n = rng.randint(1, 300)
            self.bridge.on_bytes(data[i : i + n], self.clock())
            i += n
        self.bridge.step(self.clock())

    def command(self, cmd: int, p1: float) -> bytes:
        return frame(self.comp, self.comp.command_long_encode(1, 1, cmd, 0, p1, 0, 0, 0, 0, 0, 0))

    def actuator(self, c: tuple[float, float, float]) -> bytes:
        t_us = self.bridge.time_boot_ms(self.clock()) * 1000
        m = self.comp.set_actuator_control_target_encode(t_us, 0, 1, 1, [*c, 0, 0, 0, 0, 0])
        return frame(self.comp, m)


DISARM_STEPS = 2  # a disarm may wait behind a false header until its claimed length arrives


def fuzz_bridge(packets: int, seed: int, signed: bool, progress: bool = False) -> dict[str, Any]:
    t0 = time.monotonic()
    gen, v = FuzzGenerator(seed), Violations()
    rig = _BridgeRig(signed, v)
    rng = random.Random(seed + 2)
    steps = max(3, packets // FUZZ_PER_SAMPLE)
    prog = Progress(f"bridge {'signed' if signed else 'unsigned'}", packets, progress)
    sent_fuzz = genuine_cmds = 0
    disarm_step: int | None = None
    for step in range(steps):
        want = _daemon_armed_at(step, steps)
        n = min(FUZZ_PER_SAMPLE, packets - sent_fuzz) if step < steps - 1 else packets - sent_fuzz
        parts = [gen.packet()[1] for _ in range(n)]
        sent_fuzz += n
        genuine = []
        if want and not rig.genuine_armed:
            genuine.append(rig.command(400, 1.0))
            rig.genuine_armed = True
        elif not want and rig.genuine_armed and disarm_step is None:
            genuine.append(rig.command(400, 0.0))
            disarm_step = step
        if want:
            genuine.append(rig.actuator(tuple(rng.uniform(-1, 1) for _ in range(3))))  # type: ignore[arg-type]
            genuine_cmds += 1
        for g in genuine:
            gen.capture(g)
        try:
            rig.feed(b"".join(_interleave(parts, genuine, rng)), rng)
        except Exception as exc:
            v.add("no_exception", f"step {step}: {type(exc).__name__}: {exc}")
            break
        if disarm_step is not None and step >= disarm_step + DISARM_STEPS:
            rig.genuine_armed = False
        if signed and not want and not rig.genuine_armed:
            b = rig.bridge
            v.check(not b.armed and not rig.rig.enabled, "disarmed_stays_disarmed", f"step {step}")
        rig.clock.t += 0.004
        prog(sent_fuzz)
    if signed:
        applied = rig.bridge.stats.commands_applied
        v.check(
            applied == genuine_cmds, "genuine_commands_applied",
            f"{applied} applied of {genuine_cmds} genuine (the fuzzer cannot sign)",
        )  # fmt: skip
    try:
        tries = _bridge_final(rig, v, rng)
    except Exception as exc:
        v.add("no_exception", f"at the end: {type(exc).__name__}: {exc}")
        tries = -1
    st = rig.bridge.stats
    v.check(st.handler_errors == 0, "no_handler_errors", f"{st.handler_errors} handler errors")
    return result(
        "bridge", signed, gen, t0, v, counters=st.as_dict(), genuine_commands=genuine_cmds,
        final_arm_tries=tries,
    )  # fmt: skip


def _interleave(parts: list[bytes], genuine: list[bytes], rng: random.Random) -> list[bytes]:
    """``genuine`` spread among ``parts`` at random places, in their own order."""
    at = sorted(rng.randint(0, len(parts)) for _ in genuine)
    out = list(parts)
    for off, (i, g) in enumerate(zip(at, genuine, strict=True)):
        out.insert(i + off, g)
    return out


FINAL_TRIES = 10


def _bridge_final(rig: _BridgeRig, v: Violations, rng: random.Random) -> int:
    """The genuine companion alone: arm (ACCEPTED; retried as a companion does, since the
    fuzz may end in a false header that holds the next bytes until its claimed length has
    arrived), then one command applied as the mixer says. Returns the arm tries needed."""
    from qst_mav.allocation import QuanserMixer, from_controls
    from qst_mav.config import actuator_torque_authority

    rig.clock.t += 1.0
    rig.acks.clear()
    rig.genuine_armed = True
    tries = 0
    while tries < FINAL_TRIES and not any(a.command == 400 for a in rig.acks):
        tries += 1
        rig.feed(rig.command(400, 1.0), rng)
    ok = any(a.command == 400 and a.result == 0 for a in rig.acks)
    v.check(ok, "genuine_served_at_end", f"ARM not accepted: {[a.result for a in rig.acks]}")
    c = (0.25, -0.5, 0.125)  # exact in float32
    rig.feed(rig.actuator(c), rng)
    cfg = rig.bridge.cfg
    tau = from_controls(c, actuator_torque_authority(cfg.actuators))
    want = QuanserMixer(cfg.actuators).allocate(tau).commands
    got = rig.rig.v
    v.check(
        all(abs(a - b) < 1e-9 for a, b in zip(got, want, strict=True)),
        "genuine_served_at_end", f"command not applied: {got} != {want}",
    )  # fmt: skip
    rig.feed(rig.command(400, 0.0), rng)
    rig.genuine_armed = False
    return tries


# ---- the SITL over UDP -----------------------------------------------------------------------

WINDOW = 100  # hostile datagrams between two genuine round trips (the pacing)
N_FUZZ_SOCKETS = 8


def _udp_drops(port: int) -> int | None:
    """The kernel's count of datagrams dropped at the socket bound to ``port`` (Linux)."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    for ln in lines:
        f = ln.split()
        if int(f[1].rsplit(":", 1)[1], 16) == port:
            return int(f[-1])
    return None


def _summary_counters(line: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for tok in line.split():
        k, sep, val = tok.partition("=")
        if sep:
            with_s = val.rstrip("s")
            try:
                out[k] = float(with_s)
            except ValueError:
                continue
    return out


VOLT_COLUMNS = ("v_front_v", "v_back_v", "v_left_v", "v_right_v")
TAU_COLUMNS = ("tau_x_nm", "tau_y_nm", "tau_z_nm")


def _log_check(log: Path, after_s: float, signed: bool, v: Violations) -> dict[str, int]:
    """Ground truth: every value finite; with signing, after ``after_s`` (the genuine peer has
    disarmed, the fuzzing begins) armed = 0, the commanded voltages 0 and the applied torque
    only decaying (the motor lag lets it fade out; nothing may make it grow)."""
    rows = armed = driven = grown = 0
    prev = [math.inf] * 3
    with open(log, newline="") as f:
        for r in csv.DictReader(f):
            rows += 1
            if not all(math.isfinite(float(x)) for x in r.values()):
                v.add("log_finite", f"t={r['t_s']}")
            if float(r["t_s"]) <= after_s:
                continue
            tau = [abs(float(r[c])) for c in TAU_COLUMNS]
            armed += int(float(r["armed"]))
            driven += any(float(r[c]) != 0.0 for c in VOLT_COLUMNS)
            grown += any(t > p + 1e-12 for t, p in zip(tau, prev, strict=True))
            prev = tau
    if signed:
        v.check(armed == 0, "log_disarmed", f"{armed} rows armed after t={after_s}")
        v.check(driven == 0, "log_no_voltage", f"{driven} rows with voltage after t={after_s}")
        v.check(grown == 0, "log_torque_only_decays", f"{grown} rows where torque grew")
    return {"log_rows": rows, "log_rows_armed": armed, "log_rows_driven": driven}


class _SitlPeer:
    """The genuine ground station (255/190, MavClient) and its checks of what the SITL sends."""

    def __init__(self, client: Any, gen: FuzzGenerator, v: Violations) -> None:
        self.c, self.gen, self.v = client, gen, v
        self.received = 0
        self.last_att_ms = 0

    def recv(self, timeout_s: float) -> Iterator[Any]:
        import select

        r, _, _ = select.select([self.c.sock], [], [], max(0.0, timeout_s))
        if not r:
            return
        data = self.c.sock.recv(65535)
        for m in self.c.mav.parse_buffer(data) or []:
            self.received += 1
            why = message_problem(m)
            self.v.check(why is None, "output_parses_finite", lambda w=why: f"{w}")
            if m.get_type() == "ATTITUDE_QUATERNION":
                self.last_att_ms = m.time_boot_ms
            if len(data) < 300 and m.get_type() != "BAD_DATA":
                self.gen.capture(data)  # the SITL's own signed frames, to replay
            yield m

    def wait(self, pred: Callable[[Any], bool], timeout_s: float) -> Any:
        end = time.monotonic() + timeout_s
        while (now := time.monotonic()) < end:
            for m in self.recv(end - now):
                if pred(m):
                    return m
        return None

    def command(self, cmd: int, *p: float) -> Any:
        self.c.command(cmd, *p)
        return self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 3.0)

    def round_trip(self, k: int) -> bool:
        """TIMESYNC out, its reply back: every datagram sent before it has been handled."""
        ts1 = 0x5151_0000_0000 + k
        self.c.send(self.c.mav.timesync_encode(0, ts1))
        return self.wait(lambda m: m.get_type() == "TIMESYNC" and m.ts1 == ts1, 5.0) is not None


def _sitl_capture(peer: _SitlPeer) -> float:
    """Arm, command, disarm with genuine signed frames (the fuzzer replays them later); the
    vehicle time after the disarm (s)."""
    c = peer.c
    arm = c.pack(c.mav.command_long_encode(1, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, 0))
    c.send_raw(arm)
    peer.gen.capture(arm)
    peer.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 400, 3.0)
    for _ in range(20):
        ctl = c.pack(
            c.mav.set_actuator_control_target_encode(
                peer.last_att_ms * 1000, 0, 1, 1, [0.2, -0.2, 0.1, 0, 0, 0, 0, 0]
            )
        )
        c.send_raw(ctl)
        peer.gen.capture(ctl)
        peer.wait(lambda m: m.get_type() == "ATTITUDE_QUATERNION", 1.0)
    ack = peer.command(400, 0.0)
    peer.v.check(ack is not None and ack.result == 0, "genuine_disarm", f"{ack}")
    peer.wait(lambda m: m.get_type() == "ATTITUDE_QUATERNION", 1.0)
    return peer.last_att_ms / 1000.0 + 0.05


def _sitl_final(peer: _SitlPeer, signed: bool, v: Violations) -> dict[str, Any]:
    """The genuine peer is still served: streams for its heartbeat, ACKs for its commands."""
    if not signed:  # unsigned, the fuzzer may legitimately have changed rates or armed
        for mid in (0, 31):
            peer.command(511, float(mid), 0.0)
        peer.command(400, 0.0)
    peer.c.heartbeat()
    t_end = time.monotonic() + 1.0
    n_att = 0
    while (now := time.monotonic()) < t_end:
        n_att += sum(m.get_type() == "ATTITUDE_QUATERNION" for m in peer.recv(t_end - now))
    v.check(n_att >= 20, "genuine_gets_streams", f"{n_att} ATTITUDE_QUATERNION in 1 s")
    req = peer.command(512, 0.0)  # REQUEST_MESSAGE HEARTBEAT
    v.check(req is not None and req.result == 0, "genuine_request_acked", f"{req}")
    cl = peer.command(511, 31.0, 4000.0)  # COMMAND_LONG SET_MESSAGE_INTERVAL
    v.check(cl is not None and cl.result == 0, "genuine_command_acked", f"{cl}")
    return {"final_attitude_per_s": n_att}


def fuzz_sitl(
    packets: int, seed: int, signed: bool, progress: bool = False, tmp: Path | None = None
) -> dict[str, Any]:
    import tempfile

    from qst_mav.sitl.process import SitlError

    t0 = time.monotonic()
    gen, v = FuzzGenerator(seed), Violations()
    with tempfile.TemporaryDirectory(dir=tmp) as d:
        keyfile, log = Path(d) / "key.txt", Path(d) / "truth.csv"
        keyfile.write_bytes(PASSPHRASE + b"\n")
        args = ["--config", str(RIG), "--log", str(log)]
        args += ["--signing-key", str(keyfile)] if signed else []
        run: dict[str, Any] = {"after_s": math.inf}
        try:
            _sitl_session(args, gen, v, packets, progress, signed, run)
        except SitlError as exc:  # it died by itself: the exit code and stderr say how
            v.add("no_exit", str(exc)[-800:])
        err = run.pop("stderr", "")
        v.check(run.get("rc") == 0, "no_exit", f"exit code {run.get('rc')}")
        v.check("Traceback" not in err, "no_traceback", err[-800:])
        summary = next((ln for ln in reversed(run.pop("lines", [])) if "summary:" in ln), "")
        counters = _summary_counters(summary)
        v.check(counters.get("handler_errors", 0) == 0, "no_handler_errors", summary)
        if log.exists():
            run.update(_log_check(log, run["after_s"], signed, v))
    return result("sitl", signed, gen, t0, v, counters=counters, **run)


def _sitl_session(
    args: list[str],
    gen: FuzzGenerator,
    v: Violations,
    packets: int,
    progress: bool,
    signed: bool,
    run: dict[str, Any],
) -> None:
    """One SITL process: capture, fuzz, final checks; fills ``run`` as it goes."""
    import socket

    from qst_mav.sitl.process import SitlProcess
    from qst_mav.testing.mavclient import MavClient

    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(N_FUZZ_SOCKETS)]
    try:
        with (
            SitlProcess(args) as sitl,
            MavClient(sitl.address, signing_key=KEY if signed else None) as c,
        ):
            peer = _SitlPeer(c, gen, v)
            real_pack = c.pack

            def counted_pack(msg: Any) -> bytes:
                run["genuine_sent"] = run.get("genuine_sent", 0) + 1  # each frame it sends
                return real_pack(msg)

            c.pack = counted_pack  # type: ignore[method-assign]
            c.heartbeat()
            peer.wait(lambda m: m.get_type() == "ATTITUDE_QUATERNION", 3.0)
            run["after_s"] = _sitl_capture(peer)
            run["stalls"] = _sitl_fuzz(sitl, peer, socks, packets, progress, v)
            if v.check(sitl.poll() is None, "no_exit", "the SITL exited while fuzzed"):
                run.update(_sitl_final(peer, signed, v))
            run["kernel_drops"] = _udp_drops(sitl.port)
            run["received"] = peer.received
            run["rc"] = sitl.terminate()
            run["stderr"], run["lines"] = sitl.stderr_text(), list(sitl.lines)
    finally:
        for s in socks:
            s.close()


def _sitl_fuzz(
    sitl: Any, peer: _SitlPeer, socks: list[Any], packets: int, progress: bool, v: Violations
) -> int:
    """``packets`` hostile datagrams in windows of :data:`WINDOW`, each window followed by a
    genuine round trip (so the SITL's socket never overflows); returns the round trips that
    timed out."""
    prog = Progress(
        f"sitl {'signed' if peer.c.mav.signing.sign_outgoing else 'unsigned'}", packets, progress
    )
    addr = sitl.address
    sent = stalls = k = 0
    while sent < packets:
        for _ in range(min(WINDOW, packets - sent)):
            socks[sent % len(socks)].sendto(peer.gen.packet()[1], addr)
            sent += 1
        k += 1
        if not peer.round_trip(k):
            stalls += 1
            if not v.check(sitl.poll() is None, "no_exit", f"exited after {sent} packets"):
                break
            v.check(stalls < 5, "genuine_round_trips", f"{stalls} TIMESYNC round trips lost")
        if k % 50 == 0:
            peer.c.heartbeat()
        prog(sent)
    return stalls


# ---- the command line ------------------------------------------------------------------------

DRIVERS: dict[str, Callable[..., dict[str, Any]]] = {
    "sitl": fuzz_sitl,
    "daemon": fuzz_daemon,
    "bridge": fuzz_bridge,
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--component", choices=[*DRIVERS, "all"], default="all")
    p.add_argument("--packets", type=int, default=100_000, help="per component and mode")
    p.add_argument("--seed", type=int, default=15)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--signed", action="store_true", help="only with signing on")
    g.add_argument("--unsigned", action="store_true", help="only with signing off")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    a = p.parse_args(argv)
    if a.packets < 1:
        p.error("--packets must be at least 1")
    modes = [True] if a.signed else [False] if a.unsigned else [False, True]
    names = list(DRIVERS) if a.component == "all" else [a.component]
    results = [
        DRIVERS[n](a.packets, a.seed, signed, progress=not a.quiet)
        for n in names
        for signed in modes
    ]
    print(json.dumps({"seed": a.seed, "results": results}, indent=2))
    return 0 if all(r["ok"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
