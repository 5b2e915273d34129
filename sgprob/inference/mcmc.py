"""Ensemble MCMC backend (emcee), model-agnostic: it sees only a :class:`~sgprob.logdensity.LogDensity`.

Typical use, starting from a MAP point ``theta_map``::

    state = init(density, theta_map, scale=1e-3, rng=0)
    result = run(state, density, min_steps=500, max_steps=20_000)
    result.samples          # (S, n) draws after burn-in and thinning
    result.ess, result.tau  # per-dimension effective sample size and autocorrelation time
    result.rhat, result.ess_bulk, result.ess_tail   # the walkers compared with each other

Choices (see docs/inference.md for the measurements behind them):

- **Run length** is not a fixed guess: the chain runs until it is longer than ``tau_factor`` (50) times the
  integrated autocorrelation time τ of every dimension *and* the largest τ changed by less than ``tau_rtol``
  (1 %) since the last check (every 100 steps): emcee's documented convergence rule, except that emcee's
  example asks the stability of every dimension's τ (see docs/inference.md for why not). τ is emcee's
  ``get_autocorr_time(tol=0)`` estimator (the autocorrelation function averaged over walkers, Sokal's
  automatic window c = 5), computed by :func:`integrated_time` with batched FFTs (on a chain thinned per
  dimension once its τ is known to be long, :func:`thinned_time`).
- **Burn-in** is ``ceil(2 max τ)`` steps, **thinning** ``max(1, floor(min τ / 2))`` steps.
- **ESS** of dimension i is ``n_walkers · (n_steps − burn_in) / τ_i`` where τ_i is re-estimated on the chain
  after burn-in (thinned per dimension by the whole chain's τ, :func:`thinned_time`): the number of
  post-burn-in walker positions divided by the autocorrelation time. The thinning of ``samples`` does not
  change it. It trusts τ, and a τ estimated on a chain shorter than ~50 τ is biased low (on the hardest golf
  frames of ``benchmarks/bench_mcmc_tracking.py``, 5000 steps gave τ ≈ 350 where 40 000 gave ≈ 2300).
  So the result also has the rank-normalised split R̂ and the bulk and tail ESS of the retained draws
  (:mod:`sgprob.inference.convergence`, Vehtari et al. 2021), which treat each walker as a chain and so see
  walkers that stay in different parts of the posterior.
- **Moves**: :func:`default_moves` - emcee's ``DEMove`` (differential evolution), which gave the smallest τ of
  the moves tried on correlated 10-D and 30-D Gaussians (3x to 5x smaller than the default stretch move).
- **Randomness**: emcee draws from its own ``numpy.random.RandomState``, never the global one; :func:`init`
  seeds it from the caller's Generator and the state carries it, so equal seeds give identical chains.
- **Parallelism**: emcee's ``vectorize=True`` (one ``logp_batch`` call per half-ensemble) and ``pool`` are
  exclusive. ``run(..., pool=pool)`` evaluates ``density.logp`` through ``pool.map`` (only worth it for
  expensive, non-vectorised densities); to spread independent problems (e.g. frames) over cores use
  :func:`map_frames`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace

import emcee
import numpy as np
import scipy.fft

from sgprob.errors import InputError
from sgprob.inference import convergence
from sgprob.logdensity import LogDensity, ParameterLayout, as_theta, logp_and_grad_batch

__all__ = [
    "EnsembleState",
    "HamiltonianMove",
    "SamplingResult",
    "default_moves",
    "init",
    "init_at",
    "integrated_time",
    "map_frames",
    "recompute_moved",
    "run",
    "sample",
    "step",
    "thinned_time",
    "to_inference_data",
    "tune_step_size",
]


def integrated_time(chain, c: float = 5.0) -> np.ndarray:
    """Integrated autocorrelation time per dimension of an ensemble chain ``(steps, walkers, n)``.

    The same estimator as ``emcee.autocorr.integrated_time(chain, c=c, tol=0)`` (the normalised
    autocorrelation function averaged over walkers, summed up to Sokal's automatic window, the first
    lag m with m >= c·τ(m)), computed with batched FFTs over walkers and dimensions instead of one call
    per (walker, dimension), which made the convergence checks cost as much as the sampling itself.
    Returns ``(n,)`` in steps; NaN for a dimension where some walker never moved.

    Two shortcuts keep these transforms, the largest fixed cost of a short tracking run, 3x cheaper:
    the walkers' normalised power spectra are averaged before the one inverse transform per dimension
    (the transform is linear, and each walker's lag-0 autocovariance is its sum of squares), and the
    forward transforms are in single precision (the chain is centred in double precision first): τ
    agrees with emcee's double-precision estimator to ~1e-7 relative. Estimates below 1 step (antithetic
    chains) are raised to 1.
    """
    x = np.asarray(chain, dtype=float)
    if x.ndim != 3 or x.shape[0] < 2:
        raise InputError(f"chain must have shape (steps >= 2, walkers, n), got {x.shape}")
    steps, walkers, n = x.shape
    # Any zero padding to >= 2·steps − 1 gives the same (linear) autocorrelation as emcee's power of two.
    nfft = scipy.fft.next_fast_len(2 * steps - 1, real=True)
    acf = np.empty((steps, n))
    # Blocks of dimensions bound the FFT's memory (~16M complex values) for long, high-dimensional chains.
    block = max(1, (1 << 24) // (walkers * nfft))
    for d0 in range(0, n, block):
        xb = x[:, :, d0:d0 + block]
        centred = xb - xb.mean(axis=0)
        lag0 = np.einsum("swb,swb->wb", centred, centred)
        # (walkers, b, steps): the transformed axis is the fast one.
        f = scipy.fft.rfft(np.moveaxis(centred, 0, -1).astype(np.float32, order="C"), n=nfft, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            spectrum = ((f.real ** 2 + f.imag ** 2) / lag0[..., None]).mean(axis=0, dtype=float)
        acf[:, d0:d0 + block] = scipy.fft.irfft(spectrum, n=nfft, axis=-1)[..., :steps].T
    taus = 2.0 * np.cumsum(acf, axis=0) - 1.0
    past = np.arange(steps)[:, None] >= c * taus
    window = np.where(past.any(axis=0), past.argmax(axis=0), steps - 1)
    # An antithetic chain (a Hamiltonian move's, with negative lag-1 autocorrelation) can give a sum below 1,
    # even below 0, which would make the ESS exceed the draws or turn negative: count its draws as independent.
    return np.maximum(taus[window, np.arange(n)], 1.0)


def thinned_time(chain, previous) -> np.ndarray:
    """:func:`integrated_time` of ``chain (steps, walkers, n)``, each dimension on the chain thinned by a step
    set from ``previous (n,)``, an earlier estimate of its τ (None: no thinning).

    Once τ_i is known to be >= 20 steps, dimension i's chain thinned by ``k_i`` - the power of two at most
    ``τ_i / 5`` - has τ_k ≈ τ_i / k_i (the autocorrelation is smooth over lags ≪ τ; for an AR(1) chain with
    τ = 10 the error of k·τ_k is 1 %) at 1/k_i of the FFT cost, which otherwise dominates long runs: one
    batched transform per value of k. (Thinning by 2 saves less than the extra transform costs: a 550-step,
    68-dimensional chain took 18.3 ms with it against 16.9 unthinned.) Dimensions whose previous τ is not
    finite, or for which the chain is shorter than 4 k_i steps, are not thinned.
    """
    x = np.asarray(chain, dtype=float)
    n = x.shape[-1]
    k = np.ones(n, dtype=int)
    if previous is not None:
        prev = np.asarray(previous, dtype=float)
        ok = np.isfinite(prev) & (prev >= 20)
        k[ok] = 2 ** np.floor(np.log2(prev[ok] / 5)).astype(int)
        k[k * 4 > x.shape[0]] = 1
    if np.all(k == 1):
        return integrated_time(x)
    tau = np.empty(n)
    for step in np.unique(k):
        dims = np.flatnonzero(k == step)
        tau[dims] = step * integrated_time(x[::step][:, :, dims])
    return tau


def _seed_random_state(rng: np.random.Generator):
    """A fresh RandomState state for emcee, seeded from ``rng`` (the global RNG is not touched)."""
    return np.random.RandomState(int(rng.integers(0, 2**32, dtype=np.uint64))).get_state()


@dataclass
class EnsembleState:
    """The position of an ensemble: ``coords (W, n)``, their ``log_prob (W,)`` and emcee's RNG state."""

    coords: np.ndarray
    log_prob: np.ndarray
    random_state: tuple = field(repr=False)

    @property
    def n_walkers(self) -> int:
        return int(self.coords.shape[0])

    @property
    def dim(self) -> int:
        return int(self.coords.shape[1])

    def _emcee_state(self) -> emcee.State:
        return emcee.State(self.coords.copy(), log_prob=self.log_prob.copy(), random_state=self.random_state)


