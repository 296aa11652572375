"""One BLAS thread while the solver runs.

The solve's numpy work is many skinny products (texels x 9 basis columns, texels x controls) between GL
passes that llvmpipe spreads over the cores itself. OpenBLAS's threads gain nothing on them, and on a machine
that other jobs also load they spin and wait: a natural shot took 41 s a frame with OpenBLAS's default
threads and 2.2 s with one, with the same answers (docs/performance.md). So the tracker limits BLAS to one
thread through threadpoolctl for as long as it works, and gives the caller its setting back afterwards.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from threadpoolctl import threadpool_limits


@contextmanager
def single_blas_thread() -> Iterator[None]:
    """Limit every loaded BLAS (numpy's, scipy's) to one thread inside the block."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield
