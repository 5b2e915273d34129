"""Particle-filter tracking backend over the pose model (sequential importance resampling).

Online, one frame at a time::

    state = init(bundle, observations, rng=0)          # static pieces, MAP tracker for the first frames
    for t in range(T):
        state, frame = step(state, uv[t], confidence[t])  # -> FrameSummary (mean, quantiles, ess, ...)

or ``track(bundle, observations, n_particles=1000, rng=0)`` -> :class:`~sgprob.results.TrackingResult`.

State. Each particle is ``φ = [G (6), δ (D), x (q)]`` (laid out like ``frame_layout(D, q)``, with δ in
the pose block), the non-centred coordinates of :class:`sgprob.inference.coordinates.DeltaCoordinates`:
``y = f(x) + σ(x)/W ⊙ δ``. In φ the eq. 5 prior ``exp(−L(x, y))`` - a normalised density
``p(y | x) p(x)`` - is exactly ``N(δ; 0, I) N(x; 0, I)`` (the ``(D/2) ln σ²(x)`` term of L cancels the
Jacobian ``|dy/dδ| = Π σ(x)/W``), so sampling in φ targets the same posterior as sampling θ = [G, y, x]
under eq. 5, while the pose block is unit-scaled (in y the prior is 1-2 orders of magnitude stiffer
than the image). Without a prior (``use_prior=False``) the pose block is y itself and there is no x.

Model (a Feynman-Kac model with the structure of paper eqs. 8-11: dynamics x potentials):
- dynamics, per particle history: damped constant velocity on G (``G_{t−1} + κ_G (G_{t−1} − G_{t−2})``
  ``+ (1 − κ_G) drift``, the velocity decaying toward the exemplar's as in the MAP tracker, noise ``sigma_G``) and on x (``κ_x``, ``sigma_x``), a random walk on δ (``sigma_delta``; the prior
  potential below keeps it near 0); without a prior, constant velocity on y (eq. 11);
- potential of frame t: the reprojection likelihood (eq. 12) times the pose prior
  ``N(δ; 0, I) N(x; 0, I)`` (= ``PosePrior(variance_weight=0)`` evaluated at θ(φ)).
- frame 0: ``G_0 ~ N(G_init, init_sigma_G)`` around the observation file's ``init`` root pose
  (without one, :func:`sgprob.inference.map.root_from_image`'s placement).

Proposal. Frame t ≥ 1: the dynamics (bootstrap filter), optionally a mixture in which a fraction
``map_fraction`` of the particles draw their (G, x) block from ``N(φ_MAP, (map_spread · σ)²)`` around the
frame's MAP estimate (:func:`sgprob.inference.map.step`) - δ always comes from the dynamics, so the
correction ``log p_dyn,i(G, x) − log[(1 − α) p_dyn,i(G, x) + α N_MAP(G, x)]`` involves only that
block and is computed for every particle (the mixture density, not the component it came from: a
correct importance weight). Frames 0 and 1 (no velocity yet) always use a MAP-guided mixture:
frame 0 draws ``(1 − init_broad_fraction)`` of the particles around the MAP point and the rest from
a broad distribution (``G_0``'s prior, ``δ ~ N(0, I)``, x from the kernel density of the training
latents); frame 1 mixes the zero-velocity dynamics (sigmas × ``first_frame_sigma_scale``) with the
MAP point at fraction ``first_frame_map_fraction``. A frame with no visible keypoint has only the
prior potential: it is propagated by the dynamics (no MAP component) and flagged. "Frames 0 and 1" are the
first two frames that show a keypoint: the filter starts on the first such frame, and blank frames before it
report the frame-0 prior, drawn afresh (without a pose prior, y's is ``N(neutral_pose, neutral_sd²)``).

Weights and resampling go through :mod:`sgprob.inference.particle` (ESS-triggered, filterpy's systematic
resampler by default, seeded from ``rng`` without touching numpy's global RNG).

Output per frame: the weighted posterior mean of every joint (``joints3d``), weighted 5 % / 95 %
quantiles of every coordinate, weighted means of G, y, x (``root`` via ``root_pose_from_channels`` of
the mean G), the ESS, whether it resampled, the log evidence increment and ``n_samples`` joint
sets drawn from the weighted particles (``samples3d``) for rendering.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.special import logsumexp

from sgprob.blas import single_blas_thread
from sgprob.densities import (
    PhasedRootDrift,
    PosePrior,
    ReprojectionLikelihood,
    frame_layout,
    no_prior_pose_sd,
    per_root_channel,
)
from sgprob.errors import InputError
from sgprob.inference import map as map_backend
from sgprob.inference import particle
from sgprob.inference.coordinates import DeltaCoordinates

__all__ = ["FrameSummary", "PFConfig", "PFModel", "PFState", "init", "step", "track"]

_LOG_2PI = np.log(2 * np.pi)


@dataclass(frozen=True)
class PFConfig:
    """Tuning of the particle filter (defaults are the ones benchmarked in ``docs/particle.md``).

    n_particles: particles N. sigma_px: keypoint noise (pixels); robust: Student-t ν or None.
    sigma_G: dynamics noise of the root per frame, ``(metres, radians)``; damping_G: velocity damping κ_G, one
        value or a pair ``(translation, rotation)``.
    sigma_x_fraction: latent dynamics noise per frame as a fraction of the training latents' standard
        deviation (per latent dimension); damping_x: κ_x.
    latent_jump: probability ε that a particle's latent jumps to a draw from the training latents'
        kernel density instead of following its dynamics (part of the model: the transition of x is the
        mixture ``(1 − ε) N(CV, σ_x²) + ε KDE``), so the filter can re-acquire a pose after a fast move.
    latent_prior: the latent part of the prior potential: 'kde' (kernel density of the training latents,
        bandwidth ``prior.latent_bandwidth()``) or 'gaussian' (eq. 5's ``N(x; 0, I)``; the SGPLVM's
        latents span ~±1, so x then drifts into regions far from every training pose where σ(x) is large
        and the image alone shapes the pose).
    sigma_delta: random-walk noise of δ per frame (δ is unit-scaled).
    sigma_y_fraction, sigma_y_floor: without a prior, the noise of y per frame (radians) as a fraction of
        the training poses' standard deviation, floored.
    first_frame_sigma_scale: the zero-velocity dynamics of frame 1 is this much looser.
    first_frame_map_fraction: fraction of frame-1 particles drawn around the MAP estimate.
    init_sigma_G: prior standard deviation of the frame-0 root around ``observations.init``, ``(m, rad)``.
    no_prior_pose_sd: without a prior, frame 0's pose has a Gaussian prior around the mean training pose with
        this many training standard deviations (floored at 0.1 rad), as ``McmcConfig.no_prior_pose_sd``: the image
        alone leaves directions of y free (all of them on a frame without keypoints), where a flat prior would
        make the weights favour the proposal's tails.
    init_broad_fraction: fraction of frame-0 particles drawn from the broad distribution.
    init_spread: frame-0 particles around the MAP point use ``init_spread`` × the dynamics sigmas.
    map_fraction: fraction α of the particles proposed around the MAP estimate for frames t ≥ 2 (0: off,
        and the MAP tracker is not run after frame 1). map_spread: their spread, × the dynamics sigmas.
    resample_threshold: resample when ESS < threshold · N. method: filterpy resampler.
    move_steps: random-walk Metropolis steps of the resample-move step applied to every particle of
        frames t ≥ 1 (0: off), targeting its own ``p_dyn(φ_t | history) × potentials``; each step costs
        one more batched evaluation of the potentials. move_scale: its proposal sd, × the dynamics sigmas.
    n_samples: joint sets per frame kept in ``samples3d`` (0: none; at most 200).
    summary_draws: the joint mean and quantiles are computed from this many systematic draws when there
        are more particles (all joints' kinematics for every particle would dominate the cost).
    map_config: the :class:`~sgprob.inference.map.MapConfig` of the guiding MAP tracker.
    """

    n_particles: int = 1000
    sigma_px: float = 3.0
    robust: float | None = None
    sigma_G: tuple[float, float] = (0.02, 0.03)
    damping_G: float | tuple[float, float] = 0.5
    sigma_x_fraction: float = 0.1
    damping_x: float = 0.5
    latent_jump: float = 0.1
    latent_prior: str = "kde"
    sigma_delta: float = 0.1
    sigma_y_fraction: float = 0.1
    sigma_y_floor: float = 0.01
    first_frame_sigma_scale: float = 3.0
    first_frame_map_fraction: float = 0.5
    init_sigma_G: tuple[float, float] = (0.5, 0.5)
    no_prior_pose_sd: float = 3.0
    init_broad_fraction: float = 0.2
    init_spread: float = 1.0
    map_fraction: float = 0.0
    map_spread: float = 1.0
    resample_threshold: float = 0.5
    method: str = "systematic"
    move_steps: int = 0
    move_scale: float = 0.1
    n_samples: int = 100
    summary_draws: int = 256
    map_config: map_backend.MapConfig | None = None

    def __post_init__(self):
        if int(self.n_particles) < 1:
            raise InputError(f"n_particles must be at least 1, got {self.n_particles}")
        for name in ("map_fraction", "latent_jump", "first_frame_map_fraction", "init_broad_fraction", "resample_threshold"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise InputError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if int(self.summary_draws) < max(1, int(self.n_samples)):
            raise InputError(f"summary_draws must be at least n_samples and 1, got {self.summary_draws}")
        if not 0 <= int(self.n_samples) <= 200:
            raise InputError(f"n_samples must lie in [0, 200], got {self.n_samples}")
        if self.latent_prior not in ("kde", "gaussian"):
            raise InputError(f"latent_prior must be 'kde' or 'gaussian', got {self.latent_prior!r}")
        if self.method not in particle.RESAMPLERS:
            raise InputError(f"unknown resampling method {self.method!r}; choose one of {sorted(particle.RESAMPLERS)}")
        if int(self.move_steps) < 0:
            raise InputError(f"move_steps must be >= 0, got {self.move_steps}")
        positive = [self.move_scale, self.sigma_delta, self.sigma_x_fraction, self.sigma_y_fraction, self.sigma_y_floor,
                    self.first_frame_sigma_scale, self.init_spread, self.map_spread, self.no_prior_pose_sd,
                    *self.sigma_G, *self.init_sigma_G]
        if not all(np.isfinite(v) and v > 0 for v in positive):
            raise InputError("the particle filter's noise levels and spreads must be positive")


@dataclass
class PFModel:
    """What is fixed over a sequence (built by :func:`init`).

    ``params``: the layout of φ (the pose block holds δ with a prior, y without). ``sigma (dim,)``: the
    dynamics noise of every entry of φ; ``damping (dim,)``: κ per entry (0 for δ: a random walk).
    ``neutral_pose (D,)``, ``neutral_sd (D,)``: the mean training pose and, without a prior, the sd of frame 0's
    pose prior around it (``PFConfig.no_prior_pose_sd``), which is also frame 0's broad pose without a guide.
    ``drift``, ``frame_time``: the MAP tracker's (:class:`~sgprob.densities.RootDrift`, toward which the damped
    root velocity decays, or None; seconds per frame).
    """

    skeleton: object
    layout: object
    camera: object
    keypoint_indices: np.ndarray
    prior: object | None
    params: object
    sigma: np.ndarray
    damping: np.ndarray
    root_init: np.ndarray
    init_sigma: np.ndarray
    config: PFConfig
    neutral_pose: np.ndarray
    neutral_sd: np.ndarray
    latent_kde: tuple = None
    joint_channels: tuple[np.ndarray, np.ndarray] = field(default=None)
    drift: object | None = None
    frame_time: float = 1.0 / 30.0


@dataclass
class PFState:
    """Filter state after ``t`` frames: the model, the particle set, and the guiding MAP tracker."""

    model: PFModel
    particles: particle.ParticleState
    map_state: map_backend.MapState | None
    t: int = 0
    seen: int = 0       # frames with a visible keypoint so far


@dataclass
class FrameSummary:
    """One frame's answer.

    ``joints3d (J, 3)`` weighted mean; ``q05``, ``q95 (J, 3)`` weighted quantiles; ``theta (dim,)`` weighted
    mean of ``[G, y, x]``; ``log_posterior`` (image + eq. 5 prior at ``theta``); ``ess``; ``resampled``;
    ``log_evidence`` (log p(z_t | z_<t) estimate); ``samples3d (S, J, 3)``; ``missing``; ``runtime_s``.
    """

    joints3d: np.ndarray
    q05: np.ndarray
    q95: np.ndarray
    theta: np.ndarray
    log_posterior: float
    ess: float
    resampled: bool
    log_evidence: float
    samples3d: np.ndarray
    missing: bool
    runtime_s: float


# ---------------------------------------------------------------------------- construction
def init(bundle, observations, use_prior: bool = True, config: PFConfig | None = None) -> PFState:
    """Build the filter for ``observations`` and a prior bundle (no frame is processed yet).

    Raises InputError for keypoint names unknown to the skeleton and for observations without an
    ``init`` root pose (frame 0's root prior is centred on it).
    """
    config = config or PFConfig()
    map_state = map_backend.init(bundle, observations, use_prior=use_prior, config=config.map_config)
    mm = map_state.model
    D = mm.train_y.shape[1]
    prior = mm.prior
    q = prior.latent_dim if prior is not None else 0
    params = frame_layout(D, q)
    sG = per_root_channel(config.sigma_G, "config.sigma_G")
    kappa_G = per_root_channel(config.damping_G, "config.damping_G")
    if prior is not None:
        s_pose = np.full(D, config.sigma_delta)
        s_x = config.sigma_x_fraction * np.asarray(prior.X, dtype=float).std(axis=0)
        kappa = np.r_[kappa_G, np.zeros(D), np.full(q, config.damping_x)]
    else:
        s_pose = np.maximum(config.sigma_y_fraction * mm.train_y.std(axis=0), config.sigma_y_floor)
        s_x = np.zeros(0)
        kappa = np.r_[kappa_G, np.ones(D)]
    sigma = np.r_[sG, s_pose, s_x]
    init_sigma = per_root_channel(config.init_sigma_G, "config.init_sigma_G")
    model = PFModel(mm.skeleton, mm.layout, mm.camera, mm.keypoint_indices, prior, params, sigma, kappa,
                    mm.root_init, init_sigma, config, mm.train_y.mean(axis=0),
                    no_prior_pose_sd(mm.train_y, config.no_prior_pose_sd), drift=mm.drift,
                    frame_time=mm.frame_time)
    model.joint_channels = _joint_channel_map(model)
    if prior is not None:
        model.latent_kde = _latent_kde(model)
    empty = particle.ParticleState(np.zeros((int(config.n_particles), params.size)), None,
                                   np.full(int(config.n_particles), -np.log(config.n_particles)), 0)
    return PFState(model, empty, map_state, 0)


def _joint_channel_map(model: PFModel) -> tuple[np.ndarray, np.ndarray]:
    """``(base (C,), index (6+D,))``: ``layout.join(G, y)`` is ``base`` with ``base[index] = [G, y]``."""
    D = model.params.sizes[1]
    base = np.asarray(model.layout.join(np.zeros((1, 6)), np.zeros((1, D))), dtype=float)[0]
    eye = np.eye(6 + D)
    probes = np.asarray(model.layout.join(eye[:, :6], eye[:, 6:]), dtype=float) - base
    return base, np.argmax(np.abs(probes), axis=1)


# ---------------------------------------------------------------------------- the model's pieces
def _drift_step(model: PFModel, particles: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """``(N, 6)``: each particle's root drift over the next frame (the MAP tracker's, ``map._drift_step``), from
    its states ``φ`` at the last two frames (a :class:`PhasedRootDrift` reads their poses y)."""
    G = particles[:, model.params.slices["G"]]
    if not isinstance(model.drift, PhasedRootDrift):
        # The mean drift reads no pose: skip the prior's prediction of the particles' poses.
        return model.drift.per_frame(G, model.frame_time)
    y = model.params.slices["y"]
    return model.drift.per_frame(G, model.frame_time, to_theta(model, particles)[:, y], to_theta(model, previous)[:, y])


def to_theta(model: PFModel, phi: np.ndarray) -> np.ndarray:
    """``θ = [G, y, x]`` ``(N, dim)`` of particles ``φ = [G, δ, x]`` ``(N, dim)``: ``y = f(x) + σ(x)/W ⊙ δ``."""
    if model.prior is None:
        return phi
    return DeltaCoordinates(model.prior, model.params).theta_and_variance(phi)[0]


def _prior_potential(model: PFModel, phi: np.ndarray, first: bool = False) -> np.ndarray:
    """Log prior potential ``(N,)`` of particles: ``log N(δ; 0, I)`` plus ``log N(x; 0, I)`` (eq. 5,
    ``latent_prior='gaussian'``) or the log kernel density of the training latents (``'kde'``), up to
    a constant. Without a prior: zeros, except on frame 0 (``first``), whose pose has no dynamics and gets
    ``log N(y; neutral_pose, neutral_sd²)``."""
    if model.prior is None:
        if first:
            return _log_normal(phi[:, model.params.slices["y"]], model.neutral_pose, model.neutral_sd)
        return np.zeros(len(phi))
    sl = model.params.slices
    value = -0.5 * np.sum(phi[:, sl["y"]] ** 2, axis=1)
    if model.config.latent_prior == "kde":
        return value + model.latent_kde[1](phi[:, sl["x"]])
    return value - 0.5 * np.sum(phi[:, sl["x"]] ** 2, axis=1)


def _joints(model: PFModel, theta: np.ndarray) -> np.ndarray:
    """All skeleton joints ``(N, J, 3)`` of parameter vectors ``θ (N, dim)``."""
    base, index = model.joint_channels
    channels = np.broadcast_to(base, (len(theta), base.size)).copy()
    sl = model.params.slices
    channels[:, index] = np.concatenate([theta[:, sl["G"]], theta[:, sl["y"]]], axis=1)
    return model.skeleton.forward(channels)


def _log_normal(values: np.ndarray, mean, sd) -> np.ndarray:
    """Row-wise log density ``(N,)`` of ``N(mean, diag(sd²))`` at ``values (N, m)``; mean broadcasts."""
    z = (values - mean) / sd
    return -0.5 * np.sum(z * z, axis=1) - np.sum(np.log(sd)) - 0.5 * values.shape[1] * _LOG_2PI


def _latent_kde(model: PFModel):
    """(sampler(n, rng) -> (n, q), log density (n, q) -> (n,)) of the training latents' kernel estimate."""
    X = np.asarray(model.prior.X, dtype=float)
    h = float(model.prior.latent_bandwidth())

    def log_density(x):
        d2 = np.sum((x[:, None, :] - X[None]) ** 2, axis=2)
        q = X.shape[1]
        return logsumexp(-0.5 * d2 / h**2, axis=1) - np.log(len(X)) - q * np.log(h) - 0.5 * q * _LOG_2PI

    def sample(n, rng):
        return X[rng.integers(0, len(X), size=n)] + h * rng.standard_normal((n, X.shape[1]))

    return sample, log_density