@dataclass
class SamplingResult:
    """The output of :func:`run`.

    Attributes
    ----------
    chain : (W, S_w, n) retained draws per walker (after burn-in and thinning); ``samples`` flattens it.
    chain_log_prob : (W, S_w) their log densities.
    acceptance_fraction : (W,) over the whole run.
    tau : (n,) integrated autocorrelation time in steps, estimated after burn-in.
    ess : (n,) effective sample size, ``n_walkers · (n_steps − burn_in) / tau``.
    rhat, ess_bulk, ess_tail : (n,) rank-normalised split R̂ and bulk / tail ESS of the retained draws (at most
        100 per walker, evenly spaced), each walker a chain (:mod:`sgprob.inference.convergence`); NaN with
        fewer than 4 retained draws per walker.
    n_steps, burn_in, thin : steps run, discarded, and the thinning interval.
    converged : whether the τ rule was met before ``max_steps`` (and the length rule holds for the
        reported ``tau`` as well).
    state : the final ensemble, to continue sampling.
    restarted : whether the run stopped early at a check whose largest τ exceeded :func:`run`'s
        ``restart_tau`` (the caller adapts and starts again; ``converged`` is then False).
    """

    chain: np.ndarray
    chain_log_prob: np.ndarray
    acceptance_fraction: np.ndarray
    tau: np.ndarray
    ess: np.ndarray
    rhat: np.ndarray
    ess_bulk: np.ndarray
    ess_tail: np.ndarray
    n_steps: int
    burn_in: int
    thin: int
    converged: bool
    state: EnsembleState = field(repr=False)
    restarted: bool = False

    @property
    def samples(self) -> np.ndarray:
        """(S, n) all retained draws, walker-major."""
        return self.chain.reshape(-1, self.chain.shape[-1])

    @property
    def log_prob(self) -> np.ndarray:
        """(S,) the log densities of :attr:`samples`."""
        return self.chain_log_prob.reshape(-1)

    def mean(self) -> np.ndarray:
        return self.samples.mean(axis=0)

    def mcse(self) -> np.ndarray:
        """(n,) Monte Carlo standard error of the posterior mean, ``std / sqrt(ess)``."""
        return self.samples.std(axis=0, ddof=1) / np.sqrt(self.ess)

    def quantiles(self, q=(0.05, 0.95)) -> np.ndarray:
        """(len(q), n) marginal quantiles of the samples."""
        return np.quantile(self.samples, np.asarray(q, dtype=float), axis=0)


