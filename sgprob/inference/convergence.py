"""Multi-chain convergence diagnostics: rank-normalised split R̂, bulk and tail effective sample sizes.

The estimators of Vehtari, Gelman, Simpson, Carpenter & Bürkner (2021), "Rank-normalization, folding, and
localization: an improved R̂ for assessing convergence of MCMC", the ones ArviZ computes (``arviz.rhat``,
``arviz.ess(method="bulk" | "tail")``). Why they are needed next to :func:`sgprob.inference.mcmc.thinned_time`'s
τ: that estimate of the autocorrelation time comes from the walkers' averaged autocorrelation and, on a chain
shorter than ~50 τ, is biased low; walkers that sit in different parts of the posterior for the whole run
then look like a short τ. These estimators compare the walkers with each other (each walker is one chain: the
default moves, the independence move and the Gaussian random walk, move every walker on its own), so the
disagreement between walkers lowers the ESS and raises R̂.

Vectorised over dimensions: ArviZ evaluates one variable at a time, which for the 68 dimensions of a frame
cost 0.4 s on a 16 x 500 chain (more than sampling a quick frame); the tests check these against ArviZ.
Every function takes ``chains (M, N, n)``: M chains of N draws of n dimensions, and returns ``(n,)``.
"""

from __future__ import annotations

import numpy as np
from scipy import special
from scipy.fft import next_fast_len

from sgprob.errors import InputError

# R̂ above which a frame's walkers are taken not to have mixed: the usual 1.1. (Vehtari et al. ask 1.01 of long
# chains; the largest of 68 dimensions' R̂ over 16 walkers of <= 100 draws is 1.01-1.03 at the median frame of
# benchmarks/bench_mcmc_tracking.py's sequences.)
UNMIXED_RHAT = 1.1


def unmixed(rhat) -> np.ndarray:
    """``(T,)`` bool: the frames whose R̂ - ``(T,)``, or ``(T, n)`` per dimension, the largest counted - exceeds
    :data:`UNMIXED_RHAT` (NaN: not flagged)."""
    r = np.nan_to_num(np.asarray(rhat, dtype=float), nan=0.0)
    return (r.reshape(len(r), -1).max(axis=1) if r.ndim > 1 else r) > UNMIXED_RHAT


def _check(chains) -> np.ndarray:
    """``chains (M, N, n)`` validated, as a contiguous ``(n, M, N)`` array: every reduction below runs along
    the draws of one dimension, which this layout keeps contiguous in memory."""
    x = np.asarray(chains, dtype=float)
    if x.ndim != 3 or x.shape[0] < 1 or x.shape[1] < 4:
        raise InputError(f"chains must have shape (chains, draws >= 4, dims), got {np.shape(chains)}")
    return np.ascontiguousarray(np.moveaxis(x, -1, 0))


def _split(x: np.ndarray) -> np.ndarray:
    """Each chain's first and last halves as two chains (the middle draw of an odd length is dropped)."""
    half = x.shape[2] // 2
    return np.concatenate([x[:, :, :half], x[:, :, -half:]], axis=1)


def _ranks(v: np.ndarray) -> np.ndarray:
    """Ranks 1..K along the last axis of ``v (n, K)``, ties given their average rank (``scipy.stats.rankdata``'s
    "average", which sorts stably and so took 6x longer here; MCMC draws have ties: rejected moves repeat)."""
    n, K = v.shape
    order = np.argsort(v, axis=1)
    ordered = np.take_along_axis(v, order, axis=1)
    starts_group = np.ones((n, K), dtype=bool)
    np.not_equal(ordered[:, 1:], ordered[:, :-1], out=starts_group[:, 1:])
    flat = starts_group.ravel()
    group = np.cumsum(flat) - 1
    first = np.flatnonzero(flat)
    last = np.append(first[1:], n * K) - 1            # every row starts a group, so no group spans two rows
    average = (first % K + last % K) / 2.0 + 1.0
    ranks = np.empty((n, K))
    np.put_along_axis(ranks, order, average[group].reshape(n, K), axis=1)
    return ranks


def _z_scale(x: np.ndarray) -> np.ndarray:
    """Normal scores of the ranks of all draws of each dimension (Blom's offset 3/8, ties averaged)."""
    n, M, N = x.shape
    return special.ndtri((_ranks(x.reshape(n, M * N)) - 0.375) / (M * N + 0.25)).reshape(n, M, N)