def _first_proposal(model: PFModel, guide: np.ndarray | None):
    """Frame 0: a mixture of ``N(guide, (init_spread σ)²)`` (fraction ``1 − init_broad_fraction``; none
    without a guide) and a broad distribution: ``G ~ p_0(G)``, and δ ~ N(0, I), x from the training
    latents' kernel density (with a prior) or y around the guide's / first training pose (without).
    The correction is ``log p_0(G) − log q(φ)``: the potential supplies the prior of the pose block."""
    cfg = model.config
    sl = model.params.slices
    beta = 1.0 if guide is None else cfg.init_broad_fraction
    tau = cfg.init_spread * model.sigma
    D = model.params.sizes[1]
    if model.prior is not None:
        kde_sample, kde_log_density = model.latent_kde
        pose_centre, pose_sd = np.zeros(D), np.ones(D)
    elif guide is not None:
        pose_centre, pose_sd = guide[sl["y"]], cfg.first_frame_sigma_scale * model.sigma[sl["y"]]
    else:
        # Unguided (no keypoint visible), the broad pose is frame 0's pose prior itself: the weights are flat.
        pose_centre, pose_sd = model.neutral_pose, model.neutral_sd

    def log_p0(phi):
        return _log_normal(phi[:, sl["G"]], model.root_init, model.init_sigma)

    def broad_log_density(phi):
        out = log_p0(phi) + _log_normal(phi[:, sl["y"]], pose_centre, pose_sd)
        return out + kde_log_density(phi[:, sl["x"]]) if model.prior is not None else out

    def propose(particles, previous, rng):
        n = particles.shape[0]
        phi = np.empty_like(particles)
        phi[:, sl["G"]] = model.root_init + model.init_sigma * rng.standard_normal((n, 6))
        phi[:, sl["y"]] = pose_centre + pose_sd * rng.standard_normal((n, D))
        if model.prior is not None:
            phi[:, sl["x"]] = kde_sample(n, rng)
        if beta == 1.0:
            return phi, log_p0(phi) - broad_log_density(phi)
        guided = rng.random(n) >= beta
        phi[guided] = guide + tau * rng.standard_normal((int(guided.sum()), phi.shape[1]))
        log_guided = np.log1p(-beta) + _log_normal(phi, guide, tau)
        log_q = np.logaddexp(log_guided, np.log(beta) + broad_log_density(phi)) if beta > 0 else log_guided
        return phi, log_p0(phi) - log_q

    return propose