def default_moves() -> list:
    """A fresh instance of the default proposal, emcee's ``DEMove`` (differential evolution).

    On correlated Gaussians (condition number 1e4) it gave the smallest integrated autocorrelation time
    of the moves tried: max τ 34 steps in 10-D and 101 in 30-D, against 41 / 110 for an 80/20
    DEMove/DESnookerMove mixture and 113 / 508 for emcee's default StretchMove (docs/inference.md).
    """
    return [(emcee.moves.DEMove(), 1.0)]


def _check_density(density: LogDensity) -> int:
    for attr in ("dim", "logp", "logp_batch"):
        if not hasattr(density, attr):
            raise InputError(f"density must follow the LogDensity protocol; it has no '{attr}'")
    dim = int(density.dim)
    if dim < 1:
        raise InputError(f"density.dim must be >= 1, got {dim}")
    return dim


def init(
    density: LogDensity,
    center,
    scale=1e-3,
    n_walkers: int | None = None,
    rng=None,
    max_tries: int = 100,
) -> EnsembleState:
    """Place walkers in a small Gaussian ball around ``center``.

    Parameters
    ----------
    density : the target.
    center : (n,) e.g. the MAP point.
    scale : float or (n,), standard deviation of the ball per dimension (in θ units); small, so the
        walkers start in the mode, yet they must be linearly independent, which emcee's moves need.
    n_walkers : default ``max(2n + 2, 32)``, rounded up to even (emcee's moves split the ensemble in two).
    rng : Generator | int | None; draws the ball and seeds emcee's own RandomState.
    max_tries : walkers landing where logp is not finite are redrawn, at most this many rounds.
    """
    n = _check_density(density)
    rng = np.random.default_rng(rng)
    center = as_theta(center, n, "center")
    scale = np.broadcast_to(np.asarray(scale, dtype=float), (n,)) if np.ndim(scale) == 0 else \
        as_theta(scale, n, "scale")
    if not np.all(np.isfinite(center)):
        raise InputError("center must be finite")
    if np.any(scale <= 0) or not np.all(np.isfinite(scale)):
        raise InputError("scale must be positive and finite")
    w = max(2 * n + 2, 32) if n_walkers is None else int(n_walkers)
    if w < 2 * n:
        raise InputError(f"n_walkers must be at least 2 * dim = {2 * n}, got {w}")
    w += w % 2
    coords = center + scale * rng.standard_normal((w, n))
    log_prob = np.asarray(density.logp_batch(coords), dtype=float)
    for _ in range(max_tries):
        bad = ~np.isfinite(log_prob)
        if not bad.any():
            break
        coords[bad] = center + scale * rng.standard_normal((int(bad.sum()), n))
        log_prob[bad] = density.logp_batch(coords[bad])
    else:
        raise InputError(f"logp is not finite around center for {int((~np.isfinite(log_prob)).sum())} of "
                         f"{w} walkers after {max_tries} tries; is center inside the support?")
    return EnsembleState(coords, log_prob, _seed_random_state(rng))


