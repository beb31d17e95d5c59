"""``qst-mav bench controller``: cost of one controller update, and the chattering comparison.

Timing: ``update`` on a sequence of 1,000 precomputed (q, omega, reference) states from a
tracking run (so every branch sees realistic numbers), for each error formulation and
discretization, for the Euler baseline and for the other ``controller.kind`` laws; best of 5
repeats, in microseconds per call. The reference's own ``sample`` is timed separately.

Then (unless ``--no-chatter``) the steady-state torque total variation (sum |delta tau|
over the last 4 s of a 12 s run) of the explicit and the implicit law at 1 kHz with the
paper's Table II gains, rig inertia, multiplicative error, from the paper's initial attitude
to level, on an ideal rigid body (semi-implicit Euler at 1 ms); with free-body (2 N m) and
with the rig's torque limits.
"""

from __future__ import annotations

import argparse
import json
import math
import timeit
from typing import Any

from qst_mav import quat
from qst_mav.control.euler_baseline import EulerSuperTwistingController
from qst_mav.control.reference import Hold, RefSample, Sine
from qst_mav.control.supertwisting import SuperTwistingController
from qst_mav.types import Vec3

J_RIG = (0.0552, 0.0552, 0.110)
LAM, K1, K2 = (2.0, 2.0, 1.5), (200.0, 200.0, 150.0), (40.0, 50.0, 20.0)  # Table II
RIG_LIMITS = (1.1225, 1.1225, 0.3456)
PAPER_Q0 = quat.normalize((0.96, 0.2, 0.2, -0.1))


def _step_body(q: quat.Quat, w: Vec3, tau: Vec3, h: float) -> tuple[quat.Quat, Vec3]:
    """One 1 ms step of ``J omegadot = tau - omega x J omega``, q integrated exactly at omega."""
    J = J_RIG
    g = quat.cross(w, (J[0] * w[0], J[1] * w[1], J[2] * w[2]))
    w2 = (
        w[0] + h * (tau[0] - g[0]) / J[0],
        w[1] + h * (tau[1] - g[1]) / J[1],
        w[2] + h * (tau[2] - g[2]) / J[2],
    )
    return quat.normalize(quat.integrate(q, w2, h)), w2


def _states(n: int) -> list[tuple[quat.Quat, Vec3, RefSample]]:
    """States of a tracking run near the reference (a 0.3 rad error decaying)."""
    ref = Sine((0.3, 0.2, 0.4), (0.4, 0.3, 0.2), (0.0, 0.5, 1.0))
    c = SuperTwistingController(J_RIG, LAM, K1, K2, torque_limit_nm=(2.0, 2.0, 2.0))
    q, w = quat.from_euler(0.3, -0.2, 0.1), (0.0, 0.0, 0.0)
    out = []
    for k in range(n):
        r = ref.sample(k * 1e-3)
        out.append((q, w, r))
        tau, _ = c.update(q, w, r, 1e-3)
        q, w = _step_body(q, w, tau, 1e-3)
    return out


def _baselines() -> list[tuple[str, Any]]:
    """The other ``controller.kind`` laws with the gains of their shipped rig configs."""
    from qst_mav import config
    from qst_mav.configfile import shipped_config
    from qst_mav.control.factory import controller_from_config

    return [
        (f"{kind} (rig config)", controller_from_config(config.load(path)))
        for kind, name in (
            ("px4-cascade", "px4_cascade"),
            ("lqr", "lqr"),
            ("geometric", "geometric"),
        )
        for path in (shipped_config(f"quanser_3dof_{name}"),)
    ]


def _designed() -> list[tuple[str, Any]]:
    """The designed rig config's law (proper), with and without the decoupled sliding."""
    from qst_mav import config, configfile
    from qst_mav.configfile import shipped_config
    from qst_mav.control.factory import controller_from_config

    raw = configfile.read_raw(shipped_config("quanser_3dof_designed"))
    out = []
    for dec in (False, True):
        cfg = config.load_dict(configfile.edit(raw, {"controller.decoupled": dec}), "designed")
        out.append((f"sta designed (rig config, decoupled {dec})", controller_from_config(cfg)))
    return out