def _dynamics_proposal(model: PFModel, second: bool, guide: np.ndarray | None, alpha: float):
    """Frames after the first: the (damped constant-velocity / random-walk) dynamics, mixed with N(guide, ·) on
    the (G, x) block at fraction ``alpha``; the correction is ``log p_dyn,i(G, x) − log q_i(G, x)``. ``second``:
    the frame after the first one the filter started on, whose dynamics are the looser zero-velocity ones.

    Returns ``(propose, log_transition)``; ``log_transition(φ (N, dim), ancestors (N,))`` is the log
    dynamics density of φ given the history of particle ``ancestors[i]`` of the last ``propose`` call
    (for the resample-move step)."""
    cfg = model.config
    sl = model.params.slices
    scale = cfg.first_frame_sigma_scale if second else 1.0
    sigma = scale * model.sigma
    gx = np.r_[np.arange(model.params.size)[sl["G"]], np.arange(model.params.size)[sl.get("x", slice(0, 0))]]
    tau = cfg.map_spread * model.sigma[gx]

    jump = model.config.latent_jump if model.prior is not None else 0.0
    if jump > 0:
        kde_sample, kde_log_density = model.latent_kde
        sl_x = np.arange(model.params.size)[sl["x"]]
        n_g = 6

    def log_dynamics(block, mean):
        """log p_dyn,i of the (G, x) block ``(N, 6+q)`` with the latent jump mixture."""
        if jump == 0:
            return _log_normal(block, mean[:, gx], sigma[gx])
        log_x = np.logaddexp(np.log1p(-jump) + _log_normal(block[:, n_g:], mean[:, sl_x], sigma[sl_x]),
                             np.log(jump) + kde_log_density(block[:, n_g:]))
        return _log_normal(block[:, :n_g], mean[:, :n_g], sigma[:n_g]) + log_x

    memo = {}
    pose = np.setdiff1d(np.arange(model.params.size), gx)

    def log_transition(phi, ancestors):
        mean = memo["mean"][ancestors]
        return log_dynamics(phi[:, gx], mean) + _log_normal(phi[:, pose], mean[:, pose], sigma[pose])

    def propose(particles, previous, rng):
        # The second frame has one predecessor only: zero velocity.
        first = second or previous is None
        prev2 = particles if first else previous
        mean = particles + model.damping * (particles - prev2)
        if model.drift is not None and not first:
            mean[:, sl["G"]] += (1.0 - model.damping[sl["G"]]) * _drift_step(model, particles, prev2)
        memo["mean"] = mean
        n = particles.shape[0]
        new = mean + sigma * rng.standard_normal(particles.shape)
        if jump > 0:
            jumped = rng.random(n) < jump
            new[np.ix_(jumped, sl_x)] = kde_sample(int(jumped.sum()), rng)
        if guide is None or alpha == 0.0:
            return new
        guided = rng.random(n) < alpha
        block = new[:, gx]
        block[guided] = guide[gx] + tau * rng.standard_normal((int(guided.sum()), gx.size))
        new[:, gx] = block
        log_dyn = log_dynamics(block, mean)
        log_map = _log_normal(block, guide[gx], tau)
        log_q = np.logaddexp(np.log1p(-alpha) + log_dyn, np.log(alpha) + log_map) if alpha < 1 else log_map
        return new, log_dyn - log_q

    return propose, log_transition