def init_at(density: LogDensity, coords, rng=None) -> EnsembleState:
    """Walkers at given positions ``coords (W, n)`` (e.g. approximate posterior draws); their log
    densities must be finite. ``rng`` seeds emcee's own RandomState."""
    n = _check_density(density)
    coords = np.array(coords, dtype=float)
    if coords.ndim != 2 or coords.shape[1] != n or coords.shape[0] < 2:
        raise InputError(f"coords must have shape (walkers >= 2, {n}), got {coords.shape}")
    log_prob = np.asarray(density.logp_batch(coords), dtype=float)
    if not np.all(np.isfinite(log_prob)):
        raise InputError(f"logp is not finite at {int((~np.isfinite(log_prob)).sum())} of the {len(coords)} walkers")
    return EnsembleState(coords, log_prob, _seed_random_state(np.random.default_rng(rng)))


class _DoublingBackend(emcee.backends.Backend):
    """emcee's in-memory backend with storage that at least doubles when it grows.

    emcee grows its arrays by the length of each ``run_mcmc`` call, copying the whole chain every time; over
    :func:`run`'s chunks of ``check_every`` steps that was ~0.1 s of a 5000-step frame's 2.3 s. What is stored,
    and so every result, is the same: emcee reads the arrays only up to ``iteration``.
    """

    def grow(self, ngrow, blobs):
        if ngrow > len(self.chain) - self.iteration:
            super().grow(max(ngrow, self.iteration), blobs)


class _Sampler(emcee.EnsembleSampler):
    """emcee's sampler without a copy of its RNG's whole state after every step.

    ``EnsembleSampler.sample`` puts ``self.random_state`` (``RandomState.get_state()``: 624 words, ~60 µs,
    an eighth of a tracking step) into the State it yields after each step. Here that property is
    ``None``; a run reads the RNG's state once, at its end (:meth:`rng_state`), and a ``None`` handed back
    to the setter - a resumed run's previous State - leaves the RNG where it is, as emcee's setter does
    with any value it cannot use.
    """

    @property
    def random_state(self):
        return None

    @random_state.setter
    def random_state(self, state):
        if state is not None:
            self._random.set_state(state)

    def rng_state(self) -> tuple:
        return self._random.get_state()

    def compute_log_prob(self, coords):
        """emcee's checks and call, without its Python loop over the batch's values.

        With ``vectorize=True`` emcee turns the returned array into scalars one by one (``_scalar`` per
        value, looking for blobs): ~0.19 ms for the 1024 proposals of an independence block, ~12 µs for a
        16-walker step (measured with a trivial density). Our densities return ``(B,)`` floats and no blobs.
        """
        if not self.vectorize:
            return super().compute_log_prob(coords)
        if not np.all(np.isfinite(coords)):
            raise ValueError("At least one parameter value was infinite or NaN")
        log_prob = np.asarray(self.log_prob_fn(coords), dtype=float)
        if log_prob.shape != coords.shape[:1]:
            raise InputError(f"logp_batch returned shape {log_prob.shape} for {coords.shape[0]} points")
        return log_prob, None


def recompute_moved(kept, coords, compute) -> np.ndarray:
    """``compute(coords)`` - per-walker values ``(W, ...)`` a move keeps between its steps (its proposal's ``ln q``,
    its gradient) - recomputed only for the walkers another move has moved: ``kept = (coords, values)`` from the
    move's last step (None, or walkers of another shape: everything recomputed)."""
    if kept is None or kept[0].shape != coords.shape:
        return compute(coords)
    known, values = kept
    moved = np.any(coords != known, axis=1)
    if moved.any():
        values = values.copy()
        values[moved] = compute(coords[moved])
    return values