def time_updates(number: int) -> list[dict[str, Any]]:
    states = _states(1000)
    rows: list[dict[str, Any]] = []
    variants: list[tuple[str, Any]] = []
    for err in ("multiplicative", "paper"):
        for disc in ("implicit", "explicit", "proper"):
            variants.append(
                (
                    f"quaternion {err} {disc}",
                    SuperTwistingController(
                        J_RIG,
                        LAM,
                        K1,
                        K2,
                        torque_limit_nm=RIG_LIMITS,
                        error=err,
                        discretization=disc,
                    ),
                )
            )
    variants.append(
        (
            "euler baseline implicit",
            EulerSuperTwistingController(J_RIG, LAM, K1, K2, torque_limit_nm=RIG_LIMITS),
        )
    )
    variants += _designed() + _baselines()
    for name, ctrl in variants:

        def loop(ctrl: Any = ctrl) -> None:
            for q, w, r in states:
                ctrl.update(q, w, r, 1e-3)

        reps = max(1, number // len(states))
        best = min(timeit.repeat(loop, number=reps, repeat=5)) / (reps * len(states))
        rows.append({"variant": name, "update_us": best * 1e6})
    ref = Sine((0.3, 0.2, 0.4), (0.4, 0.3, 0.2))
    best = min(timeit.repeat(lambda: ref.sample(1.234), number=number, repeat=5)) / number
    rows.append({"variant": "Sine.sample (reference)", "update_us": best * 1e6})
    return rows


def chatter(limits: Vec3, t_end: float = 12.0, tail_s: float = 4.0) -> dict[str, float]:
    out: dict[str, float] = {}
    for disc in ("explicit", "implicit"):
        c = SuperTwistingController(J_RIG, LAM, K1, K2, torque_limit_nm=limits, discretization=disc)
        q, w = PAPER_Q0, (0.0, 0.0, 0.0)
        ref = Hold()
        tv = 0.0
        prev: Vec3 | None = None
        n = round(t_end / 1e-3)
        err = math.nan
        for k in range(n):
            tau, st = c.update(q, w, ref.sample(k * 1e-3), 1e-3)
            if k * 1e-3 >= t_end - tail_s and prev is not None:
                tv += abs(tau[0] - prev[0]) + abs(tau[1] - prev[1]) + abs(tau[2] - prev[2])
            prev = tau
            err = st.error_deg
            q, w = _step_body(q, w, tau, 1e-3)
        out[f"{disc}_tv_nm"] = tv
        out[f"{disc}_final_error_deg"] = err
    out["ratio"] = (
        out["explicit_tv_nm"] / out["implicit_tv_nm"] if out["implicit_tv_nm"] else math.inf
    )
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--number", type=int, default=20000, help="update calls per timing repeat")
    p.add_argument(
        "--no-chatter", action="store_true", help="skip the chattering comparison (about 1 s)"
    )
    p.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.number <= 10**9:
        raise SystemExit(f"qst-mav bench controller: --number must be 1..1e9, got {args.number}")
    result: dict[str, Any] = {"timing": time_updates(args.number)}
    if not args.no_chatter:
        result["chatter"] = {
            "free_2nm": chatter((2.0, 2.0, 2.0)),
            "rig_limits": chatter(RIG_LIMITS),
        }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{'variant':<36} {'us per call':>12}")
    for r in result["timing"]:
        print(f"{r['variant']:<36} {r['update_us']:>12.2f}")
    for name, c in result.get("chatter", {}).items():
        print(
            f"chatter ({name}): sum|dtau| last 4 s explicit {c['explicit_tv_nm']:.4g} N m, "
            f"implicit {c['implicit_tv_nm']:.3g} N m, ratio {c['ratio']:.3g}; final error "
            f"explicit {c['explicit_final_error_deg']:.3g} deg, implicit "
            f"{c['implicit_final_error_deg']:.3g} deg"
        )
    return 0
