"""What the tests share: paths found from this file (so the suite runs from any directory), a
poll-until-deadline helper instead of sleep-then-assert, and fake clocks."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"

T = TypeVar("T")


def config_path(name: str) -> Path:
    """The repository's ``configs/NAME.toml``."""
    return CONFIGS / f"{name}.toml"


def poll_until(
    probe: Callable[[], T], timeout_s: float, interval_s: float = 0.01, what: str = "condition"
) -> T:
    """Call ``probe`` until it returns something truthy, and return that; fail the test with
    ``what`` if ``timeout_s`` of wall time pass first. A deadline, not a fixed sleep: fast on
    an idle machine, still correct on a loaded one."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = probe()
        if got:
            return got
        if time.monotonic() >= deadline:
            raise AssertionError(f"{what} not reached within {timeout_s} s")
        time.sleep(interval_s)


class FakeClock:
    """A clock in seconds that the test moves by setting ``t``."""

    def __init__(self, t_s: float = 100.0) -> None:
        self.t = t_s

    def __call__(self) -> float:
        return self.t


class FakeNsClock:
    """A clock the test moves in whole nanoseconds (the daemon's ``time.monotonic_ns``)."""

    def __init__(self, t_ns: int = 10**12) -> None:
        self.t = t_ns

    def __call__(self) -> int:
        return self.t

    def advance(self, ns: int) -> int:
        self.t += ns
        return self.t
