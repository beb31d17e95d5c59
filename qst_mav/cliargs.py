"""Checks of command-line values shared by every ``qst-mav`` subcommand.

A bad value is a :class:`UsageError` whose message names the option and the value; ``qst-mav``
prints it on one line and exits 2. Everything here runs before a subcommand opens a link or
starts a flight, so a typo in an output path is reported in the first second, not after the
run it was meant to record.

- :func:`parse_hostport`: ``HOST:PORT`` with the port in range (0 only where a socket is bound);
- :func:`parse_connection`, :func:`translate_connection`, :func:`check_connection`: a
  pymavlink connection string (``udpout:``, ``udpin:``, ``tcp:``, ``/dev/ttyUSB0,921600``) or
  a MAVSDK URL (``udpin://``, ``tcpout://``, ``serial:///dev/ttyUSB0:921600``), parsed,
  written in the other form, checked;
- :func:`config_file`: a shipped configuration by name, or a file;
- :func:`input_file`, :func:`output_file`, :func:`output_dir`: a file to read, a file to write
  (in an existing folder), a folder to write into (created), each checked for access.
"""

from __future__ import annotations

import argparse
import math
import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from qst_mav import quat
from qst_mav.errors import LinkError, QstMavError
from qst_mav.signing import Signing, open_signing
from qst_mav.types import Quat


class UsageError(QstMavError, ValueError):
    """A command-line value that cannot be used; the message names the option and the value."""


def _label(what: str, text: str) -> str:
    return f"{what} {text}" if what else repr(text)


def parse_hostport(
    text: str, *, bind: bool = False, what: str = "", shown: str | None = None
) -> tuple[str, int]:
    """``HOST:PORT`` as (host, port). The port must be 1..65535, or 0..65535 with ``bind``
    (a socket bound to port 0 gets a free one). The UsageError names ``what`` and ``shown``
    (default: the text itself), e.g. the whole connection string the text came from."""
    label = _label(what, text if shown is None else shown)
    host, sep, port_s = text.rpartition(":")
    if not sep or not (host or bind):  # ":PORT" binds every interface
        raise UsageError(f"{label} is not HOST:PORT")
    try:
        port = int(port_s)
    except ValueError:
        raise UsageError(f"{label}: port {port_s!r} is not a number") from None
    lo = 0 if bind else 1
    if not lo <= port <= 65535:
        raise UsageError(f"{label}: port {port} is out of range {lo}..65535")
    return host, port


def resolve(
    text: str, *, bind: bool = False, what: str = "", shown: str | None = None
) -> tuple[str, int]:
    """:func:`parse_hostport`, then the host looked up as IPv4 (a name that does not resolve
    is a usage error rather than a silent link)."""
    host, port = parse_hostport(text, bind=bind, what=what, shown=shown)
    if not host:
        return ("0.0.0.0", port)
    try:
        info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (OSError, UnicodeError) as exc:
        label = _label(what, text if shown is None else shown)
        raise UsageError(f"{label}: cannot resolve host {host!r}: {exc}") from None
    addr = info[0][4]
    return (str(addr[0]), int(addr[1]))


# ---- connection strings: pymavlink's and MAVSDK's forms, one parser ----------------------------

ACCEPTED_CONNECTIONS = (
    "pymavlink: udpin:HOST:PORT or udp:HOST:PORT (listen), udpout:HOST:PORT (send), "
    "udpbcast:HOST:PORT, tcp:HOST:PORT (connect), tcpin:HOST:PORT (listen), a serial device "
    "/dev/ttyUSB0 or /dev/ttyUSB0,921600; MAVSDK: udpin://HOST:PORT, udpout://HOST:PORT, "
    "tcpin://HOST:PORT, tcpout://HOST:PORT, serial:///dev/ttyUSB0:921600"
)
# prefix -> kind; a kind ending in "in" listens (binds), so its host may be empty
_PYMAVLINK_KIND = {
    "udp": "udpin",
    "udpin": "udpin",
    "udpout": "udpout",
    "udpbcast": "udpbcast",
    "tcp": "tcpout",
    "tcpin": "tcpin",
}
_MAVSDK_KIND = {
    "udp": "udpin",  # MAVSDK 1.x's udp:// listened
    "udpin": "udpin",
    "udpout": "udpout",
    "tcp": "tcpout",  # MAVSDK 1.x's tcp:// connected
    "tcpin": "tcpin",
    "tcpout": "tcpout",
    "serial": "serial",
    "serial_flowcontrol": "serial",
}
_TO_PYMAVLINK = {
    "udpin": "udpin",
    "udpout": "udpout",
    "udpbcast": "udpbcast",
    "tcpin": "tcpin",
    "tcpout": "tcp",
}


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed connection: ``kind`` (udpin, udpout, udpbcast, tcpin, tcpout, serial) with
    ``host``/``port``, or a serial ``device`` with an optional ``baud``."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int | None = None


