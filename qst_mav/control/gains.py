"""Gain analysis of the super-twisting law (eq 25-43) and ``qst-mav gains CONFIG``.

Per axis, the closed-loop sliding dynamics (eq 25-28) with ``x1 = s``, ``x2 = mu``::

    x1' = -k1 |x1|^(1/2) sign(x1) + x2,     x2' = -k2 sign(x1) + rho,    |rho| <= h_max (eq 35)

Lyapunov function (eq 29-32, Moreno and Osorio 2008)::

    V = zeta^T P zeta,  zeta = (|x1|^(1/2) sign(x1), x2),  P = 1/2 [[4 k2 + k1^2, -k1], [-k1, 2]]

Eq 34: ``V' = -|x1|^(-1/2) zeta^T Q zeta + rho q2^T zeta`` with ``Q = k1/2 [[2 k2 + k1^2, -k1],
[-k1, 1]]`` and ``q2^T = (-k1, 2)`` (the paper's R). How eq 37 is read: the paper prints Q-bar
non-symmetric (upper right ``-k1``, lower left ``-(k1 + 2 h_max / k1)``), which cannot be what
the bound means: a quadratic form only sees the symmetric part, and that would have ``-(k1 +
h_max / k1)`` off the diagonal. Redoing the step: since ``rho q2^T zeta = |x1|^(-1/2) rho
|zeta1| q2^T zeta`` and ``|rho| |zeta1| |q2^T zeta| <= h_max (k1 zeta1^2 + 2 |zeta1| |zeta2|)``,

    V' <= -|x1|^(-1/2) |zeta|^T Qbar |zeta|,
    Qbar = k1/2 [[2 k2 + k1^2 - 2 h_max, -(k1 + 2 h_max / k1)], [-(k1 + 2 h_max / k1), 1]]

i.e. the printed matrix with its lower-left entry in both off-diagonal places (Moreno and
Osorio's form, for a perturbation entering x2' with a constant bound). That is what this module
uses. ``Qbar > 0`` iff k1 > 0 (eq 38) and ``det > 0``, which works out to::

    k2 > 3 h_max + 2 h_max^2 / k1^2                                           (eq 39, exact)

so the largest perturbation bound the gains tolerate is
``h_max_tolerated = k1^2 (sqrt(9 + 8 k2 / k1^2) - 3) / 4``. The paper's printed eq 39, ``k2 >
h_max ||R|| / (k1^2 / 2)``, is a much weaker condition (it is not the positivity of any of the
matrices above); it is shown in the table for comparison but does not decide
``conditions_hold``.

Then (eq 40-43) ``V' <= -gamma V^(1/2)`` with ``gamma = lambda_min(P)^(1/2) lambda_min(Qbar) /
lambda_max(P)`` and the finite convergence time bound ``T_r = 2 V(x0)^(1/2) / gamma``. The
bound is honest but very conservative for the paper's gains (k1^2 >> k2 makes P ill
conditioned): years, where a simulation converges in a fraction of a second.

Initial state for T_r. Default: the config's ``experiment.initial_attitude`` at rest with a
level goal, so ``s0 = lambda * vec(q0)`` (multiplicative error with the identity as q_d,
shortest path), and ``x2_0 = 0`` (the integral term starts at 0 and there is no disturbance at
t = 0). ``--s0`` and ``--x2`` override, per axis.

``--design`` designs gains instead of analysing them: :mod:`qst_mav.control.design`.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from qst_mav import quat

if TYPE_CHECKING:
    from qst_mav.config import Config

AXES = ("roll", "pitch", "yaw")
Mat2 = tuple[float, float, float]  # symmetric [[a, b], [b, c]]


def _eig2(m: Mat2) -> tuple[float, float]:
    """(lambda_min, lambda_max) of the symmetric 2x2 [[a, b], [b, c]], without cancellation."""
    a, b, c = m
    mean = 0.5 * (a + c)
    r = math.hypot(0.5 * (a - c), b)
    hi = mean + r
    det = a * c - b * b
    lo = det / hi if hi > 0.0 else mean - r
    return lo, hi


def p_matrix(k1: float, k2: float) -> Mat2:
    """P of eq 32."""
    return (0.5 * (4.0 * k2 + k1 * k1), -0.5 * k1, 1.0)


def qbar_matrix(k1: float, k2: float, h_max: float) -> Mat2:
    """Qbar of eq 37, read symmetric as in Moreno and Osorio 2008 (module docstring)."""
    f = 0.5 * k1
    return (f * (2.0 * k2 + k1 * k1 - 2.0 * h_max), -f * (k1 + 2.0 * h_max / k1), f)


def conditions_hold(k1: float, k2: float, h_max: float) -> bool:
    """Eq 38-39 in the exact form: k1 > 0 and Qbar > 0, i.e. k2 > 3 h + 2 h^2 / k1^2."""
    return k1 > 0.0 and k2 > 3.0 * h_max + 2.0 * h_max * h_max / (k1 * k1)


def paper_eq39_as_printed(k1: float, k2: float, h_max: float) -> bool:
    """The paper's eq 39 exactly as printed: ``k2 > h_max ||R|| / (k1^2 / 2)``, R = (-k1, 2)."""
    return k2 > h_max * math.hypot(k1, 2.0) / (0.5 * k1 * k1)


