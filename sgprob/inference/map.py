"""Deterministic MAP tracker (paper §4): a local maximisation of the frame posterior per frame,
widened to a multi-start search only when the local answer is doubtful.

Online, one frame at a time::

    state = init(bundle, observations)            # static pieces + empty history
    for t in range(T):
        state = step(state, uv[t], confidence[t])  # -> state.estimate (θ_t, log posterior, flags)

or simply ``track(bundle, observations)`` which loops and returns a :class:`~sgprob.results.TrackingResult`.

The frame posterior (eqs. 8-12) is ``ReprojectionLikelihood + PosePrior + SecondOrderDynamics`` over
``θ = [G, y, x]`` (:func:`frame_posterior`). Each frame t ≥ 2

1. predicts ``[Ĝ, ŷ]`` with the constant-velocity dynamics and ``x̂ = argmin_x L(x, ŷ)``;
2. builds several starts: ``(Ĝ, ŷ, x̂)``, ``(Ĝ, ŷ, x_{t−1})``, the latent extrapolation
   ``2x_{t−1} − x_{t−2}`` and the training latents nearest to ``x_{t−1}`` (by default all of them, with
   ``y = f(x)``), ranked by the posterior (one batched evaluation);
3. **local search**: Levenberg-Marquardt from the best start with the Gauss-Newton curvature of the
   posterior (its terms are sums of squares, plus the prior's ``ln σ²``), ~5-15 evaluations;
4. **doubt test**: if that ends more than ``doubt_margin`` nats below the running reference (a moving
   average of the previous frames' log posteriors), the **wide search** runs: the local search from
   each of the next best-ranked starts (``n_starts`` in all), and the best end point is kept. A search
   stops early once it has joined the mode of the best end point so far (``join_nats``).

On the benchmark the local search ends where the wide search does on every frame that passes the
test; the wide search matters in the fast golf downswing, where the constant-velocity prediction is
far off and the posterior drops by tens of nats (docs/tracking.md has the counts).

Frames 0 and 1 have no (or only a first-order) dynamics: every training pose is fitted to the image
by adjusting the root only (starting from the observation file's ``init`` root pose - without one, from
:func:`root_from_image` - or from frame 0),
and the local search runs from the best few (``init_candidates``); the best end point is kept. Frames
where every keypoint is missing are predicted from the dynamics (pulled onto the prior by the local
search) and flagged in ``TrackingResult.extras['missing_frames']``. Without a prior each frame is one L-BFGS run from the
dynamics prediction.

``MapConfig(history="laplace")`` (opt-in) conditions each frame on a Gaussian over the previous two frames'
``[G, y]`` built from their Laplace approximations (:func:`laplace_state_moments`, propagated by
:mod:`sgprob.inference.history`) instead of on their estimates (:func:`gaussian_dynamics`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg.lapack import dposv
from scipy.optimize import minimize

from sgprob.blas import single_blas_thread
from sgprob.densities import (
    FramePosterior,
    GaussianPrediction,
    PhasedRootDrift,
    PosePrior,
    ReprojectionLikelihood,
    RootDrift,
    SecondOrderDynamics,
    frame_layout,
    per_root_channel,
)
from sgprob.errors import InputError
from sgprob.inference.history import GaussianHistory
from sgprob.logdensity import ParameterLayout

__all__ = ["FrameEstimate", "MapConfig", "MapModel", "MapState", "exemplar_drift", "gaussian_dynamics", "init",
           "laplace_state_moments", "root_from_image", "step", "track"]

# Keypoints that place a rigid body in the camera (perspective-n-point needs 4): with fewer, the image alone
# leaves the root free.
ROOT_KEYPOINTS = 4


@dataclass(frozen=True)
class MapConfig:
    """Tuning of the MAP tracker (defaults are the ones benchmarked in ``docs/tracking.md``).

    sigma_px: keypoint noise (pixels). robust: Student-t degrees of freedom, or None (Gaussian).
    sigma_G: dynamics noise of the root, ``(metres, radians)`` per frame (constant-velocity residual).
    sigma_y_fraction, sigma_y_floor: dynamics noise of each pose angle, as a fraction of that angle's
        standard deviation over the training poses, floored (radians).
    first_frame_sigma_scale: the zero-velocity dynamics of frame 1 is this much looser.
    damping_G, damping_y: velocity damping κ of the dynamics (:class:`SecondOrderDynamics`; 1 = paper).
        ``damping_G`` is one value for the six root channels or a pair ``(translation, rotation)``.
    rotation_df: opt-in (None: Gaussian): Student-t noise with these degrees of freedom on the root rotation's
        dynamics (:class:`SecondOrderDynamics`), so that a fast turn the track lags costs less than the image
        misfit of not following it (docs/tracking.md, "Heavy-tailed root rotation"). The MCMC backend's MAP
        history samples it too; its Gaussian history and the particle filter keep Gaussian dynamics.
    exemplar_drift: the damped root velocity decays toward the exemplar's mean root velocity in the root's
        frame (:class:`~sgprob.densities.RootDrift`, from the bundle's ``meta['training_root']``,
        ``meta['frames']`` and ``meta['fps']``, which ``sgprob train`` writes) instead of toward zero;
        a bundle without them, or ``False``, damps toward zero (docs/tracking.md, "The exemplar's root
        velocity"). ``"phase"`` (opt-in): toward the exemplar's root velocity *and rotation rates* at the
        phase of the motion that the previous frame's pose and pose velocity match
        (:class:`~sgprob.densities.PhasedRootDrift`; docs/tracking.md, "The exemplar's root velocity by
        phase"). The particle filter uses it too (each particle's last two poses).
    n_neighbours: training latents nearest to x_{t−1} added as starts (35: every one of a default
        35-pose model; with 3, golf-az45 was 150-167 mm instead of 61-71, docs/tracking.md, "Every training
        latent a start"). n_starts: starts optimised by the wide search (the best-ranked ones, the local
        search's included).
    variance_weight: weight of the prior's ``(D/2) ln σ²(x)`` term (:class:`PosePrior`): 1 is the MAP
        of eq. 10, 0 the mode in the non-centred coordinates ``(G, δ, x)``; 0.5 measured best.
    maxiter: L-BFGS iterations per frame without a prior. init_candidates: training poses kept from the
        root-only fits of frames 0 and 1.
    local_maxiter, local_tol, local_damping: Levenberg-Marquardt steps of the local search, its stopping
        gain (nats predicted by the quadratic model) and its initial damping λ (relative to diag(H)).
    join_nats: a search from a further start (the wide search's, and those of frames 0 and 1) stops once it is
        below the best end point found so far and within ``join_nats`` of it by its quadratic model
        (``½ δᵀHδ``, δ the step to that point): it has joined that point's mode. 0 runs every search to the
        end (docs/tracking.md, "Searches that join a known mode").
    doubt_margin, reference_decay: the wide search runs when the local search ends more than
        ``doubt_margin`` nats below the reference, an exponential moving average (weight
        ``reference_decay`` on the past) of the tracked frames' log posteriors.
    history: what the dynamics of frame t are conditioned on. ``"map"``: the previous two estimates
        (eq. 9); ``"laplace"``: a Gaussian over the previous two frames' ``[G, y]`` built from each
        frame's Laplace approximation at its estimate (covariance = inverse Gauss-Newton curvature) and
        propagated by :mod:`sgprob.inference.history`, so that what the images left uncertain (the
        root's depth) stays uncertain in the prediction. Needs a prior (without one, the angles no
        keypoint sees have no curvature); with ``use_prior=False`` the history is ``"map"``.
    """

    sigma_px: float = 3.0
    robust: float | None = None
    sigma_G: tuple[float, float] = (0.02, 0.03)
    sigma_y_fraction: float = 1.0
    sigma_y_floor: float = 0.05
    first_frame_sigma_scale: float = 3.0
    damping_G: float | tuple[float, float] = 0.5
    damping_y: float = 1.0
    rotation_df: float | None = None
    exemplar_drift: bool | str = True
    n_neighbours: int = 35
    n_starts: int = 4
    variance_weight: float = 0.5
    maxiter: int = 60
    init_candidates: int = 3
    local_maxiter: int = 50
    local_tol: float = 0.02
    local_damping: float = 0.03
    join_nats: float = 5.0
    doubt_margin: float = 20.0
    reference_decay: float = 0.8
    history: str = "map"

    def __post_init__(self):
        if self.history not in ("map", "laplace"):
            raise InputError(f"history must be 'map' or 'laplace', got {self.history!r}")
        if self.exemplar_drift not in (True, False, "phase"):
            raise InputError(f"exemplar_drift must be true, false or 'phase', got {self.exemplar_drift!r}")
        if self.rotation_df is not None and not (np.isfinite(self.rotation_df) and self.rotation_df > 0):
            raise InputError(f"rotation_df must be positive or null, got {self.rotation_df!r}")
        if not self.join_nats >= 0:
            raise InputError(f"join_nats must be a number >= 0, got {self.join_nats!r}")


@dataclass
class MapModel:
    """Everything that is fixed over a sequence (built by :func:`init`)."""

    skeleton: object
    layout: object
    camera: object
    keypoint_indices: np.ndarray
    prior: object | None
    params: ParameterLayout
    sigma_G: np.ndarray
    sigma_y: np.ndarray
    damping_G: np.ndarray          # (6,) per root channel
    train_y: np.ndarray
    train_x: np.ndarray
    root_init: np.ndarray
    config: MapConfig
    likelihood: ReprojectionLikelihood | None = None
    drift: RootDrift | None = None      # where the damped root velocity decays to (None: zero)
    frame_time: float = 1.0 / 30.0      # seconds between frames (the observations' 1 / fps)


@dataclass
class FrameEstimate:
    """The tracker's answer for one frame: θ ``(dim,)``, its log posterior, the time spent,
    ``missing`` (True when no keypoint was visible and θ is a prediction), the posterior evaluations
    spent and ``wide`` (True when the doubt test ran the wide search)."""

    theta: np.ndarray
    log_posterior: float
    runtime_s: float
    missing: bool
    evaluations: int = 0
    wide: bool = False


@dataclass
class MapState:
    """Tracker state after ``t`` frames: the static model, the last two estimates, the evaluations
    so far and the reference log posterior of the doubt test (None before frame 2)."""

    model: MapModel
    t: int = 0
    history: tuple = ()
    estimate: FrameEstimate | None = None
    n_evaluations: int = field(default=0)
    reference_logp: float | None = None
    gaussian: GaussianHistory | None = None       # MapConfig.history = "laplace" only


# ---------------------------------------------------------------------------- construction
def _bundle_parts(bundle):
    try:
        return bundle.prior, bundle.skeleton, bundle.layout, np.asarray(bundle.training_poses, dtype=float)
    except AttributeError as exc:
        raise InputError(f"expected a PriorBundle (prior, skeleton, layout, training_poses): {exc}") from None


def _keypoint_indices(skeleton, names) -> np.ndarray:
    names = list(names)
    if not names:
        raise InputError("the observations name no keypoints")
    return np.array([skeleton.index(n) for n in names], dtype=np.int64)


def init(bundle, observations, use_prior: bool = True, config: MapConfig | None = None) -> MapState:
    """Build the tracker for ``observations`` (camera, keypoint names, root init) and a prior bundle.

    Without an ``init`` root pose in the observations, the root is placed from the image
    (:func:`root_from_image`). Raises InputError for keypoint names unknown to the skeleton.
    """
    config = config or MapConfig()
    prior, skeleton, layout, train_y = _bundle_parts(bundle)
    kidx = _keypoint_indices(skeleton, observations.keypoints)
    if observations.init is None:
        root_init = root_from_image(skeleton, layout, observations.camera, kidx, train_y, observations.uv,
                                    observations.confidence)
    else:
        root_init = np.asarray(skeleton.root_channels_from_pose(observations.init.root_position,
                                                                observations.init.root_rvec), dtype=float)
    D = train_y.shape[1]
    if len(layout.pose_names) != D:
        raise InputError(f"the bundle's layout has {len(layout.pose_names)} pose angles, "
                         f"its training poses {D}")
    q = prior.latent_dim if use_prior else 0
    params = frame_layout(D, q)
    train_x = (np.asarray(prior.infer_latent(train_y), dtype=float) if use_prior
               else np.zeros((len(train_y), 0)))
    sigma_G = per_root_channel(config.sigma_G, "config.sigma_G")
    damping_G = per_root_channel(config.damping_G, "config.damping_G")
    sigma_y = np.maximum(config.sigma_y_fraction * train_y.std(axis=0), config.sigma_y_floor)
    # The image term without observations: each frame's is a copy sharing its kinematics.
    likelihood = ReprojectionLikelihood(skeleton, layout, observations.camera, kidx, np.full((len(kidx), 2), np.nan),
                                        np.zeros(len(kidx)), sigma=config.sigma_px, robust=config.robust,
                                        params=params)
    drift = exemplar_drift(bundle, phased=config.exemplar_drift == "phase") if config.exemplar_drift else None
    model = MapModel(skeleton, layout, observations.camera, kidx, prior if use_prior else None, params,
                     sigma_G, sigma_y, damping_G, train_y, train_x, root_init, config, likelihood, drift,
                     1.0 / float(observations.fps))
    return MapState(model)


def exemplar_drift(bundle, phased: bool = False) -> RootDrift | None:
    """The :class:`RootDrift` (``phased``: :class:`PhasedRootDrift`, with the training poses) of the bundle's
    exemplar (``meta['training_root']`` at ``meta['frames'] / meta['fps']`` seconds), or None when its meta
    lacks them (e.g. a bundle built by hand)."""
    meta = getattr(bundle, "meta", None) or {}
    if not all(k in meta for k in ("training_root", "frames", "fps")):
        return None
    times = np.asarray(meta["frames"], dtype=float) / float(meta["fps"])
    if phased:
        return PhasedRootDrift.from_exemplar(bundle.skeleton, meta["training_root"], times, bundle.training_poses)
    return RootDrift.from_exemplar(bundle.skeleton, meta["training_root"], times)


def _drift_step(model: MapModel, previous: np.ndarray, before: np.ndarray) -> np.ndarray | None:
    """The drift of the root channels over the next frame, given ``[G, y]`` of the last two frames
    (``previous``, ``before``), or None without a drift."""
    if model.drift is None:
        return None
    root, pose = model.params.slices["G"], model.params.slices["y"]
    return model.drift.per_frame(previous[root], model.frame_time, previous[pose], before[pose])


def _rigid_bodies(skeleton, layout, train_y) -> np.ndarray:
    """Every training pose ``train_y (N, D)`` as a rigid body about its root: joint positions ``(N, J, 3)``
    with the root at the world origin, unrotated (the body frame of :meth:`Camera.body_pose`)."""
    origin = skeleton.root_channels_from_pose(np.zeros(3), np.zeros(3))
    return skeleton.forward(layout.join(np.broadcast_to(origin, (len(train_y), 6)), train_y))


def root_from_image(skeleton, layout, camera, keypoint_indices, train_y, uv, confidence) -> np.ndarray:
    """Root channels ``(6,)`` for frame 0 from the image alone, for observations without ``init``.

    Every training pose, as a rigid body about its root, is placed by perspective-n-point
    (:meth:`Camera.body_pose`) on the first frame with at least 4 visible keypoints; the placement of
    least reprojection error is kept. It is only the start of frame 0's search, which then fits the root of
    every training pose from it. ``uv (T, K, 2)`` (NaN where missing), ``confidence (T, K)``.
    """
    visible = np.isfinite(uv).all(axis=-1) & (confidence > 0)
    usable = np.flatnonzero(visible.sum(axis=1) >= ROOT_KEYPOINTS)
    if usable.size == 0:
        raise InputError("the observations have no 'init' root pose, and no frame has the 4 visible keypoints "
                         "that placing the root from the image needs")
    t = int(usable[0])
    seen = visible[t]
    best = None
    for body in _rigid_bodies(skeleton, layout, train_y)[:, np.asarray(keypoint_indices)[seen]]:
        pose = camera.body_pose(body, uv[t, seen])
        if pose is not None and (best is None or pose[2] < best[2]):
            best = pose
    if best is None:
        raise InputError(f"the observations have no 'init' root pose, and no training pose could be placed "
                         f"in front of the camera on frame {t}")
    return np.asarray(skeleton.root_channels_from_pose(best[1], best[0]), dtype=float)


# ---------------------------------------------------------------------------- optimisation
def _pack(model: MapModel, G, y, x) -> np.ndarray:
    return model.params.pack(G=G, y=y, x=x)


def frame_posterior(model: MapModel, uv, confidence, history=(), variance_weight: float | None = None,
                    extra_components=(), dynamics=None) -> FramePosterior:
    """The posterior of one frame (eqs. 8-9) for ``uv (K, 2)``, ``confidence (K,)``.

    Components, in this order: the reprojection likelihood, the pose prior (when the model has one;
    ``variance_weight`` defaults to the config's), the dynamics, then ``extra_components``. ``history``
    holds the previous frames' θ: two give the second-order dynamics, one the looser zero-velocity
    dynamics of frame 1, none no dynamics. ``dynamics``, if given, is used instead (e.g. the
    :func:`gaussian_dynamics` of a Gaussian history). The MCMC backend samples exactly this density.
    """
    cfg = model.config
    weight = cfg.variance_weight if variance_weight is None else variance_weight
    components = [model.likelihood.with_observations(uv, confidence)]
    if model.prior is not None:
        components.append(PosePrior(model.prior, model.params, weight))
    history = tuple(history)
    if dynamics is not None:
        components.append(dynamics)
    elif history:
        # With one previous frame prev2 = prev1: a zero velocity, whatever the damping.
        prev2 = history[-2] if len(history) >= 2 else history[-1]
        sigma_G, sigma_y = _dynamics_sigmas(model, len(history))
        # A velocity (two previous frames) decays toward the drift; frame 1 predicts no motion.
        drift = _drift_step(model, history[-1], history[-2]) if len(history) >= 2 else None
        components.append(SecondOrderDynamics(history[-1], prev2, sigma_G, sigma_y, model.params, model.damping_G,
                                              cfg.damping_y, drift, cfg.rotation_df))
    components.extend(extra_components)
    return FramePosterior(components)


def _dynamics_sigmas(model: MapModel, previous_frames: int) -> tuple:
    """The dynamics' noise ``(σ_G, σ_y)`` given that many previous frames: after only one (frame 1) the
    zero-velocity prediction is looser by ``first_frame_sigma_scale``."""
    scale = model.config.first_frame_sigma_scale if previous_frames == 1 else 1.0
    return scale * model.sigma_G, scale * model.sigma_y


def gaussian_dynamics(model: MapModel, history: GaussianHistory, template) -> tuple:
    """The dynamics term of the next frame with the Gaussian ``history`` integrated out (eq. 11 with
    the model's σ and damping; after one frame the looser zero-velocity dynamics of frame 1) ->
    ``(GaussianPrediction, A, Q, b)``; ``A``, ``Q`` and the offset ``b`` are what :meth:`GaussianHistory.update`
    needs. ``b`` is the damped velocity's drift, taken at the history's means of the last two frames.
    ``template``: a θ whose latent fills the prediction's ``mean_theta``."""
    cfg = model.config
    n = model.params.slices["y"].stop
    kappa = np.r_[model.damping_G, np.full(n - 6, cfg.damping_y)]
    noise = np.diag(np.r_[_dynamics_sigmas(model, history.frames)] ** 2)
    A = history.transition(kappa)
    offset = np.zeros(n)
    drift = _drift_step(model, *(history.marginal(k)[0] for k in (0, 1))) if history.frames >= 2 else None
    if drift is not None:
        offset[:6] = (1.0 - kappa[:6]) * drift
    mean, cov = history.predict(A, noise, offset)
    return GaussianPrediction(mean, cov, model.params, template), A, noise, offset


def laplace_state_moments(posterior: FramePosterior, theta, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``θ[:n]`` and covariance of the ``[G, y]`` block (the first n values of θ) of the Laplace
    approximation at ``theta``: the inverse of the posterior's Gauss-Newton curvature."""
    curvature = posterior.logp_grad_and_curvature(theta)[2]
    # A tiny ridge keeps it invertible where nothing constrains θ (a frame 0 with every keypoint missing):
    # there the variance becomes huge, i.e. the next frame's prediction ignores that direction.
    cov = np.linalg.inv(curvature + 1e-12 * np.trace(curvature) * np.eye(len(curvature)))[:n, :n]
    return np.asarray(theta[:n], dtype=float), 0.5 * (cov + cov.T)


def _local_search(model: MapModel, posterior: FramePosterior, theta0: np.ndarray,
                  known: tuple[np.ndarray, float] | None = None) -> tuple[np.ndarray, float, int]:
    """Levenberg-Marquardt from θ0 on the frame posterior, in θ -> ``(θ, logp(θ), evaluations)``.

    ``posterior.logp_grad_and_curvature`` gives logp, its gradient and the Gauss-Newton curvature H
    (−logp is a sum of squares - image, dynamics, ``|W(y − f(x))/σ(x)|²`` and ``|x|²`` - plus the
    prior's ``v (D/2) ln σ²(x)``, which enters through its gradient only). Each step solves
    ``(H + λ diag(H)) s = ∇logp`` and is taken when −logp decreases (a non-finite value - a joint
    crossing the camera plane - counts as a failed step); λ starts at ``local_damping`` and follows
    Nielsen's rule. GN needs no well-conditioned coordinates (it is invariant to rescaling), so it runs
    in θ, where an evaluation is cheapest. It stops when the quadratic model promises less than ``local_tol`` nats (the
    posterior's width is ~1 nat per direction), or after ``local_maxiter`` steps. How ``local_damping``
    and ``local_tol`` were chosen: docs/tracking.md, "Fourth speed pass".

    ``known = (θ*, logp(θ*))``, an end point already found, ends the search early once it has joined θ*'s
    mode (``MapConfig.join_nats``); the point returned is then below θ*, which the caller keeps.
    """
    cfg = model.config
    theta = np.asarray(theta0, dtype=float)
    value, grad, curv = posterior.logp_grad_and_curvature(theta)
    evals, lam, nu = 1, cfg.local_damping, 2.0
    if not np.isfinite(value):
        return theta, value, evals
    for _ in range(cfg.local_maxiter):
        d = np.diag(curv)
        # The relative floor keeps diag(H) + λ positive where a block (e.g. an unseen angle) has no curvature.
        damped = curv.copy()
        damped.flat[:: len(d) + 1] += lam * (d + 1e-9 * (1.0 + d.max()))
        # Cholesky (LAPACK posv): half the time of a general solve; H is positive semi-definite, so the damped
        # matrix is positive definite unless round-off says otherwise, which more damping cures.
        _, step, info = dposv(damped, grad)
        if info:
            lam, nu = lam * nu, 2 * nu
            continue
        predicted = grad @ step - 0.5 * step @ curv @ step
        if predicted < cfg.local_tol:
            break
        trial = theta + step
        t_value, t_grad, t_curv = posterior.logp_grad_and_curvature(trial)
        evals += 1
        gain = t_value - value
        if np.isfinite(t_value) and gain > 0:
            theta, value, grad, curv = trial, t_value, t_grad, t_curv
            lam *= max(1 / 3, 1 - (2 * gain / predicted - 1) ** 3)
            nu = 2.0
            if known is not None and value < known[1]:
                apart = known[0] - theta
                if 0.5 * apart @ curv @ apart < cfg.join_nats:
                    break
        else:
            lam, nu = lam * nu, 2 * nu
    return theta, float(value), evals


def _lbfgs_search(model: MapModel, posterior: FramePosterior, theta0: np.ndarray,
                  known: tuple[np.ndarray, float] | None = None) -> tuple[np.ndarray, float, int]:
    """L-BFGS (``maxiter`` iterations) from θ0 -> ``(θ, logp(θ), evaluations)``: the search of every frame
    without a prior. (With Levenberg-Marquardt instead, the no-prior baseline's answers change both ways,
    golf-offset 309 -> 382 mm, walk-03-side 553 -> 432 mm; the baseline is kept as it was measured.)
    Non-finite values (a joint crossing the camera plane) are reported to L-BFGS as a very poor point
    so the line search backs off instead of aborting. ``known`` is accepted for the searches' common
    signature (:func:`_best_of`) and not used: L-BFGS runs to its end, as the baseline was measured.
    """
    count = [0]

    def objective(theta):
        count[0] += 1
        value, grad = posterior.logp_and_grad(theta)
        if not np.isfinite(value) or not np.all(np.isfinite(grad)):
            return 1e300, np.zeros_like(theta)
        return -value, -grad

    res = minimize(objective, theta0, jac=True, method="L-BFGS-B",
                   options={"maxiter": model.config.maxiter, "gtol": 1e-6})
    theta = res.x if np.isfinite(res.fun) and res.fun < 1e300 else np.asarray(theta0, dtype=float)
    return theta, float(posterior.logp(theta)), count[0]


def _best_of(model: MapModel, posterior: FramePosterior, starts: np.ndarray, search=_local_search,
             best: tuple[np.ndarray, float] | None = None) -> tuple[np.ndarray, float, int]:
    """``search`` from each of ``starts (S, dim)`` -> the best end point ``(θ, logp(θ), evaluations)``;
    ``best = (θ, logp)``, a result already in hand, competes too (without one: ``starts[0]``, −∞).

    The wide search is the local search from the next best-ranked starts, ``ranked[1:n_starts]``, against
    the local search's own result: diverse starts are what recovers a doubtful frame, not a relaxed
    prior (an L-BFGS stage at prior weight 0.1 before each of these searches, the previous wide search,
    reached the same end points at 2-4x the evaluations: docs/tracking.md, "Third speed pass"). Each
    search is given the best end point so far, so that it can stop once it has joined that point's mode.
    """
    best_theta, best_value = best if best is not None else (starts[0], -np.inf)
    if not np.isfinite(best_value):
        best_value = -np.inf
    evals = 0
    for start in starts:
        known = (best_theta, best_value) if np.isfinite(best_value) else None
        theta, value, n = search(model, posterior, start, known)
        evals += n
        if value > best_value:
            best_theta, best_value = theta, value
    return best_theta, best_value, evals


def _search(model: MapModel, posterior: FramePosterior, starts: np.ndarray, reference: float | None):
    """A frame with dynamics: the local search from the best-ranked start; the wide search
    (:func:`_best_of`) only when that ends more than ``doubt_margin`` nats below ``reference``.

    The test saves the wide search where it would not change the answer: on the golf frames checked
    the local search reached the wide search's point (docs/tracking.md), and when both run the
    better one is kept. A non-finite local result is always doubtful.
    Returns ``(θ, logp(θ), evaluations, whether the wide search ran)``.
    """
    ranked = starts[np.argsort(-np.nan_to_num(posterior.logp_batch(starts), nan=-np.inf))]
    theta, value, evals = _local_search(model, posterior, ranked[0])
    doubtful = reference is not None and not value >= reference - model.config.doubt_margin
    if doubtful:
        theta, value, n = _best_of(model, posterior, ranked[1: model.config.n_starts], best=(theta, value))
        evals += n
    return theta, value, evals, doubtful


def _fit_roots(model: MapModel, likelihood: ReprojectionLikelihood, G0: np.ndarray) -> np.ndarray:
    """Fit the root of every training pose to the image (pose fixed) -> θ ``(N, dim)``.

    Each training pose, as a rigid body about its root, is placed by perspective-n-point refined from the
    root ``G0`` (:meth:`Camera.body_pose` with a start: Levenberg-Marquardt in OpenCV on the squared pixel
    errors of the visible keypoints, ~0.1 ms a pose); the confidences and the robust variant enter the
    ranking and the searches that follow. A pose keeps ``G0`` where it cannot be placed (fewer than 4 visible
    keypoints, a placement behind the camera) or where its placement fits the image worse than ``G0`` (from a
    poor start OpenCV's iterations can end with the body turned half round). It spends no evaluation of the
    frame posterior. (Before 2026-12-18: one L-BFGS run on the sum of the N likelihoods, ~42 batched
    evaluations and ~66 ms a frame; docs/tracking.md, "Root fits by perspective-n-point".)
    """
    N = len(model.train_y)
    base = _pack(model, np.broadcast_to(G0, (N, 6)), model.train_y, model.train_x)
    if likelihood.n_visible < ROOT_KEYPOINTS:
        return base
    skeleton = model.skeleton
    start = tuple(reversed(skeleton.root_pose_from_channels(G0)))          # (rvec, position)
    bodies = _rigid_bodies(skeleton, model.layout, model.train_y)[:, likelihood.joint_index]
    placed = [model.camera.body_pose(body, likelihood.uv, start=start) for body in bodies]
    rows = np.array([i for i, pose in enumerate(placed) if pose is not None], dtype=int)
    if rows.size:
        rvecs, positions = (np.array([placed[i][k] for i in rows]) for k in (0, 1))
        fitted = base[rows]
        fitted[:, model.params.slices["G"]] = skeleton.root_channels_from_pose(positions, rvecs)
        better = likelihood.logp_batch(fitted) > likelihood.logp_batch(base[rows])
        base[rows[better]] = fitted[better]
    return base


def _first_frames(model: MapModel, likelihood, posterior, G0: np.ndarray, extra=None):
    """Frames 0 and 1: root-only fits of all training poses, then the local search (without a prior:
    L-BFGS) from the best few, keeping the best end point."""
    fitted = _fit_roots(model, likelihood, G0)
    ranked = fitted[np.argsort(-posterior.logp_batch(fitted))[: model.config.init_candidates]]
    starts = ranked if extra is None else np.vstack([extra[None], ranked])
    return _best_of(model, posterior, starts, _local_search if model.prior is not None else _lbfgs_search)


def _latent_starts(model: MapModel, G_hat, y_hat, history) -> np.ndarray:
    """Starts ``(S, dim)`` for a frame with a constant-velocity prediction (see the module docstring)."""
    sl_x = model.params.slices["x"]
    x1, x2 = history[-1][sl_x], history[-2][sl_x]
    prior = model.prior
    # One start for x̂, the prior's cheap latent for ŷ (the SGPLVM: its nearest training pose's): the joint
    # search refines it. For the SGPLVM, refining it first (argmin_x L(x, ŷ), infer_latent) gave the same tracks
    # at 1.15-1.44x the time per frame, and three such starts cost 1.5x as much again (docs/tracking.md, "Third
    # speed pass", "Fifth speed pass").
    starts = [_pack(model, G_hat, y_hat, prior.latent_start(y_hat)), _pack(model, G_hat, y_hat, x1)]
    d2 = np.sum((model.train_x - x1) ** 2, axis=1)
    lat = np.vstack([2 * x1 - x2, model.train_x[np.argsort(d2)[: model.config.n_neighbours]]])
    mean, _ = prior.predict(lat)
    starts.extend(_pack(model, G_hat, mean, lat))
    return np.asarray(starts)


def step(state: MapState, uv, confidence) -> MapState:
    """Track one frame: ``uv (K, 2)`` pixels (NaN where missing), ``confidence (K,)``.

    Returns a new state whose ``estimate`` is the frame's MAP point; the input state is not modified.
    """
    model = state.model
    cfg = model.config
    started = time.perf_counter()
    K = len(model.keypoint_indices)
    uv = np.asarray(uv, dtype=float)
    confidence = np.asarray(confidence, dtype=float)
    if uv.shape != (K, 2) or confidence.shape != (K,):
        raise InputError(f"frame {state.t}: expected uv ({K}, 2) and confidence ({K},), "
                         f"got {uv.shape} and {confidence.shape}")
    history = state.history
    laplace = cfg.history == "laplace" and model.prior is not None
    dynamics = None
    if laplace and state.gaussian is not None:
        dynamics, A, noise, offset = gaussian_dynamics(model, state.gaussian, history[-1])
    posterior = frame_posterior(model, uv, confidence, history, dynamics=dynamics)
    likelihood, components = posterior.components[0], posterior.components
    missing = likelihood.n_visible == 0

    wide = False
    if missing:
        theta, evals = _predict_missing(model, posterior, history)
        value = float(posterior.logp(theta))
    elif len(history) < 2:
        G0 = model.root_init if not history else history[-1][model.params.slices["G"]]
        theta, value, evals = _first_frames(model, likelihood, posterior, G0, history[-1] if history else None)
    else:
        dyn = components[-1]
        sl = model.params.slices
        G_hat, y_hat = dyn.mean_theta[sl["G"]], dyn.mean_theta[sl["y"]]
        if model.prior is None:
            theta, value, evals = _lbfgs_search(model, posterior, dyn.mean_theta)
        else:
            theta, value, evals, wide = _search(model, posterior, _latent_starts(model, G_hat, y_hat, history),
                                                state.reference_logp)
    reference = state.reference_logp
    if not missing and len(history) >= 2 and np.isfinite(value):
        reference = value if reference is None else \
            cfg.reference_decay * reference + (1 - cfg.reference_decay) * value
    gaussian = state.gaussian
    if laplace:
        moments = laplace_state_moments(posterior, theta, model.params.slices["y"].stop)
        gaussian = GaussianHistory.start(*moments) if gaussian is None else \
            gaussian.update(A, noise, *moments, offset=offset)
    estimate = FrameEstimate(theta, value, time.perf_counter() - started, missing, evals, wide)
    return replace(state, t=state.t + 1, history=(history + (theta,))[-2:], estimate=estimate,
                   n_evaluations=state.n_evaluations + evals, reference_logp=reference, gaussian=gaussian)


def _predict_missing(model: MapModel, posterior: FramePosterior, history) -> tuple[np.ndarray, int]:
    """No keypoint visible: the dynamics prediction, pulled onto the prior when there is one."""
    if history:
        start = posterior.components[-1].mean_theta.copy()
    else:
        # Nothing seen yet: the training pose the prior likes best, at the initial root.
        scores = -model.prior.pose_nll(model.train_x, model.train_y) if model.prior is not None else None
        n = int(np.argmax(scores)) if scores is not None else 0
        start = _pack(model, model.root_init, model.train_y[n], model.train_x[n])
    if model.prior is None or not history:
        return start, 0
    sl = model.params.slices
    start[sl["x"]] = model.prior.infer_latent(start[sl["y"]])
    theta, _, evals = _local_search(model, posterior, start)
    return theta, evals


def track(bundle, observations, use_prior: bool = True, rng=None, progress: bool = False,
          config: MapConfig | None = None):
    """Track every frame of ``observations`` with the MAP backend -> :class:`TrackingResult`.

    ``use_prior=False`` drops the pose prior (dynamics and image only: ``--no-prior``). ``rng`` is
    accepted for a uniform backend signature; the MAP tracker is deterministic and ignores it.
    """
    from sgprob.results import TrackingResult

    state = init(bundle, observations, use_prior=use_prior, config=config)
    uv = np.asarray(observations.uv, dtype=float)
    conf = np.asarray(observations.confidence, dtype=float)
    frames = range(uv.shape[0])
    if progress:
        from tqdm import tqdm
        frames = tqdm(frames, desc="map", unit="frame")
    estimates = []
    with single_blas_thread():
        for t in frames:
            state = step(state, uv[t], conf[t])
            estimates.append(state.estimate)
    model = state.model
    sl = model.params.slices
    thetas = np.array([e.theta for e in estimates]).reshape(len(estimates), model.params.size)
    G, y, x = thetas[:, sl["G"]], thetas[:, sl["y"]], thetas[:, sl["x"]]
    channels = model.layout.join(G, y)
    position, rvec = model.skeleton.root_pose_from_channels(G)
    return TrackingResult(
        joint_names=np.array(model.skeleton.names, dtype=np.str_),
        joints3d=model.skeleton.forward(channels).reshape(len(thetas), -1, 3),
        latent=x if model.prior is not None else None,
        pose=y,
        root=np.concatenate([position, rvec], axis=-1),
        log_posterior=np.array([e.log_posterior for e in estimates]),
        runtime_s=np.array([e.runtime_s for e in estimates]),
        backend="map",
        prior=getattr(model.prior, "kind", "none") if model.prior is not None else "none",
        extras={"missing_frames": np.array([t for t, e in enumerate(estimates) if e.missing], dtype=np.int64),
                "n_evaluations": np.array(state.n_evaluations),
                "evaluations": np.array([e.evaluations for e in estimates], dtype=np.int64),
                "wide_frames": np.array([t for t, e in enumerate(estimates) if e.wide], dtype=np.int64)},
    )
