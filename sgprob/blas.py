"""One BLAS thread for the small array operations of fitting, tracking and sampling.

Optimisers and samplers here work on vectors of ~70 numbers and batches of a few thousand rows; with a
multi-threaded BLAS, thread synchronisation costs more than it saves (L-BFGS-B ran 5x slower on 2 busy
cores). Every such loop runs inside :func:`single_blas_thread`.
"""

from __future__ import annotations

from functools import lru_cache

import scipy.linalg  # noqa: F401  (loads scipy's BLAS before the controller lists the libraries)
from threadpoolctl import ThreadpoolController

__all__ = ["single_blas_thread"]


@lru_cache(maxsize=1)
def _controller() -> ThreadpoolController:
    # Listing the loaded libraries costs ~1-4 ms, and infer_latent limits the threads once per frame.
    return ThreadpoolController()


def single_blas_thread():
    """Context manager limiting every loaded BLAS to one thread (restored on exit)."""
    return _controller().limit(limits=1, user_api="blas")
