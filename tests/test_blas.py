"""sgprob.blas: one BLAS thread inside the block, the previous limit restored by the outermost exit."""

from __future__ import annotations

import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from sgprob.blas import single_blas_thread


def _blas_threads():
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_nested_blocks_keep_one_thread_until_the_outermost_exits():
    # Two threads outside, whatever the environment says, so that a restored limit is visible.
    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        if not before or any(n != 2 for n in before):
            pytest.skip(f"this BLAS cannot be set to 2 threads ({before})")
        with single_blas_thread():
            assert all(n == 1 for n in _blas_threads())
            with single_blas_thread():
                assert all(n == 1 for n in _blas_threads())
            # Leaving the inner block does not restore the limit: the outer one still holds.
            assert all(n == 1 for n in _blas_threads())
        assert _blas_threads() == before