# ---------------------------------------------------------------------------- one frame
def step(state: PFState, uv, confidence, rng=None) -> tuple[PFState, FrameSummary]:
    """Filter one frame: ``uv (K, 2)`` pixels (NaN where missing), ``confidence (K,)``.

    Returns the new state (the input is not modified) and the frame's :class:`FrameSummary`.
    """
    model = state.model
    cfg = model.config
    started = time.perf_counter()
    rng = np.random.default_rng(rng)
    K = len(model.keypoint_indices)
    uv = np.asarray(uv, dtype=float)
    confidence = np.asarray(confidence, dtype=float)
    if uv.shape != (K, 2) or confidence.shape != (K,):
        raise InputError(f"frame {state.t}: expected uv ({K}, 2) and confidence ({K},), "
                         f"got {uv.shape} and {confidence.shape}")
    likelihood = ReprojectionLikelihood(model.skeleton, model.layout, model.camera, model.keypoint_indices, uv,
                                        confidence, sigma=cfg.sigma_px, robust=cfg.robust, params=model.params)
    missing = likelihood.n_visible == 0
    t = state.t

    # The filter starts on the first frame that shows a keypoint (frame 0 unless it is blank): before it, a
    # blank frame's answer is the frame-0 prior itself, drawn afresh, since nothing has been seen to propagate.
    # The MAP tracker guides the first two frames that show keypoints, and every frame when map_fraction > 0.
    map_state, guide = state.map_state, None
    starting, second = state.seen < 2, state.seen == 1
    alpha = cfg.first_frame_map_fraction if second else cfg.map_fraction
    if map_state is not None and (starting or cfg.map_fraction > 0):
        map_state = map_backend.step(map_state, uv, confidence)
        if not missing:
            guide = _to_phi(model, map_state.estimate.theta)
    else:
        map_state = None     # not needed any more: free its history
    move = None
    if state.seen == 0:
        propose = _first_proposal(model, guide)
    else:
        propose, log_transition = _dynamics_proposal(model, second, guide, alpha if guide is not None else 0.0)
        if cfg.move_steps > 0:
            def move(particles, previous, ancestors, rng):
                def log_target(phi):
                    potential = likelihood.logp_batch(to_theta(model, phi)) + _prior_potential(model, phi)
                    return potential + log_transition(phi, ancestors)
                return particle.metropolis(particles, log_target, cfg.move_scale * model.sigma, cfg.move_steps,
                                           rng)[0]

    last = {}   # θ of the weighted particles, reused by the summary (particle.step passes the same array)

    def log_weight(phi):
        last["phi"], last["theta"] = phi, to_theta(model, phi)
        return likelihood.logp_batch(last["theta"]) + _prior_potential(model, phi, first=state.seen == 0)

    def summarize(phi):
        return last["theta"] if last.get("phi") is phi else to_theta(model, phi)

    new_particles, summary = particle.step(state.particles, propose, log_weight, rng,
                                           resample_threshold=cfg.resample_threshold, method=cfg.method,
                                           summarize=summarize, quantiles=None, move=move)
    theta_mean = summary.mean
    joints_mean, q05, q95, samples = _joint_summary(model, new_particles, summary.resampled, rng)
    log_post = likelihood.logp(theta_mean)
    if model.prior is not None:
        log_post += PosePrior(model.prior, model.params, 1.0).logp(theta_mean)
    frame = FrameSummary(joints_mean, q05, q95, theta_mean, float(log_post), summary.ess, summary.resampled,
                         summary.log_evidence, samples, missing, time.perf_counter() - started)
    return replace(state, particles=new_particles, map_state=map_state, t=t + 1, seen=state.seen + (not missing)), \
        frame


