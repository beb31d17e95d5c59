"""The plant's ground-truth log: every plant step's true state as CSV, for the experiments to
join with the companion's log (the SITL and the bridge's ``sim`` rig both write it)."""

from __future__ import annotations

from qst_mav.sitl.plant import LOG_COLUMNS


class GroundTruthLog:
    """CSV of :data:`qst_mav.sitl.plant.LOG_COLUMNS`, one row per plant step, written in blocks."""

    def __init__(self, path: str, block_rows: int = 2000) -> None:
        self._f = open(path, "w", encoding="ascii", newline="")  # noqa: SIM115 (closed in close)
        self._f.write(",".join(LOG_COLUMNS) + "\n")
        self._rows: list[str] = []
        self._fmt = ",".join(["%r"] * len(LOG_COLUMNS))  # repr: exact, reproducible floats
        self._block = block_rows
        self.rows_written = 0

    def write(self, values: tuple[float | int, ...]) -> None:
        self._rows.append(self._fmt % values)
        if len(self._rows) >= self._block:
            self.flush()

    def flush(self) -> None:
        if self._rows:
            self._f.write("\n".join(self._rows) + "\n")
            self.rows_written += len(self._rows)
            self._rows.clear()
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()
