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
