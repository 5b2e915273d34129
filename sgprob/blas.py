"""One BLAS thread for the small array operations of fitting, tracking and sampling.

Optimisers and samplers here work on vectors of ~70 numbers and batches of a few thousand rows; with a
multi-threaded BLAS, thread synchronisation costs more than it saves (L-BFGS-B ran 5x slower on 2 busy
cores). Every such loop runs inside :func:`single_blas_thread`.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from functools import lru_cache

import scipy.linalg  # noqa: F401  (loads scipy's BLAS before the controller lists the libraries)
from threadpoolctl import ThreadpoolController

__all__ = ["single_blas_thread"]

# Nesting depth per thread: an inner block (e.g. infer_latent inside a tracker's loop) is already
# limited, and setting and restoring the limit again costs ~0.1 ms.
_nesting = threading.local()


@lru_cache(maxsize=1)
def _controller() -> ThreadpoolController:
    # Listing the loaded libraries costs ~1-4 ms, and an inner loop may limit the threads once per frame.
    return ThreadpoolController()


@contextmanager
def single_blas_thread():
    """Context manager limiting every loaded BLAS to one thread (restored on exit of the outermost one)."""
    depth = getattr(_nesting, "depth", 0)
    if depth:
        _nesting.depth = depth + 1
        try:
            yield
        finally:
            _nesting.depth = depth
        return
    with _controller().limit(limits=1, user_api="blas"):
        _nesting.depth = 1
        try:
            yield
        finally:
            _nesting.depth = 0