class HamiltonianMove(emcee.moves.Move):
    """Hamiltonian Monte Carlo, each walker a chain of its own: ``n_leapfrog`` leapfrog steps of size ε on
    ``H(θ, p) = −logp(θ) + |p|²/2`` (identity mass: for coordinates whitened so the target is roughly standard
    normal), then a Metropolis accept of ``exp(−ΔH)`` (Neal 2011, "MCMC using Hamiltonian dynamics").

    ε is ``step_size · (1 + jitter · v)``, v uniform on [−1, 1], drawn per walker and step independently of the
    state (so the move stays reversible), which breaks the periodic orbits a fixed trajectory length can fall
    into. Gradients come from :func:`~sgprob.logdensity.logp_and_grad_batch` of ``density``, the target the
    sampler is built on, all walkers in one call per leapfrog step; the gradient at the walkers is kept from
    the move's last step and recomputed only for walkers another move has moved. A trajectory that leaves the
    support (a non-finite value or gradient) is rejected. Draws come from emcee's RandomState.

    Unlike the ensemble moves it costs ``n_leapfrog`` gradient evaluations per walker and step; it follows a
    curved or strongly correlated posterior where a random walk diffuses and an independence proposal sticks.
    :func:`tune_step_size` adapts ε in a warm-up.
    """

    def __init__(self, density: LogDensity, step_size: float, n_leapfrog: int, jitter: float = 0.2):
        if not (np.isfinite(step_size) and step_size > 0):
            raise InputError(f"step_size must be positive, got {step_size}")
        if int(n_leapfrog) < 1:
            raise InputError(f"n_leapfrog must be >= 1, got {n_leapfrog}")
        if not 0 <= jitter < 1:
            raise InputError(f"jitter must lie in [0, 1), got {jitter}")
        self.density = density
        self.step_size = float(step_size)
        self.n_leapfrog = int(n_leapfrog)
        self.jitter = float(jitter)
        self._walkers = None      # (coords, grad) after this move's last step
        self._target_accept = None    # set by tune_step_size while it adapts ε

    def propose(self, model, state):
        random = model.random
        n_walkers, n = state.coords.shape
        grad = recompute_moved(self._walkers, state.coords, lambda c: logp_and_grad_batch(self.density, c)[1])
        eps = self.step_size * (1.0 + self.jitter * (2.0 * random.rand(n_walkers, 1) - 1.0))
        momentum = random.randn(n_walkers, n)
        start_energy = state.log_prob - 0.5 * np.sum(momentum ** 2, axis=1)
        q = state.coords.copy()
        p = momentum + 0.5 * eps * grad
        ok = np.all(np.isfinite(grad), axis=1)
        for i in range(self.n_leapfrog):
            q = q + eps * p
            log_prob, g = logp_and_grad_batch(self.density, q)
            good = np.isfinite(log_prob) & np.all(np.isfinite(g), axis=1)
            ok &= good
            g[~good] = 0.0
            p = p + (eps if i < self.n_leapfrog - 1 else 0.5 * eps) * g
        with np.errstate(invalid="ignore"):
            log_ratio = np.where(ok, log_prob - 0.5 * np.sum(p ** 2, axis=1) - start_energy, -np.inf)
        accepted = np.log(random.rand(n_walkers)) < log_ratio
        if self._target_accept is not None:
            # The mean acceptance probability, less noisy than the accepted fraction.
            rate = float(np.mean(np.exp(np.minimum(np.nan_to_num(log_ratio, nan=-np.inf), 0.0))))
            self.step_size *= float(np.exp(rate - self._target_accept))
        new = self.update(state, emcee.State(q, log_prob=log_prob), accepted)
        self._walkers = (new.coords.copy(), np.where(accepted[:, None], g, grad))
        return new, accepted


def tune_step_size(state: EnsembleState, density: LogDensity, move: HamiltonianMove, n_steps: int,
                   target_accept: float = 0.9) -> EnsembleState:
    """Warm-up: ``n_steps`` steps of ``move`` alone, its step size multiplied after each by
    ``exp(a − target_accept)``, a the walkers' mean acceptance probability. Returns the ensemble after them; the
    move keeps the tuned step size, fixed from then on (the chain that follows is a Markov chain; the warm-up
    draws are not part of it).

    The leapfrog's error grows with ε, and the posterior's narrowest directions in the whitened coordinates
    vary from frame to frame: on the golf swing a fixed ε = 0.3 left one frame at an acceptance of 1.6 % (all
    moves) where most had ~60 %. The high default target keeps ε near 0.3 on those; at 0.65 it grew to
    0.42-0.51 and the chains' τ from 4-6 to 14-33 steps (``docs/uncertainty.md``).
    """
    if not 0 < target_accept < 1:
        raise InputError(f"target_accept must lie in (0, 1), got {target_accept}")
    if int(n_steps) < 1:
        return state
    move._target_accept = float(target_accept)
    try:
        state, _, _ = step(state, density, int(n_steps), moves=[move])
    finally:
        move._target_accept = None
    return state