def _bad(what: str, conn: str, why: str) -> UsageError:
    label = _label(what, conn) if conn else (what or "connection")
    return UsageError(f"{label}: {why}; accepted forms: {ACCEPTED_CONNECTIONS}")


def _baud(text: str, what: str, conn: str) -> int:
    if not (text.isdigit() and int(text) > 0):
        raise _bad(what, conn, f"baud rate {text!r} is not a positive whole number")
    return int(text)


def _net(kind: str, rest: str, what: str, conn: str) -> Endpoint:
    try:
        host, port = parse_hostport(rest, bind=kind.endswith("in"), what=what, shown=conn)
    except UsageError as exc:
        raise UsageError(f"{exc}; accepted forms: {ACCEPTED_CONNECTIONS}") from None
    return Endpoint(kind, host, port)


def parse_connection(conn: str, what: str = "--connect") -> Endpoint:
    """A pymavlink connection string or a MAVSDK URL as an :class:`Endpoint` (no DNS lookup).
    A malformed one is a UsageError that lists the accepted forms."""
    if not conn:
        raise _bad(what, conn, "empty connection string")
    scheme, sep, rest = conn.partition("://")
    if sep:
        kind = _MAVSDK_KIND.get(scheme)
        if kind is None:
            raise _bad(what, conn, f"unknown URL scheme {scheme + '://'!r}")
        if kind != "serial":
            return _net(kind, rest, what, conn)
        device, colon, baud = rest.rpartition(":")
        if not colon:
            device, baud = rest, ""
        if not device:
            raise _bad(what, conn, "no serial device")
        return Endpoint("serial", device=device, baud=_baud(baud, what, conn) if baud else None)
    prefix, sep, rest = conn.partition(":")
    if sep and prefix in _PYMAVLINK_KIND:
        return _net(_PYMAVLINK_KIND[prefix], rest, what, conn)
    if sep and len(prefix) > 1 and prefix.isalpha():  # "udpi:..." (a typo), not a path or C:
        raise _bad(what, conn, f"unknown connection type {prefix + ':'!r}")
    device, sep, baud = conn.rpartition(",")
    if not sep:
        return Endpoint("serial", device=conn)
    if not device:
        raise _bad(what, conn, "no serial device")
    return Endpoint("serial", device=device, baud=_baud(baud, what, conn))


def translate_connection(
    conn: str, to: str, *, baud: int | None = None, what: str = "--connect"
) -> str:
    """``conn`` (either form) written for ``to`` = ``"pymavlink"`` (``udpin:H:P``,
    ``DEVICE,BAUD``) or ``"mavsdk"`` (``udpin://H:P``, ``serial://DEVICE:BAUD``). ``baud``
    fills in a serial device given without one (MAVSDK needs it; pymavlink takes it apart)."""
    ep = parse_connection(conn, what)
    if to not in ("pymavlink", "mavsdk"):
        raise ValueError(f"translate_connection: to must be pymavlink or mavsdk, not {to!r}")
    b = ep.baud if ep.baud is not None else baud
    if to == "pymavlink":
        if ep.kind == "serial":
            return ep.device if b is None else f"{ep.device},{b}"
        return f"{_TO_PYMAVLINK[ep.kind]}:{ep.host or '0.0.0.0'}:{ep.port}"
    if ep.kind == "serial":
        if b is None:
            raise _bad(what, conn, "MAVSDK needs a baud rate for a serial device")
        return f"serial://{ep.device}:{b}"
    if ep.kind == "udpbcast":
        raise _bad(what, conn, "MAVSDK has no UDP broadcast connection")
    return f"{ep.kind}://{ep.host or '0.0.0.0'}:{ep.port}"


def check_connection(conn: str, what: str = "--connect") -> None:
    """Check a pymavlink connection string or MAVSDK URL up front (:func:`parse_connection`),
    and look its host up. Serial devices and files are left to the code that opens them
    (their errors already name the device)."""
    ep = parse_connection(conn, what)
    if ep.kind != "serial":
        resolve(f"{ep.host}:{ep.port}", bind=ep.kind.endswith("in"), what=what, shown=conn)


def config_file(text: str | Path, what: str = "--config") -> Path:
    """A configuration to read: a shipped one by bare name (``quanser_3dof``) or a file
    (:func:`qst_mav.config.resolve_path`), checked readable."""
    from qst_mav import config

    try:
        path = config.resolve_path(text)
    except config.ConfigError as exc:
        raise UsageError(f"{what}: {exc}") from None
    return input_file(path, what)


