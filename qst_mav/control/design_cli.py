"""``qst-mav gains CONFIG --design --settling-s S --disturbance-bound L [--out FILE]``.

Runs :func:`qst_mav.control.design.design` on CONFIG's rig (inertia, torque authority, start
attitude) and prints, or writes to FILE, CONFIG with the designed ``[controller]`` gains, the
proper discretization and ``perturbation_bound = L``, under a header that says it was made
by the designer, from what, and what it predicts. It also sets the multiplicative error with
decoupled sliding (:mod:`qst_mav.control.supertwisting`), which the designed gains are
measured with (docs/COMPARISON.md). A target the authority cannot meet is a
one-line error (exit 2).
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path
from typing import Any

from qst_mav.config import Config
from qst_mav.control import design


def _r(v: tuple[float, ...]) -> list[float]:
    return [float(f"{x:.4g}") for x in v]


def changes_of(d: design.Design, bound: float, beta: float | None = None) -> dict[str, Any]:
    """The [controller] keys the design sets (values rounded to 4 significant digits)."""
    surface: dict[str, Any] = {"controller.surface": "linear"}
    if beta is not None:
        surface = {"controller.surface": "limited", "controller.surface_accel_fraction": beta}
    return {
        **surface,
        "controller.kind": "sta",
        "controller.discretization": "proper",
        "controller.error": "multiplicative",
        "controller.decoupled": True,
        "controller.anti_windup": True,
        "controller.lambda": _r(d.lambda_),
        "controller.k1": _r(d.k1),
        "controller.k2": _r(d.k2),
        "controller.k3": _r(d.k3),
        "controller.k4": _r(d.k4),
        "controller.perturbation_bound": [bound] * 3,
        "controller.perturbation_filter_s": float(f"{d.perturbation_filter_s:.4g}"),
    }


def _lambda_rule(d: design.Design, beta: float | None) -> list[str]:
    if beta is None:
        auth = ", ".join(f"{x:.3g}" for x in d.lambda_auth)
        return [
            "# experiment.initial_attitude within the torque authority (reaching at the limit, "
            "then",
            f"# exp(-lambda t / 2)), and at most lambda_auth ({auth}), where the surface asks "
            f"for {design.BETA:.0%}",
            "# of the authority;",
        ]
    return [
        "# experiment.initial_attitude on the limited surface (reaching at the limit, the "
        f"braking curve at {beta:g} x",
        "# the authority, then exp(-lambda t / 2) from theta_lin = 4 D / lambda^2); no "
        "lambda_auth cap",
    ]


def header(
    source: str,
    settling_s: float,
    bound: float,
    d: design.Design,
    link_delay_s: float,
    beta: float | None = None,
) -> str:
    pred = ", ".join(f"{x:.2f}" for x in d.predicted_settling_s)
    flag = "" if beta is None else f" --surface-accel-fraction {beta:g}"
    return "\n".join(
        [
            "# Produced by the gain designer (qst_mav/control/design.py):",
            f"#   qst-mav gains {source} --design --settling-s {settling_s:g} "
            f"--disturbance-bound {bound:g} --link-delay-s {link_delay_s:g}{flag}",
            "# Rules (pydoc qst_mav.control.design): lambda the smallest that settles (2 %) in "
            "S from",
            *_lambda_rule(d, beta),
            "# k3 = lambda; k4 the largest (up to (k3 / (2 "
            f"{design.ZETA_MIN}))^2) keeping a {design.PM_MIN_DEG:g} deg phase margin",
            f"# with a {link_delay_s * 1e3:g} ms round trip, the motor lag and h / 2, "
            "times J_min / J;",
            "# k1 the one whose describing-function gain at the rate noise "
            f"({design.RATE_NOISE_RAD_S} rad/s) added to k3",
            "# gives that loop its largest margin,",
            f"# at most 2 lambda sqrt({design.RATE_NOISE_RAD_S}); "
            f"k2 = {design.K2_MARGIN} (3 L + 2 L^2 / k1^2), eq 38-39 exact;",
            f"# perturbation_filter_s = T_m + h / 2 = {d.perturbation_filter_s * 1e3:.3g} ms "
            "(eq P3f);",
            "# decoupled sliding, sigma = (I + [e_q x] / eta) s: the axes' error kinematics "
            "decoupled off",
            "# the surface (pydoc qst_mav.control.supertwisting)"
            + (" in their s part; the limited surface's" if beta else "."),
            *(["# e_q x phi(e_q) term remains."] if beta else []),
            f"# Predicted settling per axis (roll, pitch, yaw): {pred} s.",
            "",
        ]
    )


def render(
    cfg: Config,
    settling_s: float,
    bound: float,
    link_delay_s: float = design.LINK_DELAY_S,
    beta: float | None = None,
) -> str:
    """The designed configuration's TOML text (DesignError for a target beyond reach)."""
    from qst_mav import configfile

    d = design.design(
        cfg.plant.inertia_kg_m2,
        cfg.torque_limits_nm(),
        cfg.experiment.initial_attitude,
        settling_s,
        bound,
        period_s=1.0 / cfg.controller.rate_hz,
        lag_s=cfg.actuators.time_constant_s,
        link_delay_s=link_delay_s,
        surface_accel_fraction=beta,
    )
    with open(cfg.source, "rb") as fh:
        raw = tomllib.load(fh)
    text = configfile.dumps(configfile.edit(raw, changes_of(d, bound, beta)))
    return header(Path(cfg.source).name, settling_s, bound, d, link_delay_s, beta) + text


def run(cfg: Config, args: argparse.Namespace) -> int:
    if args.settling_s is None or args.disturbance_bound is None:
        print("qst-mav gains: error: --design needs --settling-s and --disturbance-bound",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        text = render(
            cfg, args.settling_s, args.disturbance_bound, args.link_delay_s,
            args.surface_accel_fraction,
        )  # fmt: skip
    except design.DesignError as exc:
        print(f"qst-mav gains: error: {exc}", file=sys.stderr)
        return 2
    if args.out is None:
        sys.stdout.write(text)
        return 0
    Path(args.out).write_text(text, encoding="utf-8")
    print(f"wrote {args.out}")
    return 0