def _joint_summary(model: PFModel, state: particle.ParticleState, resampled: bool, rng):
    """Weighted mean, 5 % and 95 % quantiles ``(J, 3)`` of every joint, and ``samples3d (S, J, 3)``.

    Forward kinematics of all J joints (72 for the CMU golf BVH) for every particle would be the largest
    cost of a step, so with more than ``summary_draws`` particles the summaries are computed from a
    systematic resample of that size (its Monte Carlo error is that of one resampling step, small next
    to the particle set's own: the ESS is usually far below ``summary_draws``). A set that was just
    resampled is already such a sample, in ancestor order: evenly spaced members of it are used directly.
    """
    cfg = model.config
    n_j = len(model.skeleton.names)
    N = state.n_particles
    if N <= cfg.summary_draws:
        idx, w = np.arange(N), state.weights
    else:
        idx = np.arange(N) if resampled else particle.resample(state.weights, "systematic", rng)
        idx = idx[np.linspace(0, N - 1, cfg.summary_draws).round().astype(np.intp)]
        w = np.full(idx.size, 1.0 / idx.size)
    joints = _joints(model, to_theta(model, state.particles[idx]))           # (M, J, 3)
    mean = np.einsum("m,mja->ja", w / w.sum(), joints)
    q05, q95 = particle.weighted_quantile(joints, w, (0.05, 0.95))
    S = int(cfg.n_samples)
    if S == 0:
        return mean, q05, q95, np.zeros((0, n_j, 3))
    if N <= cfg.summary_draws:
        # Every (N/S)-th index of a systematic resample of size N is a systematic resample of size S.
        pick = particle.resample(w, "systematic", rng)
    else:
        pick = np.arange(idx.size)
    pick = pick[np.linspace(0, len(pick) - 1, S).round().astype(np.intp)]
    return mean, q05, q95, joints[pick]