def h_max_tolerated(k1: float, k2: float) -> float:
    """Largest h_max with Qbar >= 0: the positive root of ``2 h^2 / k1^2 + 3 h - k2 = 0``."""
    k1s = k1 * k1
    # k1^2 (sqrt(9 + 8 k2 / k1^2) - 3) / 4, written without cancellation
    return 2.0 * k2 / (3.0 + math.sqrt(9.0 + 8.0 * k2 / k1s))


def lyapunov_v(x1: float, x2: float, k1: float, k2: float) -> float:
    """V of eq 29."""
    phi = math.sqrt(abs(x1)) * math.copysign(1.0, x1) if x1 else 0.0
    return 2.0 * k2 * abs(x1) + 0.5 * x2 * x2 + 0.5 * (k1 * phi - x2) ** 2


def gamma(k1: float, k2: float, h_max: float) -> float | None:
    """Decay rate of eq 42, or None when Qbar is not positive definite."""
    if not conditions_hold(k1, k2, h_max):
        return None
    p_lo, p_hi = _eig2(p_matrix(k1, k2))
    q_lo, _ = _eig2(qbar_matrix(k1, k2, h_max))
    if q_lo <= 0.0:
        return None
    return math.sqrt(p_lo) * q_lo / p_hi


def convergence_time_bound(
    x1: float, x2: float, k1: float, k2: float, h_max: float
) -> float | None:
    """T_r of eq 43, ``2 V(x0)^(1/2) / gamma`` (s), or None when the conditions fail."""
    g = gamma(k1, k2, h_max)
    if g is None:
        return None
    return 2.0 * math.sqrt(lyapunov_v(x1, x2, k1, k2)) / g


@dataclass(frozen=True)
class AxisGains:
    axis: str
    lambda_: float
    k1: float
    k2: float
    h_max: float
    conditions_hold: bool
    paper_eq39_as_printed: bool
    h_max_tolerated: float
    gamma: float | None
    s0: float
    x2_0: float
    T_r_s: float | None

    def to_json(self) -> dict[str, Any]:
        """The schema of ``qst-mav gains --json`` (exactly these keys)."""
        return {
            "axis": self.axis,
            "lambda": self.lambda_,
            "k1": self.k1,
            "k2": self.k2,
            "h_max": self.h_max,
            "conditions_hold": self.conditions_hold,
            "h_max_tolerated": self.h_max_tolerated,
            "gamma": self.gamma,
            "T_r_s": self.T_r_s,
        }


def default_s0(cfg: Config) -> tuple[float, float, float]:
    """s at t = 0 from the config's experiment start at rest, level goal: lambda * vec(q0)."""
    q0 = quat.canonical(quat.normalize(cfg.experiment.initial_attitude))
    lam = cfg.controller.lambda_
    return (lam[0] * q0[1], lam[1] * q0[2], lam[2] * q0[3])


def analyze(
    cfg: Config,
    s0: tuple[float, float, float] | None = None,
    x2_0: tuple[float, float, float] | None = None,
    h_max: tuple[float, float, float] | None = None,
) -> list[AxisGains]:
    """Per-axis eq 38-43 for the config's gains and ``controller.perturbation_bound``."""
    c = cfg.controller
    s = default_s0(cfg) if s0 is None else s0
    x2 = (0.0, 0.0, 0.0) if x2_0 is None else x2_0
    hm = c.perturbation_bound if h_max is None else h_max
    out = []
    for i, name in enumerate(AXES):
        k1, k2 = c.k1[i], c.k2[i]
        out.append(
            AxisGains(
                axis=name,
                lambda_=c.lambda_[i],
                k1=k1,
                k2=k2,
                h_max=hm[i],
                conditions_hold=conditions_hold(k1, k2, hm[i]),
                paper_eq39_as_printed=paper_eq39_as_printed(k1, k2, hm[i]),
                h_max_tolerated=h_max_tolerated(k1, k2),
                gamma=gamma(k1, k2, hm[i]),
                s0=s[i],
                x2_0=x2[i],
                T_r_s=convergence_time_bound(s[i], x2[i], k1, k2, hm[i]),
            )
        )
    return out


# ---- command line ----------------------------------------------------------------------------