def draw_metric(chain, shrinkage: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """``(mean (n,), factor (n, n))`` of the draws ``chain (steps, walkers, n)``: ``factor`` is the symmetric
    square root of their covariance with its eigenvalues pulled toward 1 by ``shrinkage``,
    ``λ' = (1 − s) λ + s``, so that ``u = mean + factor · v`` whitens coordinates already roughly standard.
    The shrinkage keeps ``factor`` invertible when the draws span fewer than n directions."""
    if not 0 < shrinkage <= 1:
        raise InputError(f"shrinkage must lie in (0, 1], got {shrinkage}")
    draws = np.asarray(chain, dtype=float).reshape(-1, np.shape(chain)[-1])
    lam, vec = np.linalg.eigh(np.cov(draws.T))
    lam = (1.0 - shrinkage) * np.maximum(lam, 0.0) + shrinkage
    return draws.mean(axis=0), (vec * np.sqrt(lam)) @ vec.T


def _make_sampler(state: EnsembleState, density: LogDensity, moves, pool) -> _Sampler:
    n = _check_density(density)
    if state.dim != n:
        raise InputError(f"state has dimension {state.dim} but density.dim is {n}")
    moves = default_moves() if moves is None else moves
    if pool is None:
        return _Sampler(state.n_walkers, n, density.logp_batch, moves=moves, vectorize=True, backend=_DoublingBackend())
    return _Sampler(state.n_walkers, n, density.logp, moves=moves, pool=pool, backend=_DoublingBackend())


def step(
    state: EnsembleState, density: LogDensity, n_steps: int = 1, moves=None, pool=None
) -> tuple[EnsembleState, np.ndarray, np.ndarray]:
    """Advance the ensemble ``n_steps`` steps; return ``(new_state, chain (n_steps, W, n), log_prob (n_steps, W))``."""
    if int(n_steps) < 1:
        raise InputError(f"n_steps must be >= 1, got {n_steps}")
    sampler = _make_sampler(state, density, moves, pool)
    last = sampler.run_mcmc(state._emcee_state(), int(n_steps), skip_initial_state_check=True)
    new = EnsembleState(np.array(last.coords), np.array(last.log_prob), sampler.rng_state())
    return new, sampler.get_chain(), sampler.get_log_prob()


def run(
    state: EnsembleState,
    density: LogDensity,
    min_steps: int = 500,
    max_steps: int = 20_000,
    tau_factor: float = 50.0,
    check_every: int = 100,
    tau_rtol: float = 0.01,
    moves=None,
    rng=None,
    progress: bool = False,
    pool=None,
    min_ess: float = 0.0,
    max_extra_steps: int = 0,
    restart_tau: float | None = None,
) -> SamplingResult:
    """Sample until the chain is ``tau_factor`` autocorrelation times long (see the module docstring).

    Parameters
    ----------
    state : from :func:`init` (or a previous result's ``state``).
    density : the target; ``logp_batch`` is called on half-ensembles ``(W/2, n)``.
    min_steps, max_steps : bounds on the number of steps. A run stopped by ``max_steps`` has
        ``converged=False``.
    check_every : τ is checked once ``min_steps`` is reached, then every ``check_every`` steps (skipping
        checks while the chain is clearly shorter than ``tau_factor · τ``). Each check costs an FFT of the
        whole chain; the 1 % stability rule needs checks this close together (estimates 10 % of the chain
        apart differ by more than 1 % from noise alone, which made runs 10x longer).
    tau_factor, tau_rtol : the convergence rule, ``n_steps > tau_factor · τ_i`` for every dimension i and
        ``|Δ max τ| / max τ < tau_rtol`` (the largest τ, which sets the length, changed by less than
        ``tau_rtol`` since the last check).
    moves : emcee moves (a move or a list of ``(move, weight)``); default :func:`default_moves`.
    rng : if given, re-seeds emcee's RandomState from it; otherwise the state's RNG state continues.
    progress : show a tqdm bar.
    pool : an object with ``map``; then ``density.logp`` is evaluated walker by walker through it.
    min_ess, max_extra_steps : a run that ends (by the τ rule or at ``max_steps``) with a smallest ESS, τ-based
        or bulk, below ``min_ess`` goes on until both reach ``min_ess`` (re-estimated after each extension,
        sized from the shortfall), at most to ``max_steps + max_extra_steps`` steps; ``converged`` stays what
        the τ rule said.
    restart_tau : if given, the run stops at a check whose largest τ exceeds it, with ``restarted=True``:
        for a caller that adapts its coordinates to the draws so far (a warm-up) and starts again, rather
        than run ``tau_factor`` long autocorrelation times in coordinates that mix slowly.
    """
    min_steps, max_steps, check_every = int(min_steps), int(max_steps), int(check_every)
    if not (2 <= min_steps <= max_steps):
        # τ needs at least two steps of chain.
        raise InputError(f"need 2 <= min_steps <= max_steps, got {min_steps}, {max_steps}")
    if check_every < 1:
        raise InputError(f"check_every must be >= 1, got {check_every}")
    if tau_factor <= 0 or tau_rtol <= 0:
        raise InputError("tau_factor and tau_rtol must be positive")
    if min_ess < 0 or int(max_extra_steps) < 0:
        raise InputError(f"min_ess and max_extra_steps must be >= 0, got {min_ess}, {max_extra_steps}")
    if rng is not None:
        state = replace(state, random_state=_seed_random_state(np.random.default_rng(rng)))
    sampler = _make_sampler(state, density, moves, pool)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_steps, unit="step", desc="mcmc")
    old_tau = None
    converged = restarted = False
    start = state._emcee_state()
    try:
        # Chunks keep emcee's storage near the steps actually run (it preallocates a whole call's length; the
        # _DoublingBackend at most doubles it).
        next_check = min_steps
        while sampler.iteration < max_steps:
            chunk = min(next_check, max_steps) - sampler.iteration
            sampler.run_mcmc(start, chunk, skip_initial_state_check=True)
            start = None
            if bar is not None:
                bar.update(chunk)
            tau = thinned_time(sampler.get_chain(), old_tau)
            finite = bool(np.all(np.isfinite(tau)))
            if finite and restart_tau is not None and tau.max() > restart_tau:
                restarted = True
                break
            if finite and old_tau is not None:
                # Stability is asked of the largest τ, the one that sets the length: with tens of
                # dimensions, the largest of their noisy relative changes passes a 10 % test by chance only.
                converged = bool(np.all(tau_factor * tau < sampler.iteration)
                                 and abs(old_tau.max() - tau.max()) < tau_rtol * tau.max())
                if converged:
                    break
            old_tau = tau
            next_check = sampler.iteration + check_every
            if finite:
                # The length rule cannot hold before tau_factor·τ steps: skip the checks until one
                # interval before that (each check costs O(chain length)).
                needed = check_every * int(tau_factor * tau.max() // check_every) - check_every
                next_check = max(next_check, needed)
        # The loop always ends with a check at the last step: tau is the whole chain's estimate.
        burn, thin, tau_after, ess = _post_burn_in(sampler, tau)
        limit = max_steps + int(max_extra_steps)
        while min_ess > 0 and not restarted and sampler.iteration < limit:
            draws = _diagnostic_draws(_retained(sampler, burn, thin))
            # (Fewer than 4 draws per walker have no bulk ESS: count it as none.)
            bulk = convergence.ess_bulk(draws) if draws.shape[1] >= 4 else np.zeros(draws.shape[-1])
            smallest = min(np.min(ess), np.min(bulk))
            if smallest >= min_ess:
                break
            # ESS grows about linearly with the post-burn-in length: size the extension by the shortfall
            # (10 % spare), at least one check interval.
            needed = burn + 1.1 * (sampler.iteration - burn) * min_ess / smallest if smallest > 0 else limit
            chunk = int(min(limit - sampler.iteration, max(check_every, math.ceil(needed) - sampler.iteration)))
            sampler.run_mcmc(None, chunk, skip_initial_state_check=True)
            if bar is not None:
                bar.update(chunk)
            burn, thin, tau_after, ess = _post_burn_in(sampler, thinned_time(sampler.get_chain(), tau_after))
    finally:
        if bar is not None:
            bar.close()

    n_steps = int(sampler.iteration)
    tau = tau_after
    # The rule was checked on the estimate of the check (whole chain, thinned); the τ reported is the
    # post-burn-in one, which can be a few per cent larger. The flag holds for the reported τ too.
    converged = converged and bool(np.all(tau_factor * tau < n_steps))
    chain = _retained(sampler, burn, thin)
    chain_lp = sampler.get_log_prob(discard=burn, thin=thin).T
    last = sampler.get_last_sample()
    final = EnsembleState(np.array(last.coords), np.array(last.log_prob), sampler.rng_state())
    between = _between_walkers(chain)
    return SamplingResult(
        chain=np.ascontiguousarray(chain),
        chain_log_prob=np.ascontiguousarray(chain_lp),
        acceptance_fraction=np.asarray(sampler.acceptance_fraction, dtype=float),
        tau=np.asarray(tau, dtype=float),
        ess=np.asarray(ess, dtype=float),
        **between,
        n_steps=n_steps,
        burn_in=burn,
        thin=thin,
        converged=converged,
        state=final,
        restarted=restarted,
    )


def _retained(sampler, burn: int, thin: int) -> np.ndarray:
    """(W, S_w, n) the walkers' draws after burn-in and thinning."""
    return np.swapaxes(sampler.get_chain(discard=burn, thin=thin), 0, 1)


_DIAGNOSTIC_DRAWS = 100


def _diagnostic_draws(chain: np.ndarray) -> np.ndarray:
    """At most ``_DIAGNOSTIC_DRAWS`` of ``chain (W, S_w, n)``'s draws per walker, evenly spaced: the convergence
    diagnostics' cost grows with the draws (~0.1 s for 300 per walker of 68 dimensions, a sixth of a quick
    frame's sampling), and a sub-sample's ESS can only be smaller."""
    return chain[:, ::math.ceil(chain.shape[1] / _DIAGNOSTIC_DRAWS)] if chain.shape[1] else chain


def _between_walkers(chain: np.ndarray) -> dict:
    """R̂ and bulk / tail ESS of ``chain (W, S_w, n)``'s :func:`_diagnostic_draws` (NaN when S_w < 4: too few
    draws to split)."""
    if chain.shape[1] < 4:
        nan = np.full(chain.shape[-1], np.nan)
        return {"rhat": nan, "ess_bulk": nan.copy(), "ess_tail": nan.copy()}
    return convergence.summary(_diagnostic_draws(chain))


def _post_burn_in(sampler, tau_full) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Burn-in, thinning, τ and ESS after burn-in of a sampler's chain, given the whole chain's τ."""
    n_steps = int(sampler.iteration)
    if np.all(np.isfinite(tau_full)):
        burn = math.ceil(2.0 * tau_full.max())
        thin = max(1, int(0.5 * tau_full.min()))
    else:
        burn, thin = n_steps // 2, 1
    # An unconverged short run may have 2τ > n_steps; keep at least the second half, and two steps for τ.
    burn = min(burn, n_steps // 2, n_steps - 2)
    tau = thinned_time(sampler.get_chain(discard=burn), tau_full)
    return burn, thin, tau, sampler.nwalkers * (n_steps - burn) / tau


def sample(density: LogDensity, center, scale=1e-3, n_walkers: int | None = None, rng=None, **run_kwargs
           ) -> SamplingResult:
    """:func:`init` then :func:`run`, with one seed."""
    rng = np.random.default_rng(rng)
    return run(init(density, center, scale, n_walkers, rng), density, **run_kwargs)


def to_inference_data(result: SamplingResult, names: Sequence[str] | ParameterLayout | None = None):
    """An ``arviz.InferenceData`` of the retained draws; ArviZ chains are the walkers.

    ``names``: one name per dimension, or a :class:`ParameterLayout` (one variable per block, with a
    ``<block>_dim`` dimension), or None for ``theta`` with one ``theta_dim`` dimension.
    """
    import arviz as az

    chain = result.chain
    n = chain.shape[-1]
    if names is None:
        posterior = {"theta": chain}
        dims = {"theta": ["theta_dim"]}
    elif isinstance(names, ParameterLayout):
        if names.size != n:
            raise InputError(f"layout has size {names.size} but the samples have dimension {n}")
        posterior = {b: chain[..., sl] for b, sl in names.slices.items()}
        dims = {b: [f"{b}_dim"] for b in names.names}
    else:
        names = list(names)
        if len(names) != n or len(set(names)) != n:
            raise InputError(f"names must be {n} distinct strings, got {len(names)}")
        posterior = {str(nm): chain[..., i] for i, nm in enumerate(names)}
        dims = None
    return az.from_dict(
        posterior=posterior,
        sample_stats={"lp": result.chain_log_prob},
        dims=dims,
        attrs={"n_steps": result.n_steps, "burn_in": result.burn_in, "thin": result.thin,
               "converged": int(result.converged), "sampler": "emcee"},
    )


def spawn_generators(seed, n: int) -> list:
    """``n`` independent Generators from ``numpy.random.SeedSequence(seed).spawn(n)`` (``seed``: int,
    SeedSequence, Generator - which draws the root seed - or None)."""
    if seed is None or isinstance(seed, (int, np.integer)):
        seq = np.random.SeedSequence(seed)
    elif isinstance(seed, np.random.SeedSequence):
        seq = seed
    elif isinstance(seed, np.random.Generator):
        seq = np.random.SeedSequence(int(seed.integers(0, 2**63)))
    else:
        raise InputError(f"seed must be an int, SeedSequence, Generator or None, got {type(seed).__name__}")
    return [np.random.default_rng(s) for s in seq.spawn(int(n))]


def map_frames(func: Callable, items: Iterable, n_jobs: int | None = None, seed=None) -> list:
    """``[func(item, rng_i) for item in items]`` over processes, with a deterministic Generator per item.

    ``rng_i`` comes from ``numpy.random.SeedSequence(seed).spawn(len(items))[i]``, so the results do not
    depend on ``n_jobs`` or on scheduling. ``func`` and the items must be picklable (a module-level
    function). ``n_jobs=None`` uses all cores; ``n_jobs=1`` runs in this process.
    """
    items = list(items)
    rngs = spawn_generators(seed, len(items))
    n_jobs = (os.cpu_count() or 1) if n_jobs is None else int(n_jobs)
    if n_jobs < 1:
        raise InputError(f"n_jobs must be >= 1, got {n_jobs}")
    if n_jobs == 1 or len(items) <= 1:
        return [func(it, r) for it, r in zip(items, rngs)]
    with ProcessPoolExecutor(max_workers=min(n_jobs, len(items))) as ex:
        return list(ex.map(func, items, rngs))
