"""MCMC posterior sampling of the tracked pose (emcee), frame by frame (paper eqs. 8-12).

Each frame t has the posterior the MAP tracker (:mod:`sgprob.inference.map`) works with,
``p(G_t, y_t, x_t | I_t, θ̂_{t−1}, θ̂_{t−2}) ∝ p(I_t | G_t, y_t) · exp(−L(x_t, y_t)) · p_dyn(G_t, y_t | θ̂_{t−1}, θ̂_{t−2})``
(:class:`~sgprob.densities.FramePosterior`: reprojection likelihood, SGPLVM/PPCA pose prior, second-order
dynamics), conditioned - as in eq. 9 - on the previous frames' *MAP* estimates θ̂ (``history="map"``) or, by
default, on a Gaussian over the previous frames' states propagated from their draws (``history="gaussian"``,
:mod:`sgprob.inference.history`: p_dyn becomes the prediction with that Gaussian integrated out). Procedure::

    MAP pass (map.init / map.step over all frames)   -> θ̂_t for every t: start points (and, for "map", the conditioning)
    for every frame t ("map": independent given the θ̂, spread over processes by mcmc.map_frames;
                       "gaussian": in order, each frame's draws updating the next one's prediction):
        φ-density: θ = [G, y, x] -> φ = [G, δ, x], y = f(x) + σ(x)/W ⊙ δ, with log|det dθ/dφ|
        mode in φ (L-BFGS from θ̂_t), Laplace approximation there: φ = φ̂ + L u, u ≈ N(0, I)
        proposal: a Student-t on u, plus a t at each further mode that importance draws point to
            (mixture_proposal); walkers started from an importance resample of its draws
        emcee run of 16 walkers: independence move from that mixture with block-evaluated proposals
            (+ opt-in latent moves) + Hamiltonian Monte Carlo on u (or, local_move="random_walk", a Gaussian
            random walk); vectorize=True. Warm-up: the Hamiltonian step size tuned, then 50 steps whose
            draws re-whiten u (the Laplace fit is too narrow or off-centre on curved posteriors), then the step
            size tuned again
        run length from the integrated autocorrelation time (mcmc.run: > 50 τ and τ stable)
        outputs: posterior mean and 5 %/95 % quantiles of every joint coordinate, τ, ESS, acceptance

Why these coordinates (``docs/uncertainty.md``): in θ the prior term ``|W(y − f(x))|²/(2σ²(x))`` ties y to
a narrow tube around f(x) whose width σ(x)/W changes with x - a funnel. In φ the pose prior of eq. 5 becomes
exactly ``−|δ|²/2 − |x|²/2`` (its ``(D/2) ln σ²(x)`` term cancels against the Jacobian
``log|det dθ/dφ| = D ln σ(x) − Σ ln W``), so the funnel is gone and only the image and the dynamics bend
the posterior. emcee's moves are affine invariant, so the further linear whitening by the Laplace
approximation does not change their efficiency; it is what makes the fixed independence proposal
(a multivariate t on u, or a mixture of them) a good one, and that move is what brings τ down from hundreds of
steps (DEMove alone in 68 dimensions) to a few.

The pose prior is used with ``variance_weight = 1`` (eq. 5, the density of the generative model) by
default; the MAP tracker maximises a tempered objective (``MapConfig.variance_weight = 0.5``) whose mode
tracks better, but that is not the posterior of the model, and only the true posterior is calibrated.

The batched log density is the FramePosterior's own ``logp_batch``, whose image term evaluates the keypoints'
compiled forward kinematics (:class:`sgprob.mocap.keypoints.KeypointKinematics`); the Hamiltonian move's
batched gradient is :class:`_DeltaDensity`'s ``logp_and_grad_batch``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import emcee
import numpy as np
from scipy.optimize import minimize
from scipy.special import logsumexp

from sgprob.blas import single_blas_thread
from sgprob.densities import (
    FramePosterior,
    PosePrior,
    ReprojectionLikelihood,
    no_prior_pose_sd,
    per_root_channel,
)
from sgprob.errors import InputError
from sgprob.inference import map as map_backend
from sgprob.inference import mcmc
from sgprob.inference.coordinates import DeltaCoordinates
from sgprob.inference.history import GaussianHistory, gaussian_transport
from sgprob.logdensity import (
    ParameterLayout,
    Reparametrized,
    as_theta,
    as_thetas,
    logp_and_grad_batch,
)

__all__ = [
    "CalibrationResult",
    "CalibrationSetup",
    "FrameSamples",
    "GaussianBlockPrior",
    "LatentPriorMove",
    "McmcConfig",
    "StudentIndependenceMove",
    "TrainingLatentPrior",
    "calibrate",
    "calibration_problem",
    "calibration_quantities",
    "calibration_setup",
    "delta_density",
    "laplace",
    "mixture_proposal",
    "sample_frame",
    "track",
    "uniform_histogram",
]


@dataclass(frozen=True)
class McmcConfig:
    """Tuning of the MCMC tracker (defaults measured in ``docs/uncertainty.md``).

    map_config: configuration of the MAP pass and of the frame posterior's likelihood and dynamics.
    history: what frame t's dynamics are conditioned on. ``"gaussian"`` (default): a Gaussian over the
        states of frames t−1 and t−2, propagated from their posterior draws (:mod:`sgprob.inference.history`;
        frames sampled in sequence); ``"map"``: their MAP estimates, as printed in eq. 9 (frames independent
        given them, spread over processes by ``n_jobs``), whose intervals under-cover on whole sequences
        because a track error is taken as certain (``docs/uncertainty.md``).
    lag: fixed-lag smoothing (``history="gaussian"`` only): each frame's reported posterior is conditioned
        on the images of the next ``lag`` frames as well, by mapping its draws of ``[G, y]`` from the filtered
        Gaussian moments onto the smoothed ones that the history carries (:func:`_smooth_summary`;
        0 = filtering only). The last frames of a sequence get the lag there is.
    variance_weight: weight of the prior's ``(D/2) ln σ²(x)`` term in the *sampled* posterior (1 = eq. 5).
    n_walkers: walkers of the ensemble (a run's cost is linear in walkers, its length - 50 τ - is not).
        With fewer than ``2·dim`` the local move is a Gaussian random walk instead of DEMove (:func:`_moves`).
    independence_weight: probability of the Student-t (mixture) independence move at a step.
    latent_weight: probability of a :class:`LatentPriorMove` (with a prior only; its two variants,
        δ kept and y kept, share it); the local move takes the remaining probability. Off by default:
        in tracking it lengthened the chains 1.3-1.6x for no change of coverage, and it only partly
        repairs the isotropic-latent calibration (``docs/uncertainty.md``); 0.1 (with
        ``independence_weight = 0.8``) is the setting measured there.
    proposal_df, proposal_scale: degrees of freedom and scale (in whitened units) of that proposal's t's.
    proposal_components, proposal_draws, mode_separation: at most this many t's in the proposal, this
        many importance draws per round of :func:`mixture_proposal`, and the distance (whitened units)
        below which a mode found counts as one already there.
    latent_modes: opt-in (0: off): before those rounds, search for up to this many further modes from
        :func:`latent_candidates` (the training latents and draws of ``N(0, I)``, each with its pose f(x)) and add
        them to the proposal. For posteriors whose latent is weakly identified - eq. 5's ``N(0, I)`` latent far
        from the training latents - where the chain otherwise keeps to the latent mode it starts in
        (``docs/uncertainty.md``, "Calibration").
    local_move: the move that takes the probability the independence and latent moves leave:
        ``"hamiltonian"`` (the default since 2026-12-24: :class:`mcmc.HamiltonianMove` with ``hmc_leapfrog``
        leapfrog steps, in the whitened coordinates; its step size starts at ``hmc_step_size`` and is tuned to
        an acceptance of ``hmc_target_accept`` in ``hmc_warmup`` steps of the move alone before the run,
        :func:`mcmc.tune_step_size`) or ``"random_walk"`` (a Gaussian random walk, or DEMove with ``>= 2·dim``
        walkers, :func:`_moves`; with ``independence_weight = 0.9`` and ``min_steps = 200`` the default before).
        On the CMU golf and walk benchmark sequences the random walk left 4-17 frames of 80-102 with R̂ > 1.1,
        the default moves none (``docs/uncertainty.md``).
    hmc_metric_steps, hmc_metric_shrinkage: with the Hamiltonian move, a warm-up of that many steps of all the
        moves whose second half re-whitens the coordinates: their mean and covariance (eigenvalues pulled toward 1
        by the shrinkage, :func:`mcmc.draw_metric`) replace the Laplace fit's, for the Hamiltonian move's metric and
        the independence move's mixture alike; the step size is then tuned again. Where the posterior is wider or
        off-centre from the Laplace fit (draws with covariance eigenvalues up to 10-25 in its whitening on CMU golf
        frames) this took τ from 14-24 to 2-5 steps (``docs/uncertainty.md``). 0: off.
    rewarm_tau, rewarm_rounds: with that warm-up, a run whose largest τ exceeds ``rewarm_tau`` steps at a check
        of the run-length rule stops, its draws re-whiten the coordinates as a longer warm-up would, and the run
        starts again, at most ``rewarm_rounds`` times (``FrameSamples.rewarmed`` counts them). The steps spent count
        against ``max_steps``, and the new run is at least ``min_steps`` longer than them. A 50-step warm-up can miss
        a direction in which the posterior is far wider than the Laplace fit - on the demo's first frame, draws
        with a variance of 38 in its coordinates, τ ≈ 120 steps and 5000 steps run - and then the whole run mixes
        slowly; τ ≤ 10 at every check (the 50 τ rule met within 500 steps) leaves a run as it is
        (``docs/uncertainty.md``, "re-warming a slow run").
    block_steps: steps of independence proposals drawn and evaluated in one batch.
    min_steps, max_steps, check_every, tau_factor, tau_rtol: run-length rule of :func:`mcmc.run`.
    min_ess, ess_extension: opt-in (``min_ess = 0``: off): a frame that ends with fewer than ``min_ess``
        effective samples, τ-based or bulk (e.g. 200, the issue's target), runs on to get them, up to
        ``max_steps · (1 + ess_extension)`` steps in all (:func:`mcmc.run`); ``converged`` stays the τ rule's.
        Off by default: on the hardest frames the longer chains also find longer τ, so some still end below
        200, and single frames take 5-9 s (``docs/uncertainty.md``).
    refine_iters: L-BFGS iterations to move the MAP point to the mode of the sampled φ-density.
    hessian_step: finite-difference step of the Laplace Hessian (in φ units).
    n_store: posterior draws stored per frame (``samples3d``, ``samples_latent``; 0 stores none).
    n_summary: draws (at most) used for the joint means and quantiles.
    no_prior_pose_sd: with ``use_prior=False`` frame 0 has no dynamics and its posterior is improper in
        the directions the image does not see; a Gaussian on y around the training mean with this many
        training standard deviations (floored at 0.1 rad) makes it proper.
    init_sigma_G: ``(m, rad)``: a frame 0 with fewer than 4 visible keypoints (``map.ROOT_KEYPOINTS``, what
        places a rigid body) has neither an image nor dynamics that place the root, so its root gets a Gaussian
        prior around the observation file's ``init`` root pose (or the root the tracker placed from the first
        frame that shows enough) with these standard deviations, as the particle filter's frame 0 has
        (``PFConfig.init_sigma_G``); without it that frame's posterior is improper or nearly so (one keypoint:
        roots kilometres away).
    """

    map_config: map_backend.MapConfig = field(default_factory=map_backend.MapConfig)
    history: str = "gaussian"
    lag: int = 0
    variance_weight: float = 1.0
    n_walkers: int = 16
    independence_weight: float = 0.5
    latent_weight: float = 0.0
    proposal_df: float = 30.0
    proposal_scale: float = 1.0
    proposal_components: int = 4
    latent_modes: int = 0
    proposal_draws: int = 1024
    mode_separation: float = 1.0
    local_move: str = "hamiltonian"
    hmc_step_size: float = 0.3
    hmc_leapfrog: int = 14
    hmc_warmup: int = 10
    hmc_target_accept: float = 0.9
    hmc_metric_steps: int = 50
    hmc_metric_shrinkage: float = 0.05
    rewarm_tau: float = 10.0
    rewarm_rounds: int = 1
    block_steps: int = 64
    min_steps: int = 100
    max_steps: int = 5000
    min_ess: float = 0.0
    ess_extension: float = 1.0
    check_every: int = 50
    tau_factor: float = 50.0
    tau_rtol: float = 0.1
    refine_iters: int = 50
    hessian_step: float = 1e-4
    n_store: int = 200
    n_summary: int = 2000
    no_prior_pose_sd: float = 3.0
    init_sigma_G: tuple[float, float] = (0.5, 0.5)

    def __post_init__(self):
        if not np.all(per_root_channel(self.init_sigma_G, "init_sigma_G") > 0):
            raise InputError(f"init_sigma_G must be positive, got {self.init_sigma_G}")
        if int(self.n_walkers) < 2:
            raise InputError(f"n_walkers must be >= 2, got {self.n_walkers}")
        if int(self.proposal_components) < 1 or int(self.proposal_draws) < 1:
            raise InputError("proposal_components and proposal_draws must be >= 1, got "
                             f"{self.proposal_components} and {self.proposal_draws}")
        if self.history not in ("map", "gaussian"):
            raise InputError(f"history must be 'map' or 'gaussian', got {self.history!r}")
        if int(self.lag) < 0 or (int(self.lag) > 0 and self.history != "gaussian"):
            raise InputError(f"lag must be >= 0, and > 0 only with history='gaussian'; got {self.lag} with "
                             f"history={self.history!r}")
        if int(self.latent_modes) < 0:
            raise InputError(f"latent_modes must be >= 0, got {self.latent_modes}")
        if self.min_ess < 0 or self.ess_extension < 0:
            raise InputError(f"min_ess and ess_extension must be >= 0, got {self.min_ess} and {self.ess_extension}")
        if self.local_move not in ("random_walk", "hamiltonian"):
            raise InputError(f"local_move must be 'random_walk' or 'hamiltonian', got {self.local_move!r}")
        if not (self.hmc_step_size > 0 and int(self.hmc_leapfrog) >= 1 and int(self.hmc_warmup) >= 0
                and 0 < self.hmc_target_accept < 1):
            raise InputError("need hmc_step_size > 0, hmc_leapfrog >= 1, hmc_warmup >= 0 and hmc_target_accept in "
                             f"(0, 1); got {self.hmc_step_size}, {self.hmc_leapfrog}, {self.hmc_warmup}, "
                             f"{self.hmc_target_accept}")
        if not self.rewarm_tau > 0 or int(self.rewarm_rounds) < 0:
            raise InputError(f"need rewarm_tau > 0 and rewarm_rounds >= 0; got {self.rewarm_tau}, {self.rewarm_rounds}")
        if int(self.hmc_metric_steps) < 0 or not 0 < self.hmc_metric_shrinkage <= 1:
            raise InputError("need hmc_metric_steps >= 0 and hmc_metric_shrinkage in (0, 1]; got "
                             f"{self.hmc_metric_steps}, {self.hmc_metric_shrinkage}")
        if min(self.independence_weight, self.latent_weight) < 0 or self.independence_weight + self.latent_weight > 1:
            raise InputError("independence_weight and latent_weight must be >= 0 and sum to at most 1, got "
                             f"{self.independence_weight} and {self.latent_weight}")


# ---------------------------------------------------------------------------------------- densities
class GaussianBlockPrior:
    """``log N(θ[block]; mean, diag(sd²))`` (unnormalised) over the frame's θ: a Gaussian on one block.

    Used for the root prior of the simulation-based calibration (G drawn around a fixed root) and to make
    the no-prior frame-0 posterior proper. ``mean``, ``sd``: scalars or ``(size of block,)``.
    """

    def __init__(self, params: ParameterLayout, block: str, mean, sd):
        if block not in params.slices:
            raise InputError(f"unknown block {block!r}; the layout has {list(params.names)}")
        self.params = params
        self.dim = params.size
        self._sl = params.slices[block]
        n = self._sl.stop - self._sl.start
        try:
            self.mean = np.broadcast_to(np.asarray(mean, dtype=float), (n,)).copy()
            self.sd = np.broadcast_to(np.asarray(sd, dtype=float), (n,)).copy()
        except ValueError:
            raise InputError(f"mean and sd must be scalars or ({n},)") from None
        if not np.all(np.isfinite(self.sd) & (self.sd > 0)) or not np.all(np.isfinite(self.mean)):
            raise InputError("sd must be positive and finite, mean finite")

    def logp_batch(self, thetas) -> np.ndarray:
        z = (as_thetas(thetas, self.dim)[:, self._sl] - self.mean) / self.sd
        return -0.5 * np.sum(z * z, axis=1)

    def logp(self, theta) -> float:
        return float(self.logp_batch(as_theta(theta, self.dim)[None])[0])

    def logp_and_grad_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        thetas = as_thetas(thetas, self.dim)
        z = (thetas[:, self._sl] - self.mean) / self.sd
        grad = np.zeros(thetas.shape)
        grad[:, self._sl] = -z / self.sd
        return -0.5 * np.sum(z * z, axis=1), grad

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        value, grad = self.logp_and_grad_batch(as_theta(theta, self.dim)[None])
        return float(value[0]), grad[0]


class TrainingLatentPrior:
    """``log Σ_i N(x; x_i, h² I)`` over θ's latent block: a kernel density on the training latents.

    A component added to a posterior that already has the pose prior's ``|x|²/2``, so the latent
    density of the model becomes ``p(x) ∝ N(x; 0, I) · Σ_i N(x; x_i, h² I)``: the model of eq. 5
    restricted to where the training poses are (eq. 5 alone gives x the prior ``N(0, I)``, whose mass
    is mostly between the training latents, where σ(x) is ten times larger and the poses wild).
    For the simulation-based calibration in the regime tracking works in (:func:`calibrate`).
    ``centers (N, q)``: the training latents; ``bandwidth``: h (e.g. ``prior.latent_bandwidth()``).
    """

    def __init__(self, params: ParameterLayout, centers, bandwidth: float):
        self.params = params
        self.dim = params.size
        self._sl = params.slices["x"]
        self.centers = np.atleast_2d(np.asarray(centers, dtype=float))
        if self.centers.shape[1] != self._sl.stop - self._sl.start or not np.all(np.isfinite(self.centers)):
            raise InputError(f"centers must be finite, shape (N, {self._sl.stop - self._sl.start}), "
                             f"got {self.centers.shape}")
        if not (np.isfinite(bandwidth) and bandwidth > 0):
            raise InputError(f"bandwidth must be positive, got {bandwidth}")
        self.bandwidth = float(bandwidth)

    def _log_kernels(self, x):
        d = x[:, None, :] - self.centers[None]
        return -0.5 * np.sum(d * d, axis=-1) / self.bandwidth ** 2, d

    def logp_batch(self, thetas) -> np.ndarray:
        return logsumexp(self._log_kernels(as_thetas(thetas, self.dim)[:, self._sl])[0], axis=1)

    def logp(self, theta) -> float:
        return float(self.logp_batch(as_theta(theta, self.dim)[None])[0])

    def logp_and_grad_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        thetas = as_thetas(thetas, self.dim)
        log_k, d = self._log_kernels(thetas[:, self._sl])
        value = logsumexp(log_k, axis=1)
        grad = np.zeros(thetas.shape)
        grad[:, self._sl] = -np.einsum("bn,bnq->bq", np.exp(log_k - value[:, None]), d) / self.bandwidth ** 2
        return value, grad

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        value, grad = self.logp_and_grad_batch(as_theta(theta, self.dim)[None])
        return float(value[0]), grad[0]

    def sample(self, n: int, rng) -> np.ndarray:
        """``(n, q)`` exact draws of ``N(x; 0, I) · Σ_i N(x; x_i, h² I)`` (normalised): each product
        term is ``N(x_i; 0, (1 + h²) I) · N(x; x_i / (1 + h²), h² / (1 + h²) I)``."""
        s = 1.0 + self.bandwidth ** 2
        log_w = -0.5 * np.sum(self.centers ** 2, axis=1) / s
        w = np.exp(log_w - log_w.max())
        idx = rng.choice(len(self.centers), size=int(n), p=w / w.sum())
        return self.centers[idx] / s + self.bandwidth / np.sqrt(s) * rng.standard_normal((int(n), self.centers.shape[1]))


class _DeltaDensity(Reparametrized):
    """:func:`delta_density`'s density; its batched value and gradient evaluate the pose prior in φ in closed form.

    With ``y = f(x) + σ(x)/W ⊙ δ``, a :class:`PosePrior` of weight w (the frame posterior's ``prior_weight``)
    and variance weight v is ``w (−|δ|²/2 − v (D/2) ln σ²(x) − |x|²/2)``; with ``log|det dθ/dφ|`` that is
    ``−w (|δ|² + |x|²)/2 + (1 − w v)(D/2) ln σ²(x) − Σ ln W``: no second prediction of f and σ, and no
    ``pose_nll``, per batch of walkers (the prior's share of the sampler's time). The other components are
    evaluated at θ(φ) as usual; ``logp`` and ``logp_and_grad`` take the generic path (a test checks that both
    give the same values).
    """

    def __init__(self, posterior: FramePosterior, pose_prior: PosePrior, coords: DeltaCoordinates, ladj, grad_ladj):
        super().__init__(posterior, coords.to_theta, coords.to_phi, ladj,
                         vjp=coords.vjp, grad_log_abs_det_jac=grad_ladj)
        self._coords = coords
        self._log_w = float(np.sum(np.log(pose_prior.prior.W)))
        self._rest = [c for c in posterior.components if c is not pose_prior]
        self._weight = posterior.prior_weight
        self._pose_prior = pose_prior
        self._relief = (1.0 - self._weight * pose_prior.variance_weight) * 0.5 * pose_prior.prior.pose_dim

    def logp_batch(self, us) -> np.ndarray:
        u = as_thetas(us, self.dim, "us")
        theta, var = self._coords.theta_and_variance(u)
        lp = sum(np.asarray(c.logp_batch(theta), dtype=float) for c in self._rest)
        return lp + self._coords.extra(u, var, self._weight, self._relief) - self._log_w

    def logp_and_grad_batch(self, us) -> tuple[np.ndarray, np.ndarray]:
        """The batched value above and its gradient: the other components' θ-gradients pulled back to φ, plus
        the closed-form prior's own (one ``predict_grad`` for all of it)."""
        u = as_thetas(us, self.dim, "us")
        mean, var, dmean, dvar = self._pose_prior.prior.predict_grad(u[:, self._coords.params.slices["x"]])
        theta = self._coords.theta_at(u, mean, var)
        value, g = np.zeros(len(u)), np.zeros(u.shape)
        for c in self._rest:
            v, grad = logp_and_grad_batch(c, theta)
            value += v
            g += grad
        grad, extra = self._coords.pull_back(u, g, var, dmean, dvar, self._weight, self._relief)
        return value + extra - self._log_w, grad


def delta_density(posterior, prior, params: ParameterLayout) -> Reparametrized:
    """The posterior over ``φ = [G, δ, x]``, ``y = f(x) + σ(x)/W ⊙ δ``, with the change-of-variables term.

    ``log|det dθ/dφ| = Σ_i ln(σ(x)/W_i) = (D/2) ln σ²(x) − Σ_i ln W_i`` (dθ/dφ is block triangular with
    ``diag(σ(x)/W)`` on the δ block), so samples of φ mapped by ``to_theta`` are samples of the posterior.
    A :class:`FramePosterior` with one :class:`PosePrior` of ``prior`` gets the closed-form batched value of
    :class:`_DeltaDensity`.
    """
    coords = DeltaCoordinates(prior, params)
    sl_x = params.slices["x"]
    D = prior.pose_dim
    log_w = float(np.sum(np.log(prior.W)))

    def ladj(u):
        return 0.5 * D * np.log(prior.predict(np.asarray(u)[..., sl_x])[1]) - log_w

    def grad_ladj(u):
        u = np.asarray(u, dtype=float)
        _, var, _, dvar = prior.predict_grad(u[..., sl_x])
        g = np.zeros(u.shape)
        g[..., sl_x] = 0.5 * D * dvar / var[..., None]
        return g

    pose_priors = [c for c in getattr(posterior, "components", ()) if isinstance(c, PosePrior)]
    if isinstance(posterior, FramePosterior) and len(pose_priors) == 1 and pose_priors[0].prior is prior:
        return _DeltaDensity(posterior, pose_priors[0], coords, ladj, grad_ladj)
    return Reparametrized(posterior, coords.to_theta, coords.to_phi, ladj,
                          vjp=coords.vjp, grad_log_abs_det_jac=grad_ladj)


def laplace(density, center, step: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Laplace approximation at ``center (n,)``: returns ``(precision (n, n), scale (n, n))``.

    The Hessian comes from finite differences of ``logp_batch`` values in one batched call of
    ``n(n+1)/2 + n + 1`` points (much cheaper than n gradient evaluations here): central differences on
    the diagonal, forward differences ``f(x+h_i+h_j) − f(x+h_i) − f(x+h_j) + f(x)`` off it. The result
    only shapes the whitening and the independence proposal - the sampled density is exact - so the
    O(h) error of the forward differences is harmless. ``scale`` is ``V Λ^{-1/2}`` from the
    eigen-decomposition of the precision, with eigenvalues made positive (absolute value, floored at
    1e-8 of the largest) so that it is always a valid whitening.
    """
    x = np.asarray(center, dtype=float)
    n = x.size
    h = float(step)
    eye = np.eye(n) * h
    i, j = np.triu_indices(n, 1)
    values = density.logp_batch(np.vstack([x[None], x + eye, x - eye, x + eye[i] + eye[j]]))
    f0, fp, fm, fpp = values[0], values[1:n + 1], values[n + 1:2 * n + 1], values[2 * n + 1:]
    H = np.empty((n, n))
    H[np.arange(n), np.arange(n)] = (fp - 2 * f0 + fm) / h ** 2
    H[i, j] = H[j, i] = (fpp - fp[i] - fp[j] + f0) / (h * h)
    precision = -H
    if not np.all(np.isfinite(precision)):
        raise InputError("the log density is not finite around the mode; cannot build the Laplace approximation")
    lam, vec = np.linalg.eigh(0.5 * (precision + precision.T))
    lam = np.maximum(np.abs(lam), 1e-8 * np.abs(lam).max())
    return precision, vec / np.sqrt(lam)


class StudentIndependenceMove(emcee.moves.Move):
    """Independence Metropolis-Hastings move: every walker proposes a fresh draw from a fixed t mixture.

    ``q(u) = Σ_c π_c t_ν(u; a_c, c² B_c B_cᵀ)`` on the Laplace-whitened coordinates, a mixture of
    multivariate t's with ``ν = df`` and ``c = scale``; ``components``: ``[(a_c (n,), B_c (n, n), ln π_c),
    ...]`` (unnormalised weights), default one component ``(0, I, 0)`` - the t centred on the mode,
    ``q(u) ∝ (1 + |u|²/(ν c²))^{−(ν+n)/2}``. The acceptance ratio carries ``ln q(u) − ln q(u')``, so the
    move leaves any target invariant; it is efficient where the mixture is close to the target, and the
    t tails keep it safe where the target is wider. :func:`mixture_proposal` builds the components.

    The proposals do not depend on the walkers' positions, so the move draws them for ``block_steps``
    steps at once and evaluates their log density in one batched call (emcee's ``compute_log_prob``,
    vectorised): a small call's cost is dominated by numpy's per-call overhead.
    Only the accept/reject is done step by step.
    The chain is the one per-step proposals would give; only the order of the random draws differs.
    Proposals left over when the run stops are discarded. Draws come from emcee's RandomState.
    """

    def __init__(self, df: float = 8.0, scale: float = 1.1, block_steps: int = 64, components=None):
        if not (df > 0 and scale > 0):
            raise InputError(f"df and scale must be positive, got {df}, {scale}")
        if int(block_steps) < 1:
            raise InputError(f"block_steps must be >= 1, got {block_steps}")
        self.df = float(df)
        self.scale = float(scale)
        self.block_steps = int(block_steps)
        self.components = None if components is None else _Mixture(components)
        self._owner = None        # the sampler's compute_log_prob the buffered values belong to
        self._buffer = ()
        self._next = 0
        self._walkers = None      # (coords, ln q) of the walkers after this move's last step

    def _mixture(self, n: int) -> _Mixture:
        if self.components is None:
            self.components = _Mixture([(np.zeros(n), np.eye(n), 0.0)])
        if self.components.dim != n:
            raise InputError(f"the proposal's components have dimension {self.components.dim}, the walkers {n}")
        return self.components

    def log_q(self, u) -> np.ndarray:
        """``ln q(u)`` of the proposal for ``u (..., n)``, up to a constant shared by all components."""
        return self._mixture(u.shape[-1]).log_density(u, self.df, self.scale)

    def draw(self, random, k: int, n: int) -> np.ndarray:
        """``(k, n)`` proposals, from ``random`` (a numpy RandomState or Generator)."""
        return self._mixture(n).draw(random, k, self.df, self.scale)

    def _refill(self, model, n_walkers: int, n: int) -> None:
        proposals = self.draw(model.random, self.block_steps * n_walkers, n)
        log_prob, _ = model.compute_log_prob_fn(proposals)
        shape = (self.block_steps, n_walkers)
        self._buffer = (proposals.reshape(*shape, n), np.asarray(log_prob).reshape(shape),
                        self.log_q(proposals).reshape(shape))
        self._owner, self._next = model.compute_log_prob_fn, 0

    def propose(self, model, state):
        n_walkers, n = state.coords.shape
        if (self._owner != model.compute_log_prob_fn or self._next == self.block_steps
                or self._buffer[0].shape[1:] != (n_walkers, n)):
            self._refill(model, n_walkers, n)
        u, log_prob, log_q = (b[self._next] for b in self._buffer)
        self._next += 1
        # Evaluating the mixture at every walker on every step cost as much as the rest of the step's overhead.
        log_q_walkers = mcmc.recompute_moved(self._walkers, state.coords, self.log_q)
        log_ratio = log_prob - state.log_prob + log_q_walkers - log_q
        accepted = np.log(model.random.rand(n_walkers)) < log_ratio
        new = self.update(state, emcee.State(u.copy(), log_prob=log_prob.copy()), accepted)
        self._walkers = (new.coords.copy(), np.where(accepted, log_q, log_q_walkers))
        return new, accepted


class _Mixture:
    """The components ``(a_c, B_c, ln π_c)`` of a t mixture, with their inverses and log-determinants."""

    def __init__(self, components):
        try:
            self.centers = np.array([np.asarray(a, dtype=float) for a, _, _ in components])
            self.scales = np.array([np.asarray(b, dtype=float) for _, b, _ in components])
            log_w = np.array([float(w) for _, _, w in components])
        except (TypeError, ValueError):
            raise InputError("components must be a list of (center (n,), scale (n, n), log_weight)") from None
        C, n = self.centers.shape if self.centers.ndim == 2 else (0, 0)
        if C == 0 or self.scales.shape != (C, n, n) or not np.all(np.isfinite(log_w)):
            raise InputError("components must be a non-empty list of (center (n,), scale (n, n), finite log_weight)")
        signs, self.logdets = np.linalg.slogdet(self.scales)
        if np.any(signs == 0) or not np.all(np.isfinite(self.logdets)):
            raise InputError("every component's scale must be invertible")
        self.inverses = np.linalg.inv(self.scales)
        self.log_weights = log_w - logsumexp(log_w)
        self.dim = n
        self.standard = C == 1 and not np.any(self.centers) and np.array_equal(self.scales[0], np.eye(n))

    def log_density(self, u, df: float, scale: float) -> np.ndarray:
        """``ln q(u)`` up to the constant all components share, for ``u (..., n)``."""
        flat = np.asarray(u, dtype=float).reshape(-1, self.dim)
        terms = np.empty((len(self.centers), len(flat)))
        for c, (a, inv) in enumerate(zip(self.centers, self.inverses)):
            z = (flat - a) @ inv.T
            terms[c] = -0.5 * (df + self.dim) * np.log1p(np.sum(z * z, axis=1) / (df * scale ** 2))
        terms += (self.log_weights - self.logdets)[:, None]
        if len(terms) == 1:
            return terms[0].reshape(np.shape(u)[:-1])
        # Every term is finite. scipy's logsumexp costs ~80 µs a call whatever the size, more than the rest
        # of a step's ln q for a few walkers.
        top = terms.max(axis=0)
        return (top + np.log(np.exp(terms - top).sum(axis=0))).reshape(np.shape(u)[:-1])

    def draw(self, random, k: int, df: float, scale: float) -> np.ndarray:
        z = random.standard_normal((k, self.dim))
        z *= scale / np.sqrt(random.chisquare(df, size=k) / df)[:, None]
        if self.standard:
            return z
        which = random.choice(len(self.centers), size=k, p=np.exp(self.log_weights))
        out = np.empty_like(z)
        for c, (a, b) in enumerate(zip(self.centers, self.scales)):
            pick = which == c
            out[pick] = a + z[pick] @ b.T
        return out


class LatentPriorMove(emcee.moves.MHMove):
    """Metropolis-Hastings move that redraws the latent x from its prior ``N(0, I)``, the rest kept.

    Two variants, for the two ends of the funnel between x and the pose (``σ(x)`` sets how far y may
    stray from f(x)):

    - ``delta=None``: G and δ are kept (φ = [G, δ, x]); as x is ``N(0, I)`` a priori in φ, the ratio
      is the image and dynamics terms only, ``p(I | x', ·) / p(I | x, ·)`` - the move that jumps
      between latent modes whose poses f(x) both fit the image;
    - ``delta`` given (the φ-density of :func:`delta_density`): G and y are kept (x' changes δ to
      ``W(y − f(x'))/σ(x')``, by ``delta``'s own maps θ ↔ φ); the image term is unchanged and the ratio
      is the pose prior's, ``N(y; f(x'), σ²(x')/W²) / N(y; f(x), σ²(x)/W²)`` - the move that lets x
      wander where σ(x) is large and the pose is pinned by the image rather than by the prior. It is a
      move on θ, so the ratio of the φ-density carries ``delta``'s log-Jacobian ``log|dθ/dφ|`` at both
      points.

    The posterior over x is often multi-modal (parts of the swing project alike onto 7 keypoints) and,
    away from the training latents, broad and curved; moves built on one Gaussian fit (the independence
    move, a random walk in its whitening) rarely go there. With ``variance_weight ≠ 1`` both ratios stay
    exact (the density is evaluated, not assumed).

    ``coordinates``: the whitening (u -> φ, a :class:`~sgprob.logdensity.Reparametrized`) the walkers
    live in; ``block``: the slice of x in φ.
    """

    def __init__(self, coordinates: Reparametrized, block: slice, delta: Reparametrized | None = None):
        self.coordinates = coordinates
        self.block = block
        self.delta = delta
        super().__init__(self._propose)

    def _propose(self, coords, random):
        phi = self.coordinates.to_theta(coords)
        old = phi[:, self.block].copy()
        new = random.standard_normal(old.shape)
        # log q(x) − log q(x') for the independent N(0, I) proposal.
        factors = 0.5 * (np.sum(new * new, axis=1) - np.sum(old * old, axis=1))
        if self.delta is None:
            phi[:, self.block] = new
        else:
            theta = self.delta.to_theta(phi)
            theta[:, self.block] = new
            moved = self.delta.to_u(theta)
            factors += self.delta.log_abs_det_jac(phi) - self.delta.log_abs_det_jac(moved)
            phi = moved
        return self.coordinates.to_u(phi), factors


# ---------------------------------------------------------------------------------------- one frame
@dataclass
class FrameSamples:
    """Posterior draws of one frame and the sampler's diagnostics.

    theta: (S, dim) draws of θ = [G, y, x] (all retained draws, after burn-in and thinning).
    mode: (dim,) the θ of the φ-mode (refined from the start point) of the Laplace fit.
    final_theta: (W, dim) the walkers' θ at the last step (near-independent draws, for rank statistics).
    ess: (dim,) effective sample sizes (of the whitened coordinates); tau: (dim,) autocorrelation times
    in steps; rhat, ess_bulk, ess_tail: (dim,) the walkers compared with each other (``mcmc.SamplingResult``;
    on a chain too short for its τ, ``ess`` is optimistic and these are not); acceptance: mean acceptance
    fraction; n_steps, converged: the run's length and whether the τ rule was met (the run after any re-warming:
    warm-up steps are not counted); rewarmed: how many times a slow run restarted (``McmcConfig.rewarm_rounds``);
    runtime_s: wall time of mode search + Laplace + warm-up + sampling;
    proposal_components: the t's of the independence proposal (:func:`mixture_proposal`); proposal_ess: the
    effective sample size ``1 / Σ w²`` of the normalised importance weights of its last round of draws (of
    ``McmcConfig.proposal_draws``): how well the proposal covers the posterior.
    """

    theta: np.ndarray
    mode: np.ndarray
    final_theta: np.ndarray
    ess: np.ndarray
    tau: np.ndarray
    rhat: np.ndarray
    ess_bulk: np.ndarray
    ess_tail: np.ndarray
    acceptance: float
    n_steps: int
    converged: bool
    runtime_s: float
    proposal_components: int
    proposal_ess: float
    rewarmed: int = 0
    result: mcmc.SamplingResult | None = field(default=None, repr=False)


def _moves(config: McmcConfig, density, n_walkers: int, latent: tuple = (), components=None) -> list:
    """emcee moves: the independence move at weight ``independence_weight``, the ``latent`` moves
    (:class:`LatentPriorMove`, with a prior) sharing ``latent_weight``, and a local move with the rest.

    The local move (on ``density``, the whitened target) is DEMove when the ensemble has >= 2·dim walkers (a
    smaller one spans only a subspace, which is why emcee refuses it), otherwise a Gaussian random walk with the
    optimal scaling for a whitened target, ``N(0, 2.38²/dim · I)``; with ``local_move="hamiltonian"`` it is
    :class:`mcmc.HamiltonianMove` (untuned: :func:`sample_frame` tunes it). The local move keeps the chain
    moving where the target is much denser than the fixed proposal (an independence sampler alone sticks there).
    Fresh instances: the independence move's buffered proposals belong to one density.
    ``components``: the independence move's mixture (default the t on the whitening).
    """
    moves = [(StudentIndependenceMove(config.proposal_df, config.proposal_scale, config.block_steps, components),
              config.independence_weight)]
    if latent and config.latent_weight > 0:
        moves += [(move, config.latent_weight / len(latent)) for move in latent]
    rest = 1.0 - sum(w for _, w in moves)
    dim = density.dim
    if rest > 0 and config.local_move == "hamiltonian":
        moves.insert(0, (mcmc.HamiltonianMove(density, config.hmc_step_size, config.hmc_leapfrog), rest))
    elif rest > 0:
        local = emcee.moves.DEMove() if n_walkers >= 2 * dim else emcee.moves.GaussianMove(2.38 ** 2 / dim)
        moves.insert(0, (local, rest))
    return moves


def mixture_proposal(base, white: Reparametrized, scale, config: McmcConfig, rng, refine=None, candidates=None):
    """The independence proposal of :func:`sample_frame`: the Laplace t plus a t at further modes.

    ``base``: the density sampled (over φ); ``white``: its Laplace whitening ``φ = φ̂ + L u``
    (``Reparametrized.affine(base, φ̂, L)``, ``scale`` = L);
    ``refine(φ) -> φ``: a local mode search (default: none, so no component is added). Rounds of
    ``config.proposal_draws`` draws from the current mixture, weighed by target / proposal: the draw of
    highest weight lies where the proposal most under-covers the posterior - walkers that reach such a
    place stick there, since the independence move rarely proposes it - so the mode the search reaches
    from it becomes a new component (its own Laplace fit, and the Laplace evidence ``p(φ_c) |L_c|`` as
    its weight), unless it lies within ``config.mode_separation`` whitened units of an existing centre.
    At most ``config.proposal_components`` components from these rounds. ``candidates (S, n)``: points
    (in φ) searched from before the rounds, best-valued first, until ``config.latent_modes`` new modes are
    found: modes the rounds cannot reach, since their draws all come from around the modes already known.
    Returns ``(move components, u (K, n), log importance weights (K,))`` of the last round, whose
    importance resampling starts the walkers.
    """
    n = white.dim
    L0 = np.asarray(scale, dtype=float)
    components = [(np.zeros(n), np.eye(n), 0.0)]
    log_evidence0 = float(base.logp(white.to_theta(np.zeros(n))))

    def add_mode(phi) -> bool:
        """Add the mode that ``refine`` reaches from φ as a component; False if one is already there."""
        phi = refine(phi)
        center = white.to_u(phi)
        separation = min(np.linalg.norm(np.linalg.solve(b, center - a)) for a, b, _ in components)
        if separation < config.mode_separation:
            return False
        try:
            _, local = laplace(base, phi, config.hessian_step)
        except InputError:
            return False
        log_det_ratio = np.linalg.slogdet(local)[1] - np.linalg.slogdet(L0)[1]
        components.append((center, np.linalg.solve(L0, local), base.logp(phi) - log_evidence0 + log_det_ratio))
        return True

    found = 0
    if refine is not None and candidates is not None and config.latent_modes > 0:
        values = np.nan_to_num(base.logp_batch(candidates), nan=-np.inf)
        # A few tries per mode wanted: neighbouring candidates often lead to the same mode.
        for i in np.argsort(-values)[: 3 * config.latent_modes]:
            if found == config.latent_modes or not np.isfinite(values[i]):
                break
            found += add_mode(candidates[i])
    while True:
        move = StudentIndependenceMove(config.proposal_df, config.proposal_scale, components=components)
        u = move.draw(rng, int(config.proposal_draws), n)
        log_p = white.logp_batch(u)
        log_w = np.where(np.isfinite(log_p), log_p - move.log_q(u), -np.inf)
        if refine is None or len(components) >= config.proposal_components + found or not np.any(np.isfinite(log_w)) \
                or not add_mode(white.to_theta(u[int(np.argmax(log_w))])):
            return components, u, log_w


def latent_candidates(phi, prior, params: ParameterLayout, rng, n_draws: int = 64) -> np.ndarray:
    """Starts ``(S, dim)`` of :func:`mixture_proposal`'s latent mode search: φ with its latent replaced by each
    training latent and by ``n_draws`` draws of eq. 5's ``N(0, I)``, and δ = 0 (the pose f(x)), its root kept."""
    latents = np.vstack([np.asarray(prior.X, dtype=float), rng.standard_normal((n_draws, prior.latent_dim))])
    out = np.repeat(np.asarray(phi, dtype=float)[None], len(latents), axis=0)
    out[:, params.slices["x"]] = latents
    out[:, params.slices["y"]] = 0.0
    return out


def sample_frame(posterior, theta_start, prior=None, params: ParameterLayout | None = None,
                 config: McmcConfig | None = None, rng=None, keep_result: bool = False) -> FrameSamples:
    """Sample one frame's posterior (a LogDensity over θ) starting from ``theta_start (dim,)``.

    With a ``prior`` (and its ``params``) the sampler works in φ = [G, δ, x] (:func:`delta_density`),
    otherwise in θ; in both cases whitened by the Laplace approximation at the mode. The independence
    proposal is :func:`mixture_proposal`'s, the walkers start from an importance resample of its last
    round of draws. ``keep_result`` keeps the :class:`mcmc.SamplingResult` (in the whitened coordinates)
    for ArviZ export.
    """
    config = config or McmcConfig()
    rng = np.random.default_rng(rng)
    started = time.perf_counter()
    base = delta_density(posterior, prior, params) if prior is not None else posterior

    def objective(u):
        value, grad = base.logp_and_grad(u)
        if not np.isfinite(value) or not np.all(np.isfinite(grad)):
            return 1e300, np.zeros_like(u)
        return -value, -grad

    def refine(phi):
        if config.refine_iters <= 0:
            return phi
        res = minimize(objective, phi, jac=True, method="L-BFGS-B",
                       options={"maxiter": config.refine_iters, "gtol": 1e-8})
        return res.x if np.isfinite(res.fun) and res.fun < -base.logp(phi) + 1e-9 else phi

    phi0 = refine(base.to_u(theta_start) if prior is not None else as_theta(theta_start, posterior.dim))
    _, scale = laplace(base, phi0, config.hessian_step)
    white = Reparametrized.affine(base, phi0, scale)
    candidates = latent_candidates(phi0, prior, params, rng) if prior is not None and config.latent_modes > 0 \
        else None
    components, draws, log_w = mixture_proposal(base, white, scale, config, rng, refine, candidates)
    if not np.any(np.isfinite(log_w)):
        raise InputError("the log density is not finite at any of the proposal's draws around the mode")
    weights = np.exp(log_w - logsumexp(log_w))
    state = mcmc.init_at(white, draws[rng.choice(len(draws), size=config.n_walkers, p=weights)], rng)

    def tuned_moves(state, white, components):
        """The moves on the coordinates ``white`` (with a prior, the latent moves too), and the ensemble after
        tuning the step size of the Hamiltonian move (:func:`mcmc.tune_step_size`)."""
        latent = ()
        if prior is not None:
            x = params.slices["x"]
            latent = LatentPriorMove(white, x), LatentPriorMove(white, x, base)
        moves = _moves(config, white, state.n_walkers, latent, components)
        for move, _ in moves:
            if isinstance(move, mcmc.HamiltonianMove):
                state = mcmc.tune_step_size(state, white, move, config.hmc_warmup, config.hmc_target_accept)
        return state, moves

    def rewhiten(state, white, scale, components, draws):
        """Coordinates in which ``draws (..., n)`` (of the coordinates ``white``) are standard: their mean and
        covariance (:func:`mcmc.draw_metric`) give the metric of the Hamiltonian move and the frame of the
        independence move's mixture -> the ensemble, coordinates, scale, mixture and moves in them."""
        center, factor = mcmc.draw_metric(draws, config.hmc_metric_shrinkage)
        scale = scale @ factor
        white = Reparametrized.affine(base, white.to_theta(center), scale)
        components = [(np.linalg.solve(factor, a - center), np.linalg.solve(factor, b), w) for a, b, w in components]
        state = mcmc.init_at(white, np.linalg.solve(factor, (state.coords - center).T).T, rng)
        state, moves = tuned_moves(state, white, components)
        return state, white, scale, components, moves

    state, moves = tuned_moves(state, white, components)
    metric = config.hmc_metric_steps > 0 and any(isinstance(move, mcmc.HamiltonianMove) for move, _ in moves)
    if metric:
        # Warm-up: the second half of a short run's draws re-whitens the coordinates; the run that follows
        # uses them, fixed.
        state, chain, _ = mcmc.step(state, white, int(config.hmc_metric_steps), moves=moves)
        state, white, scale, components, moves = rewhiten(state, white, scale, components,
                                                          chain[chain.shape[0] // 2:])
    rewarmed = spent = 0
    while True:
        # A run whose τ at a check exceeds rewarm_tau mixes slowly in these coordinates - the warm-up's draws
        # missed a wide direction of the posterior - so its own draws re-whiten them, as a longer warm-up, and
        # the run starts again (at most rewarm_rounds times; the steps spent count against max_steps, and the new
        # run is at least min_steps longer than them).
        restart = config.rewarm_tau if metric and rewarmed < config.rewarm_rounds else None
        result = mcmc.run(state, white, min_steps=config.min_steps + spent,
                          max_steps=max(config.max_steps - spent, config.min_steps + spent), tau_factor=config.tau_factor,
                          check_every=config.check_every, tau_rtol=config.tau_rtol, moves=moves, restart_tau=restart,
                          min_ess=config.min_ess, max_extra_steps=int(config.ess_extension * config.max_steps))
        if not result.restarted:
            break
        rewarmed += 1
        spent += result.n_steps
        state, white, scale, components, moves = rewhiten(result.state, white, scale, components, result.chain)

    def to_theta(phi):
        return base.to_theta(phi) if prior is not None else phi

    return FrameSamples(theta=to_theta(white.to_theta(result.samples)), mode=to_theta(phi0[None])[0],
                        final_theta=to_theta(white.to_theta(result.state.coords)), ess=result.ess, tau=result.tau,
                        rhat=result.rhat, ess_bulk=result.ess_bulk, ess_tail=result.ess_tail,
                        acceptance=float(np.mean(result.acceptance_fraction)), n_steps=result.n_steps,
                        converged=result.converged, runtime_s=time.perf_counter() - started,
                        proposal_components=len(components), proposal_ess=float(1.0 / np.sum(weights ** 2)),
                        rewarmed=rewarmed,
                        result=result if keep_result else None)


# ---------------------------------------------------------------------------------------- tracking
@dataclass
class _FrameJob:
    """Everything one worker needs to sample frame t (picklable)."""

    model: map_backend.MapModel
    uv: np.ndarray
    confidence: np.ndarray
    history: tuple
    theta_map: np.ndarray
    config: McmcConfig
    extra: tuple = ()
    other_starts: tuple = ()          # further start points; the sampler starts from the best


@dataclass
class _FrameSummary:
    theta_mean: np.ndarray
    state_cov: np.ndarray             # covariance of the draws of [G, y] (the dynamics' state)
    draws: np.ndarray | None          # the summary's draws of θ, kept for fixed-lag smoothing (lag > 0)
    joints_mean: np.ndarray
    joints_q05: np.ndarray
    joints_q95: np.ndarray
    store_theta: np.ndarray
    store_joints: np.ndarray
    log_posterior: float
    ess: float
    ess_bulk: float
    ess_tail: float
    rhat: float
    tau: float
    acceptance: float
    n_steps: int
    converged: bool
    runtime_s: float


def _draw_summary(model: map_backend.MapModel, draws: np.ndarray, n_store: int, rng) -> dict:
    """The joints' mean and 5 %/95 % quantiles over ``draws (S, dim)`` of θ, and ``n_store`` of them kept."""
    sl = model.params.slices
    joints = model.skeleton.forward(model.layout.join(draws[:, sl["G"]], draws[:, sl["y"]]))
    keep = rng.choice(len(draws), size=n_store, replace=len(draws) < n_store)
    return {"joints_mean": joints.mean(axis=0), "joints_q05": np.quantile(joints, 0.05, axis=0),
            "joints_q95": np.quantile(joints, 0.95, axis=0), "store_theta": draws[keep],
            "store_joints": joints[keep]}


def _sample_job(job: _FrameJob, rng: np.random.Generator) -> _FrameSummary:
    """Sample one frame and reduce the draws to what the result file needs (runs in a worker)."""
    with single_blas_thread():
        model, cfg = job.model, job.config
        posterior = map_backend.frame_posterior(model, job.uv, job.confidence, job.history, cfg.variance_weight,
                                                job.extra)
        starts = np.array((job.theta_map,) + tuple(job.other_starts))
        start = starts[int(np.argmax(np.nan_to_num(posterior.logp_batch(starts), nan=-np.inf)))]
        fs = sample_frame(posterior, start, model.prior, model.params, cfg, rng)
        S = len(fs.theta)
        summary_idx = rng.choice(S, size=min(S, cfg.n_summary), replace=False) if S > cfg.n_summary else np.arange(S)
        th = fs.theta[summary_idx]
        mean = fs.theta.mean(axis=0)
        n_state = model.params.slices["y"].stop
        return _FrameSummary(
            theta_mean=mean,
            state_cov=np.atleast_2d(np.cov(fs.theta[:, :n_state].T)),
            draws=th if cfg.lag > 0 else None,
            **_draw_summary(model, th, cfg.n_store, rng),
            log_posterior=float(posterior.logp(mean)),
            ess=float(np.min(fs.ess)),
            ess_bulk=float(np.min(fs.ess_bulk)),
            ess_tail=float(np.min(fs.ess_tail)),
            rhat=float(np.max(fs.rhat)),
            tau=float(np.max(fs.tau)),
            acceptance=fs.acceptance,
            n_steps=fs.n_steps,
            converged=fs.converged,
            runtime_s=fs.runtime_s,
        )


def _smooth_summary(model: map_backend.MapModel, summary: _FrameSummary, moments, n_store: int, rng) -> _FrameSummary:
    """Frame s's summary conditioned on later images: its draws of ``z = [G, y]`` moved by the
    :func:`gaussian_transport` from the filtered moments (the draws' own) to the smoothed ``moments``
    (mean, cov) that the Gaussian history carries for it; x is kept. Exact for Gaussian posteriors."""
    n = model.params.slices["y"].stop
    M, offset = gaussian_transport(summary.theta_mean[:n], summary.state_cov, *moments)
    draws = summary.draws.copy()
    draws[:, :n] = draws[:, :n] @ M.T + offset
    mean = summary.theta_mean.copy()
    mean[:n] = moments[0]
    return replace(summary, theta_mean=mean, state_cov=np.asarray(moments[1]), draws=None,
                   **_draw_summary(model, draws, n_store, rng))


def _sample_with_gaussian_history(model: map_backend.MapModel, jobs: list, config: McmcConfig, rng) -> list:
    """Sample the frames in sequence, each conditioned on a Gaussian over the previous two frames'
    states propagated from their draws (``McmcConfig.history = "gaussian"``, :mod:`sgprob.inference.history`).

    Frame 0 has no dynamics, frame 1 the looser zero-velocity dynamics (``first_frame_sigma_scale``), as
    in :func:`map_backend.frame_posterior`. Besides the MAP estimate, the prediction's mean (with the
    MAP's latent) is a start point of each frame's sampler. With ``config.lag`` > 0 the history keeps
    ``lag + 1`` frames, and each frame's summary is smoothed once ``lag`` later frames are in it.
    """
    n = model.params.slices["y"].stop
    history, out = None, []
    rngs = mcmc.spawn_generators(rng, len(jobs))
    smoothing = mcmc.spawn_generators(rng, len(jobs)) if config.lag > 0 else None
    for t, (job, r) in enumerate(zip(jobs, rngs)):
        if history is not None:
            dynamics, A, noise, offset = map_backend.gaussian_dynamics(model, history, job.theta_map)
            job = replace(job, history=(), extra=job.extra + (dynamics,), other_starts=(dynamics.mean_theta,))
        summary = _sample_job(job, r)
        moments = summary.theta_mean[:n], summary.state_cov
        history = (GaussianHistory.start(*moments, window=max(2, config.lag + 1)) if history is None
                   else history.update(A, noise, *moments, offset=offset))
        out.append(summary)
        if config.lag > 0:
            # Frame t − lag now has `lag` later frames; at the end every frame still pending gets those there are.
            for s in [t - config.lag] if t < len(jobs) - 1 else range(t - config.lag, t):
                if s >= 0:
                    out[s] = _smooth_summary(model, out[s], history.marginal(t - s), config.n_store, smoothing[s])
    return out


def _no_prior_box(model: map_backend.MapModel, config: McmcConfig) -> GaussianBlockPrior:
    sd = no_prior_pose_sd(model.train_y, config.no_prior_pose_sd)
    return GaussianBlockPrior(model.params, "y", model.train_y.mean(axis=0), sd)


def track(bundle, observations, use_prior: bool = True, rng=None, progress: bool = False, n_jobs: int = 1,
          config: McmcConfig | None = None):
    """Track every frame with the MCMC backend -> :class:`~sgprob.results.TrackingResult`.

    First the MAP pass over all frames, then one emcee run per frame. With ``config.history = "map"``
    the MAP estimates are every frame's conditioning (eq. 9) and the runs are spread over ``n_jobs``
    processes (:func:`mcmc.map_frames`; the result does not depend on ``n_jobs``); with ``"gaussian"``
    each frame is conditioned on a Gaussian propagated from the previous frames' draws, in sequence
    (``n_jobs`` unused), and with ``config.lag`` > 0 each frame's output is smoothed over the next ``lag``
    frames (:class:`McmcConfig`). ``joints3d`` is the posterior mean of each joint coordinate, ``joints3d_q05``/``q95`` its
    5 %/95 % quantiles; ``latent``, ``pose`` and ``root`` are posterior means of x, y and G. Extras:
    ``samples_latent (T, S, q)``, ``samples3d (T, S, J, 3)`` (S = ``config.n_store`` draws per frame;
    absent when 0), ``ess (T,)`` (min over dimensions), ``autocorr_time (T,)`` (max over dimensions),
    ``acceptance (T,)``, ``n_steps (T,)``, ``converged (T,)``, ``map_joints3d (T, J, 3)``,
    ``map_runtime_s (T,)``, ``missing_frames``.
    """
    from sgprob.results import TrackingResult

    config = config or McmcConfig()
    state = map_backend.init(bundle, observations, use_prior=use_prior, config=config.map_config)
    model = state.model
    uv = np.asarray(observations.uv, dtype=float)
    conf = np.asarray(observations.confidence, dtype=float)
    T = uv.shape[0]
    frames = range(T)
    if progress:
        from tqdm import tqdm
        frames = tqdm(frames, desc="map pass", unit="frame")
    jobs, map_times, missing = [], [], []
    box = () if model.prior is not None else (_no_prior_box(model, config),)
    root_box = GaussianBlockPrior(model.params, "G", model.root_init, per_root_channel(config.init_sigma_G,
                                                                                     "init_sigma_G"))
    with single_blas_thread():
        for t in frames:
            history = state.history
            state = map_backend.step(state, uv[t], conf[t])
            est = state.estimate
            map_times.append(est.runtime_s)
            if est.missing:
                missing.append(t)
            visible = int(np.sum(~observations.missing[t]))
            frame0 = box + ((root_box,) if visible < map_backend.ROOT_KEYPOINTS else ()) if not history else ()
            jobs.append(_FrameJob(model, uv[t], conf[t], history, est.theta, config, frame0))
    if config.history == "gaussian":
        out = _sample_with_gaussian_history(model, jobs, config, np.random.default_rng(rng))
    else:
        out = mcmc.map_frames(_sample_job, jobs, n_jobs=n_jobs, seed=np.random.default_rng(rng))

    sl = model.params.slices
    theta = np.array([o.theta_mean for o in out]).reshape(T, model.params.size)
    map_theta = np.array([j.theta_map for j in jobs]).reshape(T, model.params.size)
    G, y, x = theta[:, sl["G"]], theta[:, sl["y"]], theta[:, sl["x"]]
    position, rvec = model.skeleton.root_pose_from_channels(G)
    extras = {
        "ess": np.array([o.ess for o in out]),
        "ess_bulk": np.array([o.ess_bulk for o in out]),
        "ess_tail": np.array([o.ess_tail for o in out]),
        "rhat": np.array([o.rhat for o in out]),
        "acceptance": np.array([o.acceptance for o in out]),
        "autocorr_time": np.array([o.tau for o in out]),
        "n_steps": np.array([o.n_steps for o in out], dtype=np.int64),
        "converged": np.array([o.converged for o in out], dtype=bool),
        "map_joints3d": model.skeleton.forward(model.layout.join(map_theta[:, sl["G"]], map_theta[:, sl["y"]]))
        .reshape(T, -1, 3),
        "map_runtime_s": np.array(map_times),
        "missing_frames": np.array(missing, dtype=np.int64),
    }
    if config.n_store > 0:
        extras["samples3d"] = np.array([o.store_joints for o in out])
        if model.prior is not None:
            extras["samples_latent"] = np.array([o.store_theta[:, sl["x"]] for o in out])
    return TrackingResult(
        joint_names=np.array(model.skeleton.names, dtype=np.str_),
        joints3d=np.array([o.joints_mean for o in out]),
        joints3d_q05=np.array([o.joints_q05 for o in out]),
        joints3d_q95=np.array([o.joints_q95 for o in out]),
        latent=x if model.prior is not None else None,
        pose=y,
        root=np.concatenate([position, rvec], axis=-1),
        log_posterior=np.array([o.log_posterior for o in out]),
        runtime_s=np.array(map_times) + np.array([o.runtime_s for o in out]),
        backend="mcmc",
        prior=getattr(model.prior, "kind", "none") if model.prior is not None else "none",
        extras=extras,
    )


# ---------------------------------------------------------------------------------------- calibration
@dataclass
class CalibrationResult:
    """Simulation-based calibration over N draws of m scalar quantities.

    names: (m,) quantity names. ranks: (N, m) rank of the truth among L posterior draws (0..L).
    inside: (N, m) whether the truth lies in the draws' 5 %-95 % interval. L: draws per rank.
    ess, runtime_s, acceptance, converged: (N,) the sampler's min ESS, wall time, mean acceptance fraction
    and convergence flag per draw. ess_bulk, rhat: (N,) smallest bulk ESS and largest R̂ (the walkers compared,
    ``mcmc.SamplingResult``). truth_variance: (N,) σ²(x) at the drawn latent (how far it lies from the
    training latents).
    """

    names: list
    ranks: np.ndarray
    inside: np.ndarray
    L: int
    ess: np.ndarray
    runtime_s: np.ndarray
    acceptance: np.ndarray
    converged: np.ndarray
    truth_variance: np.ndarray
    ess_bulk: np.ndarray
    rhat: np.ndarray

    def coverage(self) -> np.ndarray:
        """(m,) fraction of draws whose 90 % interval covers the truth."""
        return self.inside.mean(axis=0)

    def rank_pvalues(self, bins: int = 10) -> np.ndarray:
        """(m,) chi-square p-values of the rank histograms against the uniform (``bins`` equal bins)."""
        return np.array([uniform_histogram(self.ranks[:, k], bins, (0, self.L + 1))[1]
                         for k in range(self.ranks.shape[1])])


def uniform_histogram(values, bins: int = 10, value_range=(0.0, 1.0)) -> tuple[np.ndarray, float]:
    """``(counts (bins,), p)``: the histogram of ``values`` over ``bins`` equal bins of ``value_range`` and the
    chi-square p-value of those counts against the uniform (a rank or PIT histogram's test)."""
    from scipy.stats import chisquare

    counts = np.histogram(np.asarray(values, dtype=float), bins=bins, range=value_range)[0]
    return counts, float(chisquare(counts).pvalue)


def calibration_quantities(skeleton, layout, params: ParameterLayout, thetas, joints) -> tuple[list, np.ndarray]:
    """The scalars checked by :func:`calibrate` for θ ``(B, dim)``: x, G, and the 3D coordinates of ``joints``."""
    thetas = np.atleast_2d(thetas)
    sl = params.slices
    idx = [skeleton.index(j) for j in joints]
    pos = skeleton.forward(layout.join(thetas[:, sl["G"]], thetas[:, sl["y"]]))[:, idx].reshape(len(thetas), -1)
    names = ([f"x[{i}]" for i in range(sl["x"].stop - sl["x"].start)] + [f"G[{i}]" for i in range(6)]
             + [f"{j}.{c}" for j in joints for c in "xyz"])
    return names, np.hstack([thetas[:, sl["x"]], thetas[:, sl["G"]], pos])


def calibrate(bundle, keypoints, n_draws: int, rng=None, camera=None, root=None, root_sd=(0.05, 0.05),
              sigma_px: float = 3.0, joints=None, L: int = 99, config: McmcConfig | None = None,
              n_jobs: int = 1, latent: str = "isotropic") -> CalibrationResult:
    """Simulation-based calibration of the single-frame posterior (no dynamics) on the pose model itself.

    Each draw is a :func:`calibration_problem` of the :func:`calibration_setup` of these arguments (its
    docstring says what is drawn and what posterior is sampled). The sampler starts from the training pose
    (root at ``root``) with the highest posterior value, as the MAP tracker's first frame does, then
    :func:`sample_frame` refines the mode and samples. Ranks use L retained draws evenly spaced over the chain
    (near-independent). Draws are spread over ``n_jobs`` processes; draw i uses the i-th Generator of
    ``mcmc.spawn_generators(np.random.default_rng(rng), n_draws)``, so a reference computation can rebuild the
    same problems.
    """
    setup = calibration_setup(bundle, keypoints, camera=camera, root=root, root_sd=root_sd, sigma_px=sigma_px,
                              joints=joints, L=L, config=config, latent=latent)
    out = mcmc.map_frames(_calibration_draw, [setup] * int(n_draws), n_jobs=n_jobs, seed=np.random.default_rng(rng))
    params = setup.params
    names = calibration_quantities(setup.skeleton, setup.layout, params,
                                   params.pack(G=setup.root, y=setup.train_y[0], x=setup.train_x[0]), setup.joints)[0]
    column = {key: np.array([o[key] for o in out]) for key in out[0]} if out else {}
    return CalibrationResult(names, column.get("ranks"), column.get("inside"),
                             min(int(L), int(column["n_ranked"].min())) if out else int(L), column.get("ess"),
                             column.get("runtime_s"), column.get("acceptance"), column.get("converged"),
                             column.get("truth_variance"), column.get("ess_bulk"), column.get("rhat"))


@dataclass
class CalibrationSetup:
    """What every draw of :func:`calibrate` shares (built by :func:`calibration_setup`; picklable)."""

    prior: object
    skeleton: object
    layout: object
    camera: object
    kidx: np.ndarray
    params: ParameterLayout
    root: np.ndarray
    sd_G: np.ndarray
    sigma_px: float
    train_y: np.ndarray
    train_x: np.ndarray
    joints: list
    L: int
    config: McmcConfig
    latent_prior: TrainingLatentPrior | None


def calibration_setup(bundle, keypoints, camera=None, root=None, root_sd=(0.05, 0.05), sigma_px: float = 3.0,
                      joints=None, L: int = 99, config: McmcConfig | None = None,
                      latent: str = "isotropic") -> CalibrationSetup:
    """The generating model of :func:`calibrate`'s draws, which is also the posterior they sample.

    Each draw: ``x`` from the latent density the posterior uses - ``latent = "isotropic"``: ``N(0, I)``,
    eq. 5's own (not ``prior.sample_latent``, a kernel estimate over the training latents);
    ``"training"``: ``N(0, I)`` times that kernel estimate (:class:`TrainingLatentPrior`, which the
    posterior then includes), the model where the training poses are - ``y ~ prior.sample_pose(x)``,
    ``G ~ N(root, diag(root_sd²))`` (``root_sd = (metres, radians)``), keypoints projected with
    ``camera`` plus N(0, sigma_px²) pixel noise. The posterior is exactly the generating model:
    reprojection likelihood (sigma_px) + PosePrior (variance_weight 1) + the Gaussian root prior.

    ``camera`` default: the 'face' preset on the training motion; ``root`` default: the first training
    root; ``joints`` (the 3D joints whose coordinates are checked) default: the keypoints.
    """
    from sgprob.camera import Camera

    config = config or McmcConfig()
    prior, skeleton, layout = bundle.prior, bundle.skeleton, bundle.layout
    train_y = np.asarray(bundle.training_poses, dtype=float)
    train_root = np.asarray(bundle.meta.get("training_root"), dtype=float) if "training_root" in bundle.meta \
        else None
    if root is None:
        if train_root is None:
            raise InputError("give root: the bundle has no meta['training_root']")
        root = train_root[0]
    root = as_theta(root, 6, "root")
    if camera is None:
        if train_root is None:
            raise InputError("give a camera: the bundle has no meta['training_root']")
        camera = Camera.preset("face", skeleton.forward(layout.join(train_root, train_y)), skeleton)
    joints = list(keypoints) if joints is None else list(joints)
    kidx = np.array([skeleton.index(k) for k in keypoints])
    q, D = prior.latent_dim, prior.pose_dim
    params = ParameterLayout([("G", 6), ("y", D), ("x", q)])
    sd_G = per_root_channel(root_sd, "root_sd")
    train_x = np.asarray(prior.infer_latent(train_y), dtype=float)
    if latent not in ("isotropic", "training"):
        raise InputError(f"latent must be 'isotropic' or 'training', got {latent!r}")
    latent_prior = TrainingLatentPrior(params, prior.X, prior.latent_bandwidth()) if latent == "training" else None
    return CalibrationSetup(prior, skeleton, layout, camera, kidx, params, root, sd_G, sigma_px, train_y, train_x,
                            joints, int(L), config, latent_prior)


def calibration_problem(setup: CalibrationSetup, rng: np.random.Generator) -> tuple[np.ndarray, FramePosterior]:
    """One draw of :func:`calibration_setup`'s model: the truth θ ``(dim,)`` and the posterior of its keypoints."""
    prior, params, skeleton, layout = setup.prior, setup.params, setup.skeleton, setup.layout
    x = rng.standard_normal(prior.latent_dim) if setup.latent_prior is None else setup.latent_prior.sample(1, rng)[0]
    y = prior.sample_pose(x, rng)
    G = setup.root + setup.sd_G * rng.standard_normal(6)
    uv = setup.camera.project(skeleton.forward(layout.join(G[None], y[None]))[0, setup.kidx]) \
        + setup.sigma_px * rng.standard_normal((len(setup.kidx), 2))
    lik = ReprojectionLikelihood(skeleton, layout, setup.camera, setup.kidx, uv, np.ones(len(setup.kidx)),
                                 sigma=setup.sigma_px, params=params)
    posterior = FramePosterior([lik, PosePrior(prior, params, 1.0), GaussianBlockPrior(params, "G", setup.root, setup.sd_G)]
                               + ([setup.latent_prior] if setup.latent_prior is not None else []))
    return params.pack(G=G, y=y, x=x), posterior


def _calibration_draw(setup: CalibrationSetup, rng: np.random.Generator):
    """One draw of :func:`calibrate`: a dict of the :class:`CalibrationResult` columns (and ``n_ranked``)."""
    prior, params, skeleton, layout = setup.prior, setup.params, setup.skeleton, setup.layout
    with single_blas_thread():
        truth, posterior = calibration_problem(setup, rng)
        x = truth[params.slices["x"]]
        starts = params.pack(G=np.broadcast_to(setup.root, (len(setup.train_y), 6)), y=setup.train_y, x=setup.train_x)
        start = starts[int(np.argmax(np.nan_to_num(posterior.logp_batch(starts), nan=-np.inf)))]
        fs = sample_frame(posterior, start, prior, params, setup.config, rng)
        # Rank draws: L retained draws evenly spaced over the walker-major chain, i.e. ~L/W per walker,
        # many τ apart (each walker keeps ~100 draws thinned by τ/2): near-independent, and L can exceed
        # the number of walkers, which a rank histogram of 10 bins needs.
        pick = np.linspace(0, len(fs.theta) - 1, min(setup.L, len(fs.theta))).round().astype(np.intp)
        _, qt = calibration_quantities(skeleton, layout, params, truth[None], setup.joints)
        _, qs = calibration_quantities(skeleton, layout, params, fs.theta, setup.joints)
        lo, hi = np.quantile(qs, [0.05, 0.95], axis=0)
        return {"ranks": np.sum(qs[pick] < qt, axis=0), "inside": (qt[0] >= lo) & (qt[0] <= hi),
                "ess": float(np.min(fs.ess)), "runtime_s": fs.runtime_s, "acceptance": fs.acceptance,
                "converged": fs.converged, "truth_variance": float(prior.predict(x)[1]), "n_ranked": len(pick),
                "ess_bulk": float(np.min(fs.ess_bulk)), "rhat": float(np.max(fs.rhat))}
