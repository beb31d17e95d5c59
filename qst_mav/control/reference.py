"""Attitude references with analytic desired rates and accelerations.

A reference is any object with ``sample(t_s) -> RefSample``. ``RefSample`` carries the desired
attitude ``q_d`` (Hamilton, scalar first, FRD to NED like every quaternion in the project), the
desired body rates ``omega_d_rad_s`` and their time derivative ``omegadot_d_rad_s2``, both in
the *desired* body frame, so that ``qdot_d = 1/2 q_d * (0, omega_d)`` (eq 6 applied to q_d) and
``omega_d = 2 S(q_d)^T qdot_d`` (eq 20, with the paper's S(Q) read as S(Q_d)). They are exact
derivatives, never finite differences, so the eq 23 feed-forward ``J omegadot_d`` is clean.

References (all immutable, all defined for every t, before and after their events):

* :class:`Hold` a fixed attitude.
* :class:`Step` one attitude until ``t_step_s``, another after it (rates 0: a step is a jump).
* :class:`Sine` per-axis ZYX Euler-angle sinusoids ``A sin(2 pi f t + phase)`` applied on
  top of a base attitude, ``q_d = q_base * q(roll(t), pitch(t), yaw(t))``. The body rates come
  from the Euler-rate map ``omega = W(roll, pitch) * (roll', pitch', yaw')``, which is smooth
  everywhere (only its inverse is singular), and omegadot from its exact derivative.
* :class:`Sequence` timed attitudes joined by slerp with a minimum-jerk time law: between
  waypoints i and i+1, ``q_d = q_i * exp(sigma(tau) v / 2)`` with ``v`` the rotation vector of
  ``q_i^-1 q_{i+1}`` (shortest path), ``tau = (t - t_i) / (t_{i+1} - t_i)`` and
  ``sigma = 10 tau^3 - 15 tau^4 + 6 tau^5``; so ``omega_d = sigma' v``, ``omegadot_d = sigma''
  v`` (a fixed body axis), both zero at every waypoint. Held at the first and last waypoints
  outside the time range.

:func:`parse_reference` turns the command-line forms into one (see its docstring).
"""

from __future__ import annotations

import csv
import itertools
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from qst_mav import quat
from qst_mav.quat import Quat, Vec3
from qst_mav.records import fast_init

DEG = math.pi / 180.0
TWO_PI = 2.0 * math.pi
ZERO3: Vec3 = (0.0, 0.0, 0.0)
AXES = ("roll", "pitch", "yaw")


@fast_init
@dataclass(frozen=True, slots=True)
class RefSample:
    """Desired attitude, body rates (rad/s) and body accelerations (rad/s^2), desired frame."""

    q_d: Quat
    omega_d_rad_s: Vec3
    omegadot_d_rad_s2: Vec3


class Reference(Protocol):
    """Anything with ``sample(t_s) -> RefSample``."""

    def sample(self, t_s: float) -> RefSample: ...


def _unit(q: Iterable[float], what: str) -> Quat:
    t = tuple(float(x) for x in q)
    if len(t) != 4:
        raise ValueError(f"{what}: a quaternion needs 4 components (w, x, y, z), got {len(t)}")
    try:
        return quat.normalize((t[0], t[1], t[2], t[3]))
    except quat.QuaternionError as exc:
        raise ValueError(f"{what}: {exc}") from None


@dataclass(frozen=True, slots=True)
class Hold:
    """Hold one attitude: omega_d = omegadot_d = 0."""

    q: Quat = quat.IDENTITY
    # The one sample, made once (a RefSample is immutable; sample() runs every cycle).
    _ref: RefSample = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "q", _unit(self.q, "Hold"))
        object.__setattr__(self, "_ref", RefSample(self.q, ZERO3, ZERO3))

    def sample(self, t_s: float) -> RefSample:
        return self._ref


@dataclass(frozen=True, slots=True)
class Step:
    """``q_from`` before ``t_step_s``, ``q_to`` from then on (rates zero: a pure jump)."""

    q_to: Quat
    t_step_s: float = 0.0
    q_from: Quat = quat.IDENTITY

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_to", _unit(self.q_to, "Step q_to"))
        object.__setattr__(self, "q_from", _unit(self.q_from, "Step q_from"))
        if not math.isfinite(self.t_step_s):
            raise ValueError(f"Step: step time {self.t_step_s!r} is not finite")

    def sample(self, t_s: float) -> RefSample:
        return RefSample(self.q_to if t_s >= self.t_step_s else self.q_from, ZERO3, ZERO3)


