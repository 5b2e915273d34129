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
from scipy import stats
from scipy.fft import next_fast_len

from sgprob.errors import InputError


def _check(chains) -> np.ndarray:
    x = np.asarray(chains, dtype=float)
    if x.ndim != 3 or x.shape[0] < 1 or x.shape[1] < 4:
        raise InputError(f"chains must have shape (chains, draws >= 4, dims), got {np.shape(chains)}")
    return x


def _split(x: np.ndarray) -> np.ndarray:
    """Each chain's first and last halves as two chains (the middle draw of an odd length is dropped)."""
    half = x.shape[1] // 2
    return np.concatenate([x[:, :half], x[:, -half:]], axis=0)


def _z_scale(x: np.ndarray) -> np.ndarray:
    """Normal scores of the ranks of all draws of each dimension (Blom's offset 3/8, ties averaged)."""
    M, N, n = x.shape
    ranks = stats.rankdata(x.reshape(M * N, n), method="average", axis=0)
    return stats.norm.ppf((ranks - 0.375) / (M * N + 0.25)).reshape(M, N, n)


def _rhat(x: np.ndarray) -> np.ndarray:
    N = x.shape[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = N * np.var(x.mean(axis=1), axis=0, ddof=1)
        within = np.mean(np.var(x, axis=1, ddof=1), axis=0)
        return np.sqrt((between / within + N - 1) / N)


def _ess(x: np.ndarray) -> np.ndarray:
    """ESS with the multi-chain autocorrelation and Geyer's initial monotone sequence (Vehtari et al., eq. 10)."""
    M, N, n = x.shape
    centred = x - x.mean(axis=1, keepdims=True)
    m = next_fast_len(2 * N)
    spectrum = np.fft.rfft(centred, n=m, axis=1)
    acov = np.fft.irfft(spectrum * np.conjugate(spectrum), n=m, axis=1)[:, :N] / N      # (M, N, n)
    mean_var = acov[:, 0].mean(axis=0) * N / (N - 1.0)
    var_plus = mean_var * (N - 1.0) / N
    if M > 1:
        var_plus = var_plus + np.var(x.mean(axis=1), axis=0, ddof=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = 1.0 - (mean_var - acov.mean(axis=0)) / var_plus                            # (N, n)
    rho[0] = 1.0
    # Sums of the lag pairs (2k, 2k+1), k = 0 … k_max, the pairs the initial positive sequence may reach.
    k_max = max(0, -(-(N - 2) // 2) - 1)
    pairs = rho[0:2 * k_max + 1:2] + rho[1:2 * k_max + 2:2]                              # (k_max + 1, n)
    negative = pairs <= 0
    failed = negative.any(axis=0)
    stop = np.where(failed, np.argmax(negative, axis=0), k_max)                         # first pair not kept
    monotone = np.minimum.accumulate(pairs, axis=0)
    kept = np.concatenate([np.zeros((1, n)), np.cumsum(monotone, axis=0)])[stop, np.arange(n)]
    even = rho[2 * stop, np.arange(n)]
    tail = np.where(failed, np.maximum(even, 0.0), even)
    tau = np.maximum(-1.0 + 2.0 * kept + tail, 1.0 / np.log10(M * N))
    ess = M * N / tau
    constant = np.ptp(x.reshape(M * N, n), axis=0) < np.finfo(float).resolution
    ess = np.where(constant, float(M * N), ess)
    return np.where(np.isnan(rho).any(axis=0) & ~constant, np.nan, ess)


def ess_bulk(chains) -> np.ndarray:
    """(n,) bulk effective sample size: the ESS of the rank-normalised split chains."""
    return _ess(_z_scale(_split(_check(chains))))


def ess_tail(chains) -> np.ndarray:
    """(n,) tail effective sample size: the smaller ESS of the indicators of the 5 % and 95 % quantiles."""
    x = _check(chains)
    flat = x.reshape(-1, x.shape[-1])
    low, high = np.quantile(flat, [0.05, 0.95], axis=0)
    return np.minimum(_ess(_split((x <= low).astype(float))), _ess(_split((x <= high).astype(float))))


def split_rhat(chains) -> np.ndarray:
    """(n,) rank-normalised split R̂: the larger of the bulk and the folded (tail) R̂; ≈ 1 for chains that
    agree. Each chain's halves are compared too, so one chain gets a value (ArviZ gives NaN for it)."""
    split = _split(_check(chains))
    folded = np.abs(split - np.median(split.reshape(-1, split.shape[-1]), axis=0))
    return np.maximum(_rhat(_z_scale(split)), _rhat(_z_scale(folded)))
