"""``qst-mav plot LOG [--out FILE.png]``: a flight on one page.

LOG is the daemon's per-cycle log (``cycles.csv``, columns in docs/ARCHITECTURE.md "The
daemon's outputs") or a MAVLink .tlog (the daemon's ``traffic.tlog``, ``qst-mav monitor
--record``, a ground station's log). Six panels over time: attitude as ZYX Euler angles
against the reference, the attitude error, body rates (against the desired rates), torques
(the csv) or normalized controls applied and sent (the tlog), the sliding variable s of eq 17
and the super-twisting integral terms of eq 24; saturated stretches are shaded.

A .tlog carries no reference: its attitude is drawn alone, and the error, s, the integral
terms and saturation come from the daemon's DEBUG_VECT / NAMED_VALUE_FLOAT when it published
them. Malformed csv rows and bad bytes in a .tlog are skipped and reported; a file that is
unreadable, empty or neither format is an error that says so.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from qst_mav import cliargs, quat
from qst_mav.cycles_csv import CSV_COLUMNS
from qst_mav.errors import LinkError, QstMavError

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

Array = npt.NDArray[np.float64]

# docs/ARCHITECTURE.md "The daemon's outputs": the daemon writes them.
CYCLE_COLUMNS = CSV_COLUMNS
REQUIRED_COLUMNS = ("t_s", "q_w", "q_x", "q_y", "q_z")
AXES = ("roll", "pitch", "yaw")
COLORS = ("tab:blue", "tab:orange", "tab:green")
TLOG_MAGIC = (0xFD, 0xFE)  # a .tlog entry: 8-byte timestamp, then a MAVLink 2 / 1 frame


class PlotError(QstMavError, ValueError):
    """A log that cannot be plotted; the message names the file and the reason."""


@dataclass
class Traces:
    """What one log holds, as arrays over time (None where the log does not have it)."""

    kind: str  # "cycles.csv" or ".tlog"
    t_s: Array
    euler_deg: Array  # (N, 3)
    t_ref_s: Array | None = None
    euler_ref_deg: Array | None = None
    t_err_s: Array | None = None
    error_deg: Array | None = None
    t_rates_s: Array | None = None
    rates_rad_s: Array | None = None
    rates_ref_rad_s: Array | None = None
    rates_ref_label: str = "desired"
    t_u_s: Array | None = None
    u: Array | None = None
    u_label: str = "torque (N m)"
    t_u2_s: Array | None = None
    u2: Array | None = None  # the tlog's controls sent (SET_ACTUATOR_CONTROL_TARGET)
    t_s_s: Array | None = None
    s: Array | None = None
    t_int_s: Array | None = None
    integral: Array | None = None
    t_sat_s: Array | None = None
    sat_mask: Array | None = None
    latency_us: Array | None = None
    notes: list[str] = field(default_factory=list)


def euler_deg_batch(q: npt.ArrayLike) -> Array:
    """ZYX Euler angles in degrees for rows of q, unwrapped in time so a turn reads as one."""
    e = quat.to_euler_batch(q)
    return np.degrees(np.unwrap(e, axis=0)) if len(e) else np.degrees(e)


def sniff(path: Path) -> str:
    """'csv' or 'tlog' from the first bytes; PlotError if unreadable, empty or neither."""
    try:
        with path.open("rb") as f:
            head = f.read(4096)
    except IsADirectoryError:
        raise PlotError(f"{path}: is a directory, not a log") from None
    except OSError as exc:
        raise PlotError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not head:
        raise PlotError(f"{path}: the file is empty")
    first_line = head.split(b"\n", 1)[0].strip()
    if first_line.startswith(b"t_s,") or first_line == b"t_s":
        return "csv"
    if len(head) >= 9 and head[8] in TLOG_MAGIC:
        return "tlog"
    if path.suffix.lower() == ".tlog":
        return "tlog"  # a damaged start; the reader reports what it can
    raise PlotError(
        f"{path}: not a cycles.csv (first line {first_line[:60]!r} does not start with "
        f"'t_s,') nor a MAVLink .tlog"
    )


def load_cycles(path: Path) -> Traces:
    """Read the daemon's cycles.csv; rows that do not parse are skipped and counted."""
    with path.open(newline="", encoding="utf-8", errors="replace") as f:
        reader = csv.reader(f)
        header = [h.strip() for h in next(reader, [])]
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise PlotError(f"{path}: not a cycles.csv: missing columns {', '.join(missing)}")
        width = len(header)
        rows: list[list[float]] = []
        bad = 0
        for row in reader:
            if len(row) != width:
                bad += 1
                continue
            try:
                rows.append([float(v) for v in row])
            except ValueError:
                bad += 1
    if not rows:
        raise PlotError(f"{path}: no data rows" + (f" ({bad} malformed)" if bad else ""))
    data = np.asarray(rows, dtype=np.float64)
    col = {name: data[:, i] for i, name in enumerate(header)}

    def group(*names: str) -> Array | None:
        return np.column_stack([col[n] for n in names]) if all(n in col for n in names) else None

    t = col["t_s"]
    q = group("q_w", "q_x", "q_y", "q_z")
    assert q is not None
    tr = Traces(kind="cycles.csv", t_s=t, euler_deg=euler_deg_batch(q))
    qd = group("qd_w", "qd_x", "qd_y", "qd_z")
    if qd is not None:
        tr.t_ref_s, tr.euler_ref_deg = t, euler_deg_batch(qd)
    if "error_deg" in col:
        tr.t_err_s, tr.error_deg = t, col["error_deg"]
    tr.rates_rad_s = group("omega_x_rad_s", "omega_y_rad_s", "omega_z_rad_s")
    tr.rates_ref_rad_s = group("omegad_x_rad_s", "omegad_y_rad_s", "omegad_z_rad_s")
    tr.t_rates_s = t
    tr.u, tr.t_u_s = group("tau_x_nm", "tau_y_nm", "tau_z_nm"), t
    tr.s, tr.t_s_s = group("s_x", "s_y", "s_z"), t
    tr.integral, tr.t_int_s = group("int_x", "int_y", "int_z"), t
    if "sat_mask" in col:
        tr.t_sat_s, tr.sat_mask = t, col["sat_mask"]
    tr.latency_us = col.get("latency_us")
    if bad:
        tr.notes.append(f"{bad} malformed rows skipped")
    return tr