PATH_OPTIONS = ("--config", "--log", "--signing-key", "--summary")


def absolute_paths(args: Sequence[str], options: Sequence[str] = PATH_OPTIONS) -> list[str]:
    """``args`` with the relative path after each of ``options`` (``--log FILE`` or
    ``--log=FILE``) made absolute against this process's working folder, for a child that
    runs in another one. A bare shipped-configuration name after ``--config`` stays a name."""
    from qst_mav import config

    def fix(opt: str, value: str) -> str:
        if opt == "--config" and config.is_name(value):
            return value
        return os.path.abspath(value) if value and not os.path.isabs(value) else value

    out = list(args)
    for i, a in enumerate(out):
        opt, eq, value = a.partition("=")
        if eq and opt in options:
            out[i] = f"{opt}={fix(opt, value)}"
        elif a in options and i + 1 < len(out):
            out[i + 1] = fix(a, out[i + 1])
    return out


def input_file(path: str | Path, what: str) -> Path:
    """A file that must exist and be readable (not a folder)."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{what} {p}: no such file")
    if p.is_dir():
        raise UsageError(f"{what} {p}: is a directory, not a file")
    if not os.access(p, os.R_OK):
        raise UsageError(f"{what} {p}: not readable")
    return p


def output_dir(path: str | Path, what: str) -> Path:
    """A folder to write into: created (with its parents) if missing, checked writable."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UsageError(f"{what} {p}: exists and is not a directory") from None
    except OSError as exc:
        why = exc.strerror or str(exc)
        raise UsageError(f"{what} {p}: cannot create the directory: {why}") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise UsageError(f"{what} {p}: the directory is not writable")
    return p


def output_file(path: str | Path, what: str) -> Path:
    """A file to (over)write: not a folder, in an existing writable folder, and writable
    itself if it exists. Nothing is created or written."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{what} {p}: is a directory, not a file")
    d = p.parent
    if not d.is_dir():
        why = "is not a directory" if d.exists() else "does not exist"
        raise UsageError(f"{what} {p}: cannot write: folder {d} {why}")
    if not os.access(d, os.W_OK | os.X_OK):
        raise UsageError(f"{what} {p}: cannot write: folder {d} is not writable")
    if p.exists() and not os.access(p, os.W_OK):
        raise UsageError(f"{what} {p}: cannot write: the file is read-only")
    return p


def positive(value: float, what: str, hi: float | None = None) -> float:
    """A finite number > 0 (and at most ``hi``, when given)."""
    if not (math.isfinite(value) and value > 0):
        raise UsageError(f"{what} must be positive (a finite number > 0), got {value}")
    if hi is not None and value > hi:
        raise UsageError(f"{what} must be at most {hi:g}, got {value:g}")
    return value


def seed(value: int, what: str = "--seed") -> int:
    """A random seed numpy accepts: a whole number >= 0."""
    if value < 0:
        raise UsageError(f"{what} must be >= 0, got {value}")
    return value


def floats(s: str, n: int, what: str) -> list[float]:
    """``n`` finite comma-separated numbers, or a UsageError naming ``what``."""
    try:
        vals = [float(v) for v in s.split(",")]
    except ValueError:
        raise UsageError(f"{what}: {s!r} is not {n} comma-separated numbers") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise UsageError(f"{what}: {s!r} is not {n} finite comma-separated numbers")
    return vals


def initial_attitude(args: argparse.Namespace) -> Quat | None:
    """``--initial-attitude W,X,Y,Z`` (normalized) or ``--initial-euler-deg R,P,Y``, or None."""
    if args.initial_attitude:
        w, x, y, z = floats(args.initial_attitude, 4, "--initial-attitude")
        try:
            return quat.normalize((w, x, y, z))
        except quat.QuaternionError as exc:
            raise UsageError(f"--initial-attitude: {exc}") from None
    if args.initial_euler_deg:
        r, p, y = floats(args.initial_euler_deg, 3, "--initial-euler-deg")
        return quat.from_euler(math.radians(r), math.radians(p), math.radians(y))
    return None


def signing(path: str, role: str) -> Signing:
    """The MAVLink 2 signing of ``--signing-key`` (docs/ARCHITECTURE.md, Signing): the
    daemon's key derivation and the stream timestamps kept next to the key for ``role``,
    with an error as a usage error."""
    try:
        return open_signing(path, role)
    except LinkError as exc:
        raise UsageError(f"--signing-key: {exc}") from None
