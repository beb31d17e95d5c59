"""One BLAS thread per process: every matrix here is 12 x 12 or smaller.

OpenBLAS starts a thread per core at import and, after a LAPACK call (the LQR's Riccati
solve at construction), keeps them spinning for a while: CPU taken from the next process on
the core, for no speed-up at these sizes. Dask's workers get the same limit from
distributed's ``pre-spawn-environ`` (``OPENBLAS_NUM_THREADS=1``); a process that imported
numpy already needs it at run time, which threadpoolctl gives.
"""

from __future__ import annotations

from threadpoolctl import threadpool_limits


def single_thread() -> None:
    """Limit this process's BLAS (and OpenMP) pools to one thread, from now on."""
    threadpool_limits(limits=1)
