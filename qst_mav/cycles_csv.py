"""The schema of ``cycles.csv``, the per-cycle log of ``qst-mav run --log DIR``.

One row per control cycle, units in the column names; written by the daemon
(:class:`qst_mav.daemon.housekeeping.CycleLog`), read by ``qst-mav plot`` and ``qst-mav demo``.
Kept apart from the daemon so that the readers need not import it.
"""

from __future__ import annotations

CSV_COLUMNS: tuple[str, ...] = (
    "t_s",
    "q_w",
    "q_x",
    "q_y",
    "q_z",
    "qd_w",
    "qd_x",
    "qd_y",
    "qd_z",
    "omega_x_rad_s",
    "omega_y_rad_s",
    "omega_z_rad_s",
    "omegad_x_rad_s",
    "omegad_y_rad_s",
    "omegad_z_rad_s",
    "tau_x_nm",
    "tau_y_nm",
    "tau_z_nm",
    "s_x",
    "s_y",
    "s_z",
    "int_x",
    "int_y",
    "int_z",
    "sat_mask",
    "error_deg",
    "latency_us",
)

ROW_FORMAT = ",".join(["%.6f"] + ["%.9g"] * 23 + ["%d", "%.6g", "%d"]) + "\n"
"""printf format of one row, in :data:`CSV_COLUMNS` order."""
