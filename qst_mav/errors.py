"""The project's one exception root, and the errors shared across layers.

Every error qst-mav raises on purpose derives from :class:`QstMavError`, so a caller (the CLI,
a test, an embedding program) can tell "qst-mav refused this, with a reason" from a bug. Each
module's own error also keeps the builtin it always was (``ValueError`` for bad input,
``RuntimeError`` for a failed operation), so existing ``except ValueError`` callers still work.
"""

from __future__ import annotations


class QstMavError(Exception):
    """Root of every error qst-mav raises on purpose; the message says what and why."""


class LinkError(QstMavError, RuntimeError):
    """A connection (UDP, TCP, serial, a log file) that cannot be opened or used; the message
    names it and why."""


def report_child_exit(
    name: str,
    died: int | None,
    stderr: str,
    exc: BaseException | None,
    error: type[QstMavError],
) -> None:
    """At the end of a ``with`` block around a child process: a child that had died non-zero
    by itself is raised as ``error`` (or noted on the exception already propagating, ``exc``);
    otherwise its stderr is noted on ``exc``, if any."""
    if died is not None and died != 0:
        msg = f"{name} died with exit code {died}; stderr:\n{stderr}"
        if exc is None:
            raise error(msg)
        exc.add_note(msg)
    elif exc is not None and stderr.strip():
        exc.add_note(f"{name} stderr:\n{stderr}")