def euler_accels_to_body(
    roll: float,
    pitch: float,
    droll: float,
    dpitch: float,
    dyaw: float,
    ddroll: float,
    ddpitch: float,
    ddyaw: float,
) -> Vec3:
    """Time derivative of :func:`euler_rates_to_body`: ``W eta'' + W' eta'`` (exact)."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    return (
        ddroll - cp * dpitch * dyaw - sp * ddyaw,
        -sr * droll * dpitch
        + cr * ddpitch
        + cr * cp * droll * dyaw
        - sr * sp * dpitch * dyaw
        + sr * cp * ddyaw,
        -cr * droll * dpitch
        - sr * ddpitch
        - sr * cp * droll * dyaw
        - cr * sp * dpitch * dyaw
        + cr * cp * ddyaw,
    )


@dataclass(frozen=True, slots=True)
class Sine:
    """Per-axis ZYX Euler sinusoids about ``base``: angle_i(t) = A_i sin(2 pi f_i t + phase_i).

    Amplitudes and phases in rad, frequencies in Hz, ordered (roll, pitch, yaw).
    """

    amplitude_rad: Vec3
    frequency_hz: Vec3
    phase_rad: Vec3 = ZERO3
    base: Quat = quat.IDENTITY

    def __post_init__(self) -> None:
        object.__setattr__(self, "base", _unit(self.base, "Sine base"))
        for name in ("amplitude_rad", "frequency_hz", "phase_rad"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                raise ValueError(f"Sine: {name} must be 3 finite numbers, got {v!r}")
        if any(f < 0.0 for f in self.frequency_hz):
            raise ValueError(f"Sine: frequencies must be >= 0 Hz, got {self.frequency_hz!r}")

    def angles(self, t_s: float) -> tuple[Vec3, Vec3, Vec3]:
        """(angles, rates, accelerations) of the three Euler angles at t_s."""
        a: list[float] = []
        da: list[float] = []
        dda: list[float] = []
        for amp, f, ph in zip(self.amplitude_rad, self.frequency_hz, self.phase_rad, strict=True):
            w = TWO_PI * f
            arg = w * t_s + ph
            s, c = math.sin(arg), math.cos(arg)
            a.append(amp * s)
            da.append(amp * w * c)
            dda.append(-amp * w * w * s)
        return (a[0], a[1], a[2]), (da[0], da[1], da[2]), (dda[0], dda[1], dda[2])

    def sample(self, t_s: float) -> RefSample:
        (r, p, y), (dr, dp, dy), (ddr, ddp, ddy) = self.angles(t_s)
        q_d = quat.mul(self.base, quat.from_euler(r, p, y))
        # q_base is constant and multiplies from the left, so the body rates of q_d are those
        # of the Euler-angle rotation alone.
        return RefSample(
            q_d,
            quat.euler_rates_to_body(r, p, dr, dp, dy),
            euler_accels_to_body(r, p, dr, dp, dy, ddr, ddp, ddy),
        )


def min_jerk(tau: float) -> tuple[float, float, float]:
    """Minimum-jerk time law on [0, 1]: (sigma, dsigma/dtau, d2sigma/dtau2)."""
    t2 = tau * tau
    t3 = t2 * tau
    sigma = t3 * (10.0 - 15.0 * tau + 6.0 * t2)
    dsigma = 30.0 * t2 * (1.0 - 2.0 * tau + t2)
    ddsigma = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2)
    return sigma, dsigma, ddsigma


@dataclass(frozen=True, slots=True)
class Sequence:
    """Timed attitudes joined by minimum-jerk slerp (see the module docstring).

    ``times_s`` strictly increasing; ``attitudes`` unit quaternions (normalized here; signs
    made consecutive so the output is continuous).
    """

    times_s: tuple[float, ...]
    attitudes: tuple[Quat, ...]
    _rotvecs: tuple[Vec3, ...] = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        times = tuple(float(t) for t in self.times_s)
        if len(times) == 0 or len(times) != len(self.attitudes):
            raise ValueError(
                f"Sequence: need as many times as attitudes (at least one), got {len(times)} "
                f"times and {len(self.attitudes)} attitudes"
            )
        for i, t in enumerate(times):
            if not math.isfinite(t):
                raise ValueError(f"Sequence: time {i} is not finite: {t!r}")
            if i and t <= times[i - 1]:
                raise ValueError(
                    f"Sequence: times must increase strictly; point {i} at {t} s follows "
                    f"{times[i - 1]} s"
                )
        qs: list[Quat] = []
        for i, q in enumerate(self.attitudes):
            u = _unit(q, f"Sequence point {i}")
            if qs and sum(a * b for a, b in zip(qs[-1], u, strict=True)) < 0.0:
                u = (-u[0], -u[1], -u[2], -u[3])
            qs.append(u)
        rotvecs = tuple(
            quat.to_rotvec(quat.mul(quat.conj(a), b)) for a, b in itertools.pairwise(qs)
        )
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "attitudes", tuple(qs))
        object.__setattr__(self, "_rotvecs", rotvecs)

    def sample(self, t_s: float) -> RefSample:
        times = self.times_s
        if t_s <= times[0]:
            return RefSample(self.attitudes[0], ZERO3, ZERO3)
        if t_s >= times[-1]:
            return RefSample(self.attitudes[-1], ZERO3, ZERO3)
        i = _segment(times, t_s)
        t0, t1 = times[i], times[i + 1]
        T = t1 - t0
        sigma, ds, dds = min_jerk((t_s - t0) / T)
        v = self._rotvecs[i]
        h = 0.5 * sigma
        q_d = quat.mul(self.attitudes[i], quat.exp((v[0] * h, v[1] * h, v[2] * h)))
        a = ds / T
        b = dds / (T * T)
        return RefSample(q_d, (a * v[0], a * v[1], a * v[2]), (b * v[0], b * v[1], b * v[2]))


def _segment(times: tuple[float, ...], t: float) -> int:
    """Index i with times[i] <= t < times[i+1] (bisection; times[0] < t < times[-1])."""
    lo, hi = 0, len(times) - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if times[mid] <= t:
            lo = mid
        else:
            hi = mid
    return lo


# ---- command-line forms ----------------------------------------------------------------------


def _floats(text: str, n_min: int, n_max: int, form: str) -> list[float]:
    parts = [p.strip() for p in text.split(",")] if text.strip() else []
    if not n_min <= len(parts) <= n_max:
        want = str(n_min) if n_min == n_max else f"{n_min} to {n_max}"
        raise ValueError(f"reference {form!r}: expected {want} comma-separated numbers")
    out = []
    for p in parts:
        try:
            x = float(p)
        except ValueError:
            raise ValueError(f"reference {form!r}: {p!r} is not a number") from None
        if not math.isfinite(x):
            raise ValueError(f"reference {form!r}: {p!r} is not a finite number")
        out.append(x)
    return out


def _euler_deg(r: float, p: float, y: float) -> Quat:
    return quat.from_euler(r * DEG, p * DEG, y * DEG)


def load_sequence(path: str | Path) -> Sequence:
    """A :class:`Sequence` from a CSV or TOML file of timed attitudes.

    CSV (``.csv``): a header row, then one row per waypoint; the columns are ``t_s`` and either
    ``roll_deg,pitch_deg,yaw_deg`` (ZYX) or ``q_w,q_x,q_y,q_z``. Lines starting with ``#`` are
    comments. TOML (``.toml``): an array of tables ``[[point]]`` each with ``t_s`` and either
    ``roll_deg``, ``pitch_deg``, ``yaw_deg`` or ``q = [w, x, y, z]``.
    """
    p = Path(path)
    times: list[float] = []
    qs: list[Quat] = []
    for i, row in enumerate(_read_rows(p)):
        t, q = _waypoint(row, f"reference file {p}: point {i + 1}")
        times.append(t)
        qs.append(q)
    try:
        return Sequence(tuple(times), tuple(qs))
    except ValueError as exc:
        raise ValueError(f"reference file {p}: {exc}") from None


def _read_rows(p: Path) -> list[dict[str, object]]:
    """The waypoint rows of a reference file (load_sequence's formats), as dicts."""
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"reference file {p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"reference file {p}: not UTF-8 text at byte offset {exc.start}") from None
    if p.suffix.lower() == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"reference file {p}: not valid TOML: {exc}") from None
        pts = data.get("point")
        if not isinstance(pts, list) or not pts:
            raise ValueError(f"reference file {p}: expected an array of tables [[point]]")
        return [dict(x) if isinstance(x, dict) else {} for x in pts]
    if p.suffix.lower() == ".csv":
        lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
        rows = [dict(r) for r in csv.DictReader(lines)]
        if not rows:
            raise ValueError(f"reference file {p}: no data rows under the header")
        return rows
    raise ValueError(f"reference file {p}: expected a .csv or .toml file")