Rows = list[tuple[float, ...]]


@dataclass
class _TlogRows:
    """Each stream of a .tlog that the plot reads, as (t, values...) rows in file order."""

    att: Rows = field(default_factory=list)
    att_euler: Rows = field(default_factory=list)  # ATTITUDE (msg 30), if no quaternion
    gyro: Rows = field(default_factory=list)
    applied: Rows = field(default_factory=list)
    sent: Rows = field(default_factory=list)
    vect: dict[str, Rows] = field(default_factory=lambda: {"st_s": [], "st_int": []})
    named: dict[str, Rows] = field(default_factory=lambda: {"st_err_deg": [], "st_sat": []})
    good: int = 0
    bad_bytes: int = 0

    def add(self, m: Any) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            self.bad_bytes += len(m.data)
            return
        self.good += 1
        t = float(m._timestamp)
        if mtype == "ATTITUDE_QUATERNION":
            self.att.append((t, m.q1, m.q2, m.q3, m.q4, m.rollspeed, m.pitchspeed, m.yawspeed))
        elif mtype == "ATTITUDE":
            self.att_euler.append(
                (t, m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
            )
        elif mtype == "HIGHRES_IMU":
            self.gyro.append((t, m.xgyro, m.ygyro, m.zgyro))
        elif mtype == "ACTUATOR_CONTROL_TARGET" and m.group_mlx == 0:
            self.applied.append((t, *m.controls[:3]))
        elif mtype == "SET_ACTUATOR_CONTROL_TARGET" and m.group_mlx == 0:
            self.sent.append((t, *m.controls[:3]))
        elif mtype == "DEBUG_VECT" and m.name in self.vect:
            self.vect[m.name].append((t, m.x, m.y, m.z))
        elif mtype == "NAMED_VALUE_FLOAT" and m.name in self.named:
            self.named[m.name].append((t, m.value))

    def t0(self) -> float:
        streams = [self.att, self.att_euler, self.gyro, self.applied, self.sent]
        streams += [*self.vect.values(), *self.named.values()]
        return min(rows[0][0] for rows in streams if rows)


def _read_tlog(path: Path, progress: bool) -> tuple[_TlogRows, int, int]:
    """Every message of ``path`` into rows; returns (rows, bytes read as messages, size)."""
    from qst_mav.monitor.source import open_connection

    try:
        log = open_connection(str(path), 115200)
    except LinkError as exc:
        raise PlotError(str(exc)) from None
    rows = _TlogRows()
    pos = 0
    size = path.stat().st_size
    next_report = 1 << 20
    try:
        while (m := log.recv_msg()) is not None:
            pos = log.f.tell()
            rows.add(m)
            if progress and pos >= next_report:
                print(f"\rreading {path}: {100.0 * pos / size:.0f} %", end="", file=sys.stderr)
                next_report = pos + (1 << 20)
    finally:
        log.close()
        if progress and size >= 1 << 20:
            print(file=sys.stderr)
    return rows, pos, size


def load_tlog(path: Path, progress: bool = False) -> Traces:
    """Read a .tlog with pymavlink; bad bytes and a truncated end are noted, not fatal."""
    rows, pos, size = _read_tlog(path, progress)
    if rows.good == 0:
        raise PlotError(
            f"{path}: no MAVLink message in the file"
            + (f" ({rows.bad_bytes} bytes of bad data)" if rows.bad_bytes else "")
        )
    if not rows.att and not rows.att_euler:
        raise PlotError(
            f"{path}: {rows.good} MAVLink messages but no ATTITUDE_QUATERNION or ATTITUDE"
        )
    tr = _tlog_traces(rows)
    if rows.bad_bytes:
        tr.notes.append(f"{rows.bad_bytes} bytes of bad data skipped")
    if size > pos:
        tr.notes.append(f"truncated: {size - pos} trailing bytes are no whole message")
    return tr


def _tlog_traces(rows: _TlogRows) -> Traces:
    t0 = rows.t0()

    def arr(r: Rows) -> Array:
        a = np.asarray(r, dtype=np.float64)
        a[:, 0] -= t0
        return a

    if rows.att:
        a = arr(rows.att)
        tr = Traces(kind=".tlog", t_s=a[:, 0], euler_deg=euler_deg_batch(a[:, 1:5]))
        tr.t_rates_s, tr.rates_rad_s = a[:, 0], a[:, 5:8]
    else:
        a = arr(rows.att_euler)
        eu = np.degrees(np.unwrap(a[:, 1:4], axis=0))
        tr = Traces(kind=".tlog", t_s=a[:, 0], euler_deg=eu)
        tr.t_rates_s, tr.rates_rad_s = a[:, 0], a[:, 4:7]
    if rows.gyro and tr.rates_rad_s is not None and not np.isfinite(tr.rates_rad_s).any():
        g = arr(rows.gyro)
        tr.t_rates_s, tr.rates_rad_s = g[:, 0], g[:, 1:4]  # the gyro is all there is
    elif rows.gyro and len(rows.gyro) == len(tr.t_s):
        tr.rates_ref_rad_s, tr.rates_ref_label = arr(rows.gyro)[:, 1:4], "HIGHRES_IMU gyro"
    _tlog_extras(tr, rows, arr)
    return tr


def _tlog_extras(tr: Traces, rows: _TlogRows, arr: Callable[[Rows], Array]) -> None:
    """Torques and the controller's DEBUG_VECT / NAMED_VALUE_FLOAT streams, where present."""
    if rows.applied:
        u = arr(rows.applied)
        tr.t_u_s, tr.u = u[:, 0], u[:, 1:4]
    if rows.sent:
        u2 = arr(rows.sent)
        tr.t_u2_s, tr.u2 = u2[:, 0], u2[:, 1:4]
    tr.u_label = "controls, normalized -1..1"
    if rows.vect["st_s"]:
        v = arr(rows.vect["st_s"])
        tr.t_s_s, tr.s = v[:, 0], v[:, 1:4]
    if rows.vect["st_int"]:
        v = arr(rows.vect["st_int"])
        tr.t_int_s, tr.integral = v[:, 0], v[:, 1:4]
    if rows.named["st_err_deg"]:
        e = arr(rows.named["st_err_deg"])
        tr.t_err_s, tr.error_deg = e[:, 0], e[:, 1]
    if rows.named["st_sat"]:
        sm = arr(rows.named["st_sat"])
        tr.t_sat_s, tr.sat_mask = sm[:, 0], sm[:, 1]


def load(path: Path, progress: bool = False) -> Traces:
    """A cycles.csv or a .tlog, by its contents."""
    kind = sniff(path)
    return load_cycles(path) if kind == "csv" else load_tlog(path, progress)


def _no_data(ax: Axes, what: str) -> None:
    ax.text(
        0.5, 0.5, f"no {what} in this log", ha="center", va="center",
        transform=ax.transAxes, color="gray",
    )  # fmt: skip


def _three(ax: Axes, t: Array | None, y: Array | None, style: str = "-", label: str = "") -> bool:
    """Three axes' lines (roll, pitch, yaw colours); False if there is nothing to draw."""
    if t is None or y is None or not np.isfinite(y).any():
        return False  # absent, or sent as NaN (e.g. no rate sensor)
    for i, name in enumerate(AXES):
        ax.plot(
            t, y[:, i], style, color=COLORS[i], lw=1.0 if style == "-" else 0.9,
            label=f"{name}{label}",
        )  # fmt: skip
    return True


def figure(tr: Traces, title: str) -> Figure:
    """The six-panel figure (a matplotlib Figure, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 14), dpi=100, layout="constrained")
    axs = fig.subplots(6, 1, sharex=True)
    _attitude_panel(axs[0], tr)
    _error_panel(axs[1], tr)
    _rates_panel(axs[2], tr)
    _torque_panel(axs[3], tr)
    # 5. sliding variable (eq 17) and 6. integral terms (eq 24)
    for ax, t, y, what in (
        (axs[4], tr.t_s_s, tr.s, "sliding variable s = e_w + lambda e_q (eq 17)"),
        (axs[5], tr.t_int_s, tr.integral, "super-twisting integral terms (eq 24)"),
    ):
        if not _three(ax, t, y):
            _no_data(ax, what.split(" (")[0])
        ax.set_title(what, loc="left")
        ax.axhline(0.0, color="gray", lw=0.5)
    axs[5].set_xlabel("time (s)")
    fig.suptitle(title)
    return fig


def _attitude_panel(ax: Any, tr: Traces) -> None:
    _three(ax, tr.t_s, tr.euler_deg)
    if _three(ax, tr.t_ref_s, tr.euler_ref_deg, "--", " ref"):
        ax.set_title("attitude (ZYX Euler) against the reference, dashed", loc="left")
    else:
        ax.set_title("attitude (ZYX Euler); no reference in this log", loc="left")
    ax.set_ylabel("deg")
    ax.legend(loc="upper right", ncol=6, fontsize="small")


def _error_panel(ax: Any, tr: Traces) -> None:
    if tr.error_deg is not None and tr.t_err_s is not None:
        ax.plot(tr.t_err_s, tr.error_deg, color="black", lw=1.0)
        finite = tr.error_deg[np.isfinite(tr.error_deg)]
        if finite.size and finite.min() > 0 and finite.max() / finite.min() > 100:
            ax.set_yscale("log")
    else:
        _no_data(ax, "attitude error")
    ax.set_title("attitude error (angle to the reference)", loc="left")
    ax.set_ylabel("deg")


def _rates_panel(ax: Any, tr: Traces) -> None:
    if not _three(ax, tr.t_rates_s, tr.rates_rad_s):
        _no_data(ax, "body rates")
    elif tr.rates_ref_rad_s is not None:
        _three(ax, tr.t_rates_s, tr.rates_ref_rad_s, "--", f" {tr.rates_ref_label}")
        ax.legend(loc="upper right", ncol=6, fontsize="small")
    ax.set_title(
        "body rates" + (f", {tr.rates_ref_label} dashed" if tr.rates_ref_rad_s is not None else ""),
        loc="left",
    )
    ax.set_ylabel("rad/s")


def _torque_panel(ax: Any, tr: Traces) -> None:
    """Torques or controls, the sent ones dashed, saturation shaded."""
    has_u = _three(ax, tr.t_u_s, tr.u)
    if _three(ax, tr.t_u2_s, tr.u2, "--", " sent"):
        ax.legend(loc="upper right", ncol=6, fontsize="small")
    if not has_u and tr.u2 is None:
        _no_data(ax, "torques or controls")
    if tr.sat_mask is not None and tr.t_sat_s is not None:
        sat = np.nan_to_num(tr.sat_mask) > 0
        if sat.any():
            ax.fill_between(
                tr.t_sat_s, 0, 1, where=sat, step="post", color="red", alpha=0.12,
                transform=ax.get_xaxis_transform(), label="saturated",
            )  # fmt: skip
    ax.set_title(
        ("torque" if tr.kind == "cycles.csv" else "actuator controls: applied, sent dashed")
        + "; saturated shaded",
        loc="left",
    )
    ax.set_ylabel(tr.u_label)


FINAL_TAIL_S = 1.0  # the title's "last s" of the error


def final_error(tr: Traces) -> str | None:
    """The title's error, from the END of the log: the last error value and the largest over
    the last :data:`FINAL_TAIL_S`. If the error stream stops well before the attitude stream
    (the daemon stopped or went stale while the vehicle kept reporting), the title says so and
    gives the attitude at the end instead of a number from the middle of the log."""
    if tr.error_deg is None or tr.t_err_s is None:
        return None
    ok = np.isfinite(tr.error_deg)
    if not ok.any():
        return None
    t_err, err = tr.t_err_s[ok], tr.error_deg[ok]
    last_t, end_t = float(t_err[-1]), float(tr.t_s[-1])
    step = float(np.median(np.diff(t_err))) if len(t_err) > 1 else 0.0
    if end_t - last_t > max(0.5, 5.0 * step):
        r, p, y = tr.euler_deg[-1]
        y = (y + 180.0) % 360.0 - 180.0
        return (
            f"error last reported at t = {last_t:.2f} s ({err[-1]:.3g} deg), the log runs on to "
            f"{end_t:.2f} s: attitude at the end roll {r:.1f}, pitch {p:.1f}, yaw {y:.1f} deg"
        )
    tail = err[t_err >= last_t - FINAL_TAIL_S]
    return f"final error {err[-1]:.3g} deg (max {tail.max():.3g} over the last {FINAL_TAIL_S:g} s)"


def summary(tr: Traces, path: Path) -> str:
    """The figure's title: what, how long, final error (from the end), latency."""
    span = float(tr.t_s[-1] - tr.t_s[0]) if len(tr.t_s) > 1 else 0.0
    kind = "" if path.name == tr.kind else f" ({tr.kind})"
    parts = [f"{path.name}{kind}: {len(tr.t_s)} attitude samples over {span:.2f} s"]
    fe = final_error(tr)
    if fe is not None:
        parts.append(fe)
    if tr.latency_us is not None and np.isfinite(tr.latency_us).any():
        lat = tr.latency_us[np.isfinite(tr.latency_us)]
        parts.append(
            f"latency p50 {np.percentile(lat, 50):.0f} us, p99 {np.percentile(lat, 99):.0f} us"
        )
    parts.extend(tr.notes)
    return "; ".join(parts)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="LOG", help="the daemon's cycles.csv or a MAVLink .tlog")
    p.add_argument("--out", metavar="FILE.png", help="output image (default: LOG with .png)")


def run(args: argparse.Namespace) -> int:
    path = Path(args.log)
    out = Path(args.out) if args.out else path.with_suffix(".png")
    if out.resolve() == path.resolve():
        print(f"qst-mav plot: error: --out {out} would overwrite the log", file=sys.stderr)
        return 2
    cliargs.output_file(out, "--out")  # before a long log is read
    try:
        tr = load(path, progress=sys.stderr.isatty())
    except PlotError as exc:
        print(f"qst-mav plot: error: {exc}", file=sys.stderr)
        return 2
    fig = figure(tr, summary(tr, path))
    try:
        fig.savefig(out)
    except (OSError, ValueError) as exc:
        msg = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        print(f"qst-mav plot: error: cannot write {out}: {msg}", file=sys.stderr)
        return 2
    for note in tr.notes:
        print(f"qst-mav plot: warning: {path}: {note}", file=sys.stderr)
    print(f"wrote {out}")
    return 0
