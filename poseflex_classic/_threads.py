"""Estimation on one BLAS/OpenMP thread, wherever it runs.

A multi-threaded BLAS may sum in another order than a single-threaded one, and so change a result
in its last digits, which an iterative fit can carry further. Dask's worker processes start with
one thread each (``OMP_NUM_THREADS=1``); every estimation run here (one-by-one, batch, cluster)
therefore runs under the same limit, so that a batch on a cluster gives exactly the values of a
one-by-one run. Per-frame estimation works on small matrices: one thread is no slower.
"""

from __future__ import annotations

from contextlib import contextmanager

__all__ = ["one_thread"]


@contextmanager
def one_thread():
    """Limit BLAS and OpenMP pools to one thread inside the block (threadpoolctl)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        yield