def _to_phi(model: PFModel, theta: np.ndarray) -> np.ndarray:
    """``φ (dim,)`` of a parameter vector ``θ = [G, y, x] (dim,)`` (inverse of :func:`to_theta`)."""
    if model.prior is None:
        return np.array(theta, dtype=float)
    sl = model.params.slices
    mean, var = model.prior.predict(theta[sl["x"]])
    phi = np.array(theta, dtype=float)
    phi[sl["y"]] = (theta[sl["y"]] - mean) * model.prior.W / np.sqrt(var)
    return phi


def track(bundle, observations, use_prior: bool = True, rng=None, progress: bool = False,
          n_particles: int | None = None, config: PFConfig | None = None):
    """Track every frame of ``observations`` with the particle filter -> :class:`TrackingResult`.

    ``n_particles`` overrides ``config.n_particles``. ``rng``: seed or Generator; the result is a
    function of it (numpy's global RNG is neither used nor changed). ``use_prior=False``: image and
    dynamics only (``--no-prior``).
    """
    from sgprob.results import TrackingResult

    config = config or PFConfig()
    if n_particles is not None:
        config = replace(config, n_particles=int(n_particles))
    rng = np.random.default_rng(rng)
    state = init(bundle, observations, use_prior=use_prior, config=config)
    uv = np.asarray(observations.uv, dtype=float)
    conf = np.asarray(observations.confidence, dtype=float)
    frames = range(uv.shape[0])
    if progress:
        from tqdm import tqdm
        frames = tqdm(frames, desc=f"pf ({config.n_particles} particles)", unit="frame")
    summaries = []
    with single_blas_thread():
        for t in frames:
            state, frame = step(state, uv[t], conf[t], rng)
            summaries.append(frame)
    model = state.model
    sl = model.params.slices
    theta = np.array([f.theta for f in summaries]).reshape(len(summaries), model.params.size)
    position, rvec = model.skeleton.root_pose_from_channels(theta[:, sl["G"]])
    extras = {
        "ess": np.array([f.ess for f in summaries]),
        "resampled": np.array([f.resampled for f in summaries], dtype=bool),
        "log_evidence": np.array([f.log_evidence for f in summaries]),
        "missing_frames": np.array([t for t, f in enumerate(summaries) if f.missing], dtype=np.int64),
        "n_particles": np.array(config.n_particles),
    }
    if config.n_samples:
        extras["samples3d"] = np.stack([f.samples3d for f in summaries])
    return TrackingResult(
        joint_names=np.array(model.skeleton.names, dtype=np.str_),
        joints3d=np.stack([f.joints3d for f in summaries]),
        joints3d_q05=np.stack([f.q05 for f in summaries]),
        joints3d_q95=np.stack([f.q95 for f in summaries]),
        latent=theta[:, sl["x"]] if model.prior is not None else None,
        pose=theta[:, sl["y"]],
        root=np.concatenate([position, rvec], axis=-1),
        log_posterior=np.array([f.log_posterior for f in summaries]),
        runtime_s=np.array([f.runtime_s for f in summaries]),
        backend="pf",
        prior=getattr(model.prior, "kind", "none") if model.prior is not None else "none",
        extras=extras,
    )