TRIPLE_MAX = 1e12  # largest |value| of --s0, --x2, --h-max


def _triple(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected 3 comma-separated numbers, got {text!r}")
    try:
        v = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number in {text!r}") from None
    if not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"non-finite number in {text!r}")
    if any(abs(x) > TRIPLE_MAX for x in v):
        # Beyond this V (eq 29) and T_r (eq 43) overflow to infinity: no bound to show.
        raise argparse.ArgumentTypeError(f"{text!r}: each value must be within +-{TRIPLE_MAX:g}")
    return (v[0], v[1], v[2])


def _nonneg_triple(text: str) -> tuple[float, float, float]:
    v = _triple(text)
    if any(x < 0 for x in v):
        raise argparse.ArgumentTypeError(f"h_max must be >= 0, got {text!r}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", metavar="CONFIG", help="TOML configuration file")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument(
        "--s0",
        type=_triple,
        metavar="R,P,Y",
        help="initial sliding variable per axis, rad/s (default: lambda * vec(q0) from the "
        "config's experiment.initial_attitude at rest, level goal)",
    )
    p.add_argument(
        "--x2", type=_triple, metavar="R,P,Y", help="initial mu = x2 per axis (default 0)"
    )
    d = p.add_argument_group("design (qst_mav.control.design)")
    d.add_argument(
        "--design", action="store_true", help="design lambda, k1..k4 instead of analysing"
    )
    d.add_argument("--settling-s", type=float, metavar="S", help="settling time (2 %%), s")
    d.add_argument(
        "--disturbance-bound",
        type=float,
        metavar="L",
        help="bound on the perturbation's slope, rad/s^3 (eq 35)",
    )
    d.add_argument(
        "--link-delay-s",
        type=float,
        default=0.030,
        metavar="T",
        help="round-trip link delay the design keeps its phase margin with (default 0.030)",
    )
    d.add_argument(
        "--surface-accel-fraction",
        type=float,
        metavar="B",
        help="design for the limited surface, braking at B x the authority far from the goal",
    )
    d.add_argument("--out", metavar="FILE", help="write the designed config here (else print)")
    p.add_argument(
        "--h-max",
        type=_nonneg_triple,
        metavar="R,P,Y",
        help="perturbation bound per axis, rad/s^3 (default: controller.perturbation_bound)",
    )


def _fmt(x: float | None, spec: str = ".4g") -> str:
    return "n/a" if x is None else format(x, spec)


def run(args: argparse.Namespace) -> int:
    from qst_mav import config

    cfg = config.load(args.config)
    if args.design:
        from qst_mav.control import design_cli

        return design_cli.run(cfg, args)
    rows = analyze(cfg, args.s0, args.x2, args.h_max)
    if args.json:
        print(json.dumps({"axes": [r.to_json() for r in rows]}, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"super-twisting gains of {cfg.source} (eq 38-43)")
    t.add_column("quantity")
    for r in rows:
        t.add_column(r.axis, justify="right")

    def yes(ok: bool) -> str:
        return "[green]yes[/]" if ok else "[red]no[/]"

    table_rows: list[tuple[str, list[str]]] = [
        ("lambda (1/s)", [_fmt(r.lambda_) for r in rows]),
        ("k1", [_fmt(r.k1) for r in rows]),
        ("k2", [_fmt(r.k2) for r in rows]),
        ("h_max (rad/s^3)", [_fmt(r.h_max) for r in rows]),
        ("eq 38-39 hold (Qbar > 0)", [yes(r.conditions_hold) for r in rows]),
        ("eq 39 as printed", [yes(r.paper_eq39_as_printed) for r in rows]),
        ("largest h_max tolerated", [_fmt(r.h_max_tolerated) for r in rows]),
        ("gamma (eq 42)", [_fmt(r.gamma) for r in rows]),
        ("initial s (rad/s)", [_fmt(r.s0) for r in rows]),
        ("initial x2 = mu", [_fmt(r.x2_0) for r in rows]),
        ("T_r bound (eq 43, s)", [_fmt(r.T_r_s) for r in rows]),
    ]
    for name, cells in table_rows:
        t.add_row(name, *cells)
    con = Console()
    con.print(t)
    con.print(
        "eq 38-39 are checked as Qbar(h_max) > 0 with eq 37 read symmetric (Moreno & Osorio "
        "2008), i.e. k2 > 3 h_max + 2 h_max^2 / k1^2; h_max bounds the slope of the "
        "perturbation in eq 25-26. Details: pydoc qst_mav.control.gains"
    )
    if cfg.controller.kind not in ("sta", "euler-sta"):
        con.print(
            f"note: this file flies controller.kind = {cfg.controller.kind!r}; the table is "
            "of its \\[controller] super-twisting gains, not of the law it flies"
        )
    return 0