def _rhat(x: np.ndarray) -> np.ndarray:
    N = x.shape[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = N * np.var(x.mean(axis=2), axis=1, ddof=1)
        within = np.mean(np.var(x, axis=2, ddof=1), axis=1)
        return np.sqrt((between / within + N - 1) / N)


def _ess(x: np.ndarray) -> np.ndarray:
    """ESS with the multi-chain autocorrelation and Geyer's initial monotone sequence (Vehtari et al., eq. 10)."""
    n, M, N = x.shape
    centred = x - x.mean(axis=2, keepdims=True)
    m = next_fast_len(2 * N)
    spectrum = np.fft.rfft(centred, n=m, axis=2)
    acov = np.fft.irfft(spectrum * np.conjugate(spectrum), n=m, axis=2)[:, :, :N] / N  # (n, M, N)
    mean_var = acov[:, :, 0].mean(axis=1) * N / (N - 1.0)
    var_plus = mean_var * (N - 1.0) / N
    if M > 1:
        var_plus = var_plus + np.var(x.mean(axis=2), axis=1, ddof=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = 1.0 - (mean_var[:, None] - acov.mean(axis=1)) / var_plus[:, None]           # (n, N)
    rho[:, 0] = 1.0
    # Sums of the lag pairs (2k, 2k+1), k = 0 … k_max, the pairs the initial positive sequence may reach.
    k_max = max(0, -(-(N - 2) // 2) - 1)
    pairs = rho[:, 0:2 * k_max + 1:2] + rho[:, 1:2 * k_max + 2:2]                         # (n, k_max + 1)
    negative = pairs <= 0
    failed = negative.any(axis=1)
    stop = np.where(failed, np.argmax(negative, axis=1), k_max)                        # first pair not kept
    monotone = np.minimum.accumulate(pairs, axis=1)
    rows = np.arange(n)
    kept = np.concatenate([np.zeros((n, 1)), np.cumsum(monotone, axis=1)], axis=1)[rows, stop]
    even = rho[rows, 2 * stop]
    tail = np.where(failed, np.maximum(even, 0.0), even)
    tau = np.maximum(-1.0 + 2.0 * kept + tail, 1.0 / np.log10(M * N))
    ess = M * N / tau
    constant = np.ptp(x.reshape(n, M * N), axis=1) < np.finfo(float).resolution
    ess = np.where(constant, float(M * N), ess)
    return np.where(np.isnan(rho).any(axis=1) & ~constant, np.nan, ess)


def ess_bulk(chains) -> np.ndarray:
    """(n,) bulk effective sample size: the ESS of the rank-normalised split chains."""
    return _ess(_z_scale(_split(_check(chains))))


def ess_tail(chains) -> np.ndarray:
    """(n,) tail effective sample size: the smaller ESS of the indicators of the 5 % and 95 % quantiles."""
    return _ess_tail(_check(chains))


def split_rhat(chains) -> np.ndarray:
    """(n,) rank-normalised split R̂: the larger of the bulk and the folded (tail) R̂; ≈ 1 for chains that
    agree. Each chain's halves are compared too, so one chain gets a value (ArviZ gives NaN for it)."""
    split = _split(_check(chains))
    return _split_rhat(split, _z_scale(split))


def summary(chains) -> dict[str, np.ndarray]:
    """``{"rhat", "ess_bulk", "ess_tail"}``, each ``(n,)``: the three above, sharing the bulk ranks."""
    x = _check(chains)
    split = _split(x)
    z = _z_scale(split)
    return {"rhat": _split_rhat(split, z), "ess_bulk": _ess(z), "ess_tail": _ess_tail(x)}


def _ess_tail(x: np.ndarray) -> np.ndarray:
    low, high = np.quantile(x.reshape(x.shape[0], -1), [0.05, 0.95], axis=1)
    return np.minimum(_ess(_split((x <= low[:, None, None]).astype(float))),
                      _ess(_split((x <= high[:, None, None]).astype(float))))


def _split_rhat(split: np.ndarray, z: np.ndarray) -> np.ndarray:
    """R̂ of the split chains from their normal scores ``z`` (bulk) and those of the folded draws (tail)."""
    folded = np.abs(split - np.median(split.reshape(split.shape[0], -1), axis=1)[:, None, None])
    return np.maximum(_rhat(z), _rhat(_z_scale(folded)))
