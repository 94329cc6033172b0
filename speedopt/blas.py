"""One BLAS thread for the many small matrix products of toppra, sweeps and re-timing.

Measured on 2 cores: toppra's per-point products run far slower with several OpenBLAS threads
contending (a 272 x 272 product took 30 ms instead of 0.8 ms), and sweep workers would compete
with each other's threads.  Every caller applies the same limit, so results do not depend on it.
"""

from __future__ import annotations

from threadpoolctl import threadpool_limits


def single_threaded_blas() -> threadpool_limits:
    """A context manager limiting BLAS to one thread."""
    return threadpool_limits(limits=1, user_api="blas")


def blas_identity() -> str:
    """Which BLAS numpy uses, and its build for this processor (e.g. ``openblas Haswell
    0.3.31``): what the order of a matrix product's sums depends on."""
    from threadpoolctl import threadpool_info

    return "; ".join(f"{i.get('internal_api')} {i.get('architecture')} {i.get('version')}"
                     for i in threadpool_info() if i.get("user_api") == "blas")