def _waypoint(row: dict[str, object], where: str) -> tuple[float, Quat]:
    """One row's (t_s, attitude); ValueError naming ``where`` for a missing or bad field."""

    def num(key: str) -> float:
        v = row.get(key)
        if v is None or v == "":
            raise ValueError(f"{where}: missing {key!r}")
        try:
            x = float(v)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise ValueError(f"{where}: {key} = {v!r} is not a number") from None
        if not math.isfinite(x):
            raise ValueError(f"{where}: {key} = {v!r} is not finite")
        return x

    t = num("t_s")
    if "q" in row:
        qv = row["q"]
        if not isinstance(qv, list) or len(qv) != 4:
            raise ValueError(f"{where}: q must be an array of 4 numbers [w, x, y, z]")
        return t, _unit(qv, where)
    if "q_w" in row:
        return t, _unit((num("q_w"), num("q_x"), num("q_y"), num("q_z")), where)
    if "roll_deg" in row:
        return t, _euler_deg(num("roll_deg"), num("pitch_deg"), num("yaw_deg"))
    raise ValueError(f"{where}: give roll_deg, pitch_deg, yaw_deg or a quaternion")


def parse_reference(spec: str, default_sine: Sine | None = None) -> Reference:
    """A reference from its command-line form.

    * ``hold`` holds level with yaw 0 (the identity), *not* the attitude at start: a reference
      here is a pure function of time and knows nothing of the vehicle. ``hold:r,p,y`` holds
      the ZYX attitude (deg).
    * ``step:r,p,y[,t_s]`` steps from level to the ZYX attitude (deg) at ``t_s`` (default 0).
    * ``sine:AXIS,AMP_DEG,FREQ_HZ[,PHASE_DEG]`` one axis (roll, pitch or yaw) about level;
      ``sine`` alone is ``default_sine`` (from a config, the paper's tracking experiment on
      all three axes: :func:`qst_mav.control.factory.reference_from_config`).
    * ``file:PATH`` a :class:`Sequence` from CSV or TOML, see :func:`load_sequence`.

    A bad spec raises ValueError naming the problem.
    """
    s = spec.strip()
    kind, sep, rest = s.partition(":")
    kind = kind.strip().lower()
    if kind == "hold":
        if not sep:
            return Hold(quat.IDENTITY)
        r, p, y = _floats(rest, 3, 3, "hold:r,p,y")
        return Hold(_euler_deg(r, p, y))
    if kind == "step":
        v = _floats(rest, 3, 4, "step:r,p,y[,t_s]")
        return Step(_euler_deg(v[0], v[1], v[2]), v[3] if len(v) == 4 else 0.0)
    if kind == "sine":
        if not sep:
            if default_sine is None:
                raise ValueError("reference 'sine' without arguments needs a config")
            return default_sine
        parts = [x.strip() for x in rest.split(",")]
        axis = parts[0].lower()
        if axis not in AXES:
            raise ValueError(
                f"reference 'sine:{rest}': axis {parts[0]!r} is not one of roll, pitch, yaw"
            )
        v = _floats(",".join(parts[1:]), 2, 3, "sine:AXIS,AMP_DEG,FREQ_HZ[,PHASE_DEG]")
        if v[1] < 0.0:
            raise ValueError(f"reference 'sine:{rest}': frequency {v[1]} Hz is negative")
        i = AXES.index(axis)
        amp = [0.0, 0.0, 0.0]
        freq = [0.0, 0.0, 0.0]
        ph = [0.0, 0.0, 0.0]
        amp[i], freq[i] = v[0] * DEG, v[1]
        if len(v) == 3:
            ph[i] = v[2] * DEG
        return Sine((amp[0], amp[1], amp[2]), (freq[0], freq[1], freq[2]), (ph[0], ph[1], ph[2]))
    if kind == "file":
        if not rest.strip():
            raise ValueError("reference 'file:PATH': the path is missing")
        return load_sequence(rest.strip())
    raise ValueError(
        f"unknown reference {spec!r}: expected hold, hold:r,p,y, step:r,p,y[,t_s], "
        "sine, sine:AXIS,AMP_DEG,FREQ_HZ[,PHASE_DEG] or file:PATH"
    )
