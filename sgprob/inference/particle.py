"""Particle filter backend: sequential importance resampling (SIR), model-agnostic.

The state-space model is given by two callables, vectorised over the N particles:

- ``propose(current (N, n), previous (N, n) | None, rng) -> new (N, n)`` draws x_t given the particle
  histories (``previous`` is x_{t-2} aligned with ``current`` = x_{t-1}, for second-order dynamics; None until
  one step has been taken unless :func:`init` was given it). For a proposal that is not the dynamics
  itself it may return ``(new, log_correction (N,))`` with ``log_correction = log p(x_t | ...) − log q(x_t | ...)``.
- ``log_weight(new (N, n)) -> (N,)``: the log observation likelihood plus any prior terms of frame t, e.g.
  ``FramePosterior.logp_batch`` without the dynamics term (the proposal accounts for the dynamics).

One :func:`step` proposes, weights, summarises (weighted mean and quantiles of the particles or of any
function of them) and resamples when the effective sample size ``ESS = 1 / Σ w_i²`` falls below
``resample_threshold · N`` (0.5). Resampling uses ``filterpy.monte_carlo`` (systematic by default;
stratified, residual, multinomial selectable; 'residual' is our fix of filterpy's biased version). filterpy draws from the *global* numpy RNG, so each call is
wrapped: the global state is saved, seeded from the caller's Generator, and restored afterwards - results are
reproducible from a seed and the caller's global RNG stream is untouched (this is not thread-safe: do not
resample from several threads of one process at once).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from filterpy.monte_carlo import (
    multinomial_resample,
    stratified_resample,
    systematic_resample,
)
from scipy.special import logsumexp

from sgprob.errors import InputError

__all__ = [
    "RESAMPLERS",
    "FilterResult",
    "ParticleState",
    "StepSummary",
    "effective_sample_size",
    "init",
    "metropolis",
    "resample",
    "run",
    "step",
    "weighted_quantile",
]


def _residual_resample(weights: np.ndarray) -> np.ndarray:
    """Residual resampling: floor(N·w_i) copies of particle i, the rest drawn multinomially from the residuals.

    filterpy's ``residual_resample`` draws the remainder from ``w − floor(N·w)`` instead of
    ``N·w − floor(N·w)`` (rlabbe/filterpy#290, open), which is biased; this keeps its scheme with the fix and
    uses filterpy's multinomial sampler (global numpy RNG, seeded by the caller) for the random part.
    """
    n = weights.size
    scaled = n * weights
    copies = np.floor(scaled).astype(np.intp)
    fixed = np.repeat(np.arange(n), copies)
    rest = n - fixed.size
    if rest == 0:
        return fixed
    residual = scaled - copies
    return np.concatenate([fixed, multinomial_resample(residual / residual.sum())[:rest]])


RESAMPLERS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "systematic": systematic_resample,
    "stratified": stratified_resample,
    "residual": _residual_resample,
    "multinomial": multinomial_resample,
}


@dataclass
class ParticleState:
    """Particles ``(N, n)`` = x_t, their aligned predecessors ``previous (N, n) | None`` = x_{t-1}, normalised
    ``log_weights (N,)`` (logsumexp = 0) and the number of steps taken ``t``."""

    particles: np.ndarray
    previous: np.ndarray | None
    log_weights: np.ndarray
    t: int = 0

    @property
    def n_particles(self) -> int:
        return int(self.particles.shape[0])

    @property
    def dim(self) -> int:
        return int(self.particles.shape[1])

    @property
    def weights(self) -> np.ndarray:
        return np.exp(self.log_weights)

    @property
    def ess(self) -> float:
        return effective_sample_size(self.weights)


@dataclass
class StepSummary:
    """What one step reports, computed from the weighted particles *before* resampling (less noise).

    ``mean (m,)``, ``quantiles (len(q), m)`` of the summarised values (the state itself, m = n, unless a
    ``summarize`` function was given), ``ess`` (in particles), ``resampled``, and ``log_evidence``, the
    estimate of log p(z_t | z_{<t}) (its sum over steps estimates the log marginal likelihood).
    """

    mean: np.ndarray
    quantiles: np.ndarray
    ess: float
    resampled: bool
    log_evidence: float


@dataclass
class FilterResult:
    """The stacked summaries of :func:`run`: ``mean (T, m)``, ``quantiles (T, len(q), m)``, ``ess (T,)``,
    ``resampled (T,) bool``, ``log_evidence (T,)``, and the final ``state``."""

    mean: np.ndarray
    quantiles: np.ndarray
    ess: np.ndarray
    resampled: np.ndarray
    log_evidence: np.ndarray
    state: ParticleState


def effective_sample_size(weights) -> float:
    """``1 / Σ w_i²`` of normalised weights (N for equal weights, 1 when one particle has all the mass)."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    return float(1.0 / np.sum(w * w))


def weighted_quantile(values, weights, q) -> np.ndarray:
    """Weighted quantiles along the particle axis, vectorised over everything else.

    ``values (N, ...)``, ``weights (N,)`` (non-negative, not necessarily normalised), ``q`` a float or
    ``(Q,)`` in [0, 1]. Returns ``(...)`` or ``(Q, ...)``: for each column the smallest value whose
    cumulative weight reaches q (the inverse of the weighted empirical CDF; with equal weights this is
    ``numpy.quantile(..., method='inverted_cdf')``).
    """
    v = np.asarray(values, dtype=float)
    w = np.asarray(weights, dtype=float)
    if v.ndim == 0 or w.shape != v.shape[:1]:
        raise InputError(f"weights must have shape ({v.shape[0] if v.ndim else '?'},), got {w.shape}")
    if np.any(w < 0) or not np.all(np.isfinite(w)) or w.sum() <= 0:
        raise InputError("weights must be finite, non-negative and not all zero")
    qa = np.asarray(q, dtype=float)
    if np.any((qa < 0) | (qa > 1)):
        raise InputError("quantile levels must lie in [0, 1]")
    n = v.shape[0]
    # Columns on the fast axis: sorting (N, m) along the strided first axis was 5x slower.
    cols = np.ascontiguousarray(v.reshape(n, -1).T)  # (m, N)
    order = np.argsort(cols, axis=1)
    sorted_v = np.take_along_axis(cols, order, axis=1)
    cum = np.cumsum(w[order], axis=1) / w.sum()
    qs = np.atleast_1d(qa)
    # Rounding must not let a quantile fall off the end: q=1 has to select the largest value.
    idx = np.minimum((cum[None, :, :] < qs[:, None, None] * (1 - 1e-12)).sum(axis=2), n - 1)  # (Q, m)
    out = np.take_along_axis(sorted_v, idx.T, axis=1).T.reshape((qs.size,) + v.shape[1:])
    return out[0] if qa.ndim == 0 else out


@contextmanager
def _global_rng_seeded_from(rng: np.random.Generator):
    """Run a block that draws from numpy's global RNG with a seed from ``rng``, then restore the global state."""
    saved = np.random.get_state()
    np.random.seed(int(rng.integers(0, 2**32, dtype=np.uint64)))
    try:
        yield
    finally:
        np.random.set_state(saved)


def resample(weights, method: str = "systematic", rng=None) -> np.ndarray:
    """Indices ``(N,)`` of the particles to keep, drawn by ``filterpy.monte_carlo`` with weights ``(N,)``.

    ``method``: 'systematic' (default, lowest variance at O(N)), 'stratified', 'residual' or 'multinomial'.
    Draws are seeded from ``rng``; numpy's global RNG state is left as it was.
    """
    if method not in RESAMPLERS:
        raise InputError(f"unknown resampling method {method!r}; choose one of {sorted(RESAMPLERS)}")
    w = np.array(weights, dtype=float)
    if w.ndim != 1 or w.size == 0:
        raise InputError(f"weights must be a non-empty vector, got shape {w.shape}")
    if np.any(w < 0) or not np.all(np.isfinite(w)) or w.sum() <= 0:
        raise InputError("weights must be finite, non-negative and not all zero")
    w /= w.sum()
    # filterpy's systematic/stratified loops index past the end if the cumulative sum rounds to < 1.
    total = np.cumsum(w)[-1]
    if total < 1.0:
        w[-1] += (1.0 - total) + 2.0 * np.finfo(float).eps
    rng = np.random.default_rng(rng)
    with _global_rng_seeded_from(rng):
        idx = RESAMPLERS[method](w)
    return np.asarray(idx, dtype=np.intp)


def _check_particles(a, name: str, shape=None) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise InputError(f"{name} must have shape (N, n), got {arr.shape}")
    if shape is not None and arr.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def init(particles, n_particles: int | None = None, rng=None, previous=None, log_weights=None) -> ParticleState:
    """The initial particle set.

    ``particles``: an array ``(N, n)`` (e.g. samples around a MAP estimate), or a callable
    ``(n_particles, rng) -> (N, n)`` drawing from the initial distribution. ``previous (N, n)``: optional
    aligned predecessors for second-order dynamics. ``log_weights (N,)``: optional, unnormalised; equal
    weights by default.
    """
    if callable(particles):
        if n_particles is None or int(n_particles) < 1:
            raise InputError("n_particles (>= 1) is needed when particles is a sampler")
        particles = particles(int(n_particles), np.random.default_rng(rng))
    x = _check_particles(particles, "particles").copy()
    if n_particles is not None and x.shape[0] != int(n_particles):
        raise InputError(f"expected {n_particles} particles, got {x.shape[0]}")
    prev = None if previous is None else _check_particles(previous, "previous", x.shape).copy()
    if log_weights is None:
        lw = np.full(x.shape[0], -np.log(x.shape[0]))
    else:
        lw = np.array(log_weights, dtype=float)
        if lw.shape != (x.shape[0],) or np.any(np.isnan(lw)) or not np.any(np.isfinite(lw)):
            raise InputError(f"log_weights must be ({x.shape[0]},) with no NaN and some finite entry")
        lw = lw - logsumexp(lw)
    return ParticleState(x, prev, lw, 0)


def step(
    state: ParticleState,
    propose: Callable,
    log_weight: Callable[[np.ndarray], np.ndarray],
    rng=None,
    resample_threshold: float = 0.5,
    method: str = "systematic",
    summarize: Callable[[np.ndarray], np.ndarray] | None = None,
    quantiles: Sequence[float] | None = (0.05, 0.95),
    move: Callable | None = None,
) -> tuple[ParticleState, StepSummary]:
    """One SIR step: propose, weight, summarise, resample if ESS < ``resample_threshold`` · N, then move.

    ``summarize(particles (N, n)) -> (N, m)`` picks what the mean and quantiles are reported of (e.g. 3D
    joint positions); default the state itself. ``quantiles=None`` skips them (they need a sort of every
    column, the largest cost of a step with many particles). Resampling keeps ``previous`` aligned with the particles.

    ``move(particles (N, n), previous (N, n), ancestors (N,), rng) -> (N, n)``, if given, is the "move"
    of resample-move (Gilks & Berzuini 2001): an MCMC kernel applied to every particle after the
    resampling decision, which must leave each particle's conditional target
    ``p(x_t | its history) p(z_t | x_t)`` invariant (``previous`` is its aligned x_{t−1}, ``ancestors``
    the indices of its parent in the particle arrays before this step, for models with longer
    histories). A weighted set stays properly weighted under such a kernel, and it restores the
    diversity that resampling removes. The frame's summary is of the particles before the move.
    Raises InputError if the callables return wrong shapes or NaN, or if every particle gets zero weight.
    """
    if not 0.0 <= float(resample_threshold) <= 1.0:
        raise InputError(f"resample_threshold must lie in [0, 1], got {resample_threshold}")
    rng = np.random.default_rng(rng)
    n_part = state.n_particles
    out = propose(state.particles, state.previous, rng)
    correction = None
    if isinstance(out, tuple):
        out, correction = out
    new = _check_particles(out, "propose() result", state.particles.shape)
    lw_inc = np.asarray(log_weight(new), dtype=float)
    if correction is not None:
        lw_inc = lw_inc + np.asarray(correction, dtype=float)
    if lw_inc.shape != (n_part,):
        raise InputError(f"log_weight() must return shape ({n_part},), got {lw_inc.shape}")
    if np.any(np.isnan(lw_inc)):
        raise InputError(f"log_weight() returned NaN for {int(np.isnan(lw_inc).sum())} particles at step {state.t}")
    lw = state.log_weights + lw_inc
    log_evidence = float(logsumexp(lw))
    if not np.isfinite(log_evidence):
        raise InputError(f"every particle has zero (or infinite) weight at step {state.t}: the observation "
                         "is impossible under all of them; use more particles or a wider proposal")
    lw = lw - log_evidence
    w = np.exp(lw)
    ess = effective_sample_size(w)

    values = new if summarize is None else np.asarray(summarize(new), dtype=float).reshape(n_part, -1)
    mean = w @ values
    if quantiles is None:
        qv = np.empty((0, values.shape[1]))
    else:
        qv = weighted_quantile(values, w, np.asarray(quantiles, dtype=float))

    previous = state.particles
    resampled = ess < resample_threshold * n_part
    if resampled:
        idx = resample(w, method, rng)
        new, previous = new[idx], previous[idx]
        lw = np.full(n_part, -np.log(n_part))
    if move is not None:
        ancestors = idx if resampled else np.arange(n_part)
        new = _check_particles(move(new, previous, ancestors, rng), "move() result", new.shape)
    next_state = ParticleState(new, previous, lw, state.t + 1)
    return next_state, StepSummary(mean, qv, ess, bool(resampled), log_evidence)


def metropolis(particles, log_target: Callable[[np.ndarray], np.ndarray], scale, n_steps: int, rng=None
               ) -> tuple[np.ndarray, float]:
    """``n_steps`` of random-walk Metropolis on every particle at once -> ``(particles (N, n), acceptance)``.

    Proposal ``x' = x + scale ⊙ z``, ``z ~ N(0, I)`` (``scale``: scalar or ``(n,)``), accepted with
    probability ``min(1, π_i(x') / π_i(x))`` where ``log_target(x (N, n)) -> (N,)`` is particle i's own
    log target in row i - the building block of a :func:`step` ``move``. ``acceptance`` is the mean
    acceptance rate over particles and steps.
    """
    rng = np.random.default_rng(rng)
    x = _check_particles(particles, "particles").copy()
    scale = np.broadcast_to(np.asarray(scale, dtype=float), (x.shape[1],))
    if int(n_steps) < 1 or not np.all(np.isfinite(scale) & (scale > 0)):
        raise InputError(f"need n_steps >= 1 and a positive scale, got {n_steps}, {scale}")
    lp = np.asarray(log_target(x), dtype=float)
    accepted = 0
    for _ in range(int(n_steps)):
        proposal = x + scale * rng.standard_normal(x.shape)
        lp_new = np.asarray(log_target(proposal), dtype=float)
        ok = np.log(rng.random(len(x))) < lp_new - lp   # NaN or -inf proposals are rejected
        x[ok], lp[ok] = proposal[ok], lp_new[ok]
        accepted += int(ok.sum())
    return x, accepted / (len(x) * int(n_steps))


def run(
    state: ParticleState,
    propose: Callable,
    log_weights: Sequence[Callable[[np.ndarray], np.ndarray]],
    rng=None,
    progress: bool = False,
    **step_kwargs,
) -> FilterResult:
    """Filter a sequence of frames: one :func:`step` per entry of ``log_weights`` (frame t's weight function).

    ``step_kwargs`` go to :func:`step` (``resample_threshold``, ``method``, ``summarize``, ``quantiles``).
    """
    rng = np.random.default_rng(rng)
    frames = list(log_weights)
    if not frames:
        raise InputError("log_weights is empty: nothing to filter")
    iterator = frames
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(frames, unit="frame", desc="particle filter")
    summaries = []
    for lw_fn in iterator:
        state, summary = step(state, propose, lw_fn, rng, **step_kwargs)
        summaries.append(summary)
    return FilterResult(
        mean=np.stack([s.mean for s in summaries]),
        quantiles=np.stack([s.quantiles for s in summaries]),
        ess=np.array([s.ess for s in summaries]),
        resampled=np.array([s.resampled for s in summaries]),
        log_evidence=np.array([s.log_evidence for s in summaries]),
        state=state,
    )
