"""Deterministic MAP tracker (paper §4): one L-BFGS maximisation of the frame posterior per frame.

Online, one frame at a time::

    state = init(bundle, observations)            # static pieces + empty history
    for t in range(T):
        state = step(state, uv[t], confidence[t])  # -> state.estimate (θ_t, log posterior, flags)

or simply ``track(bundle, observations)`` which loops and returns a :class:`~sgprob.results.TrackingResult`.

The frame posterior (eqs. 8-12) is ``ReprojectionLikelihood + PosePrior + SecondOrderDynamics`` over
``θ = [G, y, x]``. A multimodal SGPLVM prior traps a single local search, so each frame

1. predicts ``[Ĝ, ŷ]`` with the constant-velocity dynamics and ``x̂ = argmin_x L(x, ŷ)``;
2. builds several starts: ``(Ĝ, ŷ, x̂)``, ``(Ĝ, ŷ, x_{t−1})``, the latent extrapolation
   ``2x_{t−1} − x_{t−2}`` and the training latents nearest to ``x_{t−1}`` (with ``y = f(x)``);
   they are ranked by the posterior and the best ``n_starts`` are optimised;
3. optimises in the well-conditioned coordinates ``φ = [G, δ, x]`` with ``y = f(x) + σ(x) δ / W``
   (same objective - no Jacobian term, we want the mode in θ - but the prior becomes ``|δ|²/2 + …``,
   unit-scaled, where in θ it is 1-2 orders of magnitude stiffer than the image term);
4. follows a continuation in the prior weight (``prior_weights``, ending at 1), so that the image
   can pull the pose across the prior's ridges before the prior is fully enforced;
5. keeps the start with the highest posterior.

Frames 0 and 1 have no (or only a first-order) dynamics: every training pose is fitted to the image
by adjusting the root only (starting from the observation file's ``init`` root pose, or from frame 0),
and the best few are optimised in full. Frames where every keypoint is missing are predicted from the
dynamics (and the prior) and flagged in ``TrackingResult.extras['missing_frames']``.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import minimize

from sgprob.densities import (
    FramePosterior,
    PosePrior,
    ReprojectionLikelihood,
    SecondOrderDynamics,
    frame_layout,
)
from sgprob.errors import InputError
from sgprob.logdensity import ParameterLayout, Reparametrized

__all__ = ["DeltaCoordinates", "FrameEstimate", "MapConfig", "MapModel", "MapState", "init", "step", "track"]


@dataclass(frozen=True)
class MapConfig:
    """Tuning of the MAP tracker (defaults are the ones benchmarked in ``docs/tracking.md``).

    sigma_px: keypoint noise (pixels). robust: Student-t degrees of freedom, or None (Gaussian).
    sigma_G: dynamics noise of the root, ``(metres, radians)`` per frame (constant-velocity residual).
    sigma_y_fraction, sigma_y_floor: dynamics noise of each pose angle, as a fraction of that angle's
        standard deviation over the training poses, floored (radians).
    first_frame_sigma_scale: the zero-velocity dynamics of frame 1 is this much looser.
    damping_G, damping_y: velocity damping κ of the dynamics (:class:`SecondOrderDynamics`; 1 = paper).
    n_neighbours: training latents nearest to x_{t−1} added as starts. n_starts: starts optimised.
    prior_weights: continuation schedule of the prior weight (the last one should be 1).
    reparametrize: optimise ``[G, δ, x]`` (True) or ``[G, y, x]`` directly (False).
    variance_weight: weight of the prior's ``(D/2) ln σ²(x)`` term (:class:`PosePrior`): 1 is the MAP
        of eq. 10, 0 the mode in the non-centred coordinates ``(G, δ, x)``; 0.5 measured best.
    maxiter: L-BFGS iterations per stage. init_root_iters: iterations of the root-only fits.
    init_candidates: training poses kept from the root-only fits of frames 0 and 1.
    """

    sigma_px: float = 3.0
    robust: float | None = None
    sigma_G: tuple[float, float] = (0.02, 0.03)
    sigma_y_fraction: float = 1.0
    sigma_y_floor: float = 0.05
    first_frame_sigma_scale: float = 3.0
    damping_G: float = 0.5
    damping_y: float = 1.0
    n_neighbours: int = 3
    n_starts: int = 2
    prior_weights: tuple[float, ...] = (0.1, 1.0)
    reparametrize: bool = True
    variance_weight: float = 0.5
    maxiter: int = 60
    init_root_iters: int = 40
    init_candidates: int = 3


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
    train_y: np.ndarray
    train_x: np.ndarray
    root_init: np.ndarray
    config: MapConfig
    coords: DeltaCoordinates | None = None


@dataclass
class FrameEstimate:
    """The tracker's answer for one frame: θ ``(dim,)``, its log posterior, the time spent, and
    ``missing`` (True when no keypoint was visible and θ is a prediction)."""

    theta: np.ndarray
    log_posterior: float
    runtime_s: float
    missing: bool


@dataclass
class MapState:
    """Tracker state after ``t`` frames: the static model and the last two estimates."""

    model: MapModel
    t: int = 0
    history: tuple = ()
    estimate: FrameEstimate | None = None
    n_evaluations: int = field(default=0)


class DeltaCoordinates:
    """``θ = [G, y, x] ↔ φ = [G, δ, x]`` with ``y = f(x) + s(x) ⊙ δ``, ``s(x) = σ(x) / W``.

    In φ the SGPLVM term ``|W(y − f(x))|²/(2σ²(x))`` is ``|δ|²/2``: unit curvature, whereas in θ it
    is ``W²/σ²`` per angle, 1-2 orders of magnitude stiffer than the image term. f, σ² and their
    derivatives come from ``prior.predict_grad``.
    """

    def __init__(self, prior, params: ParameterLayout):
        self.prior = prior
        self.params = params
        self.dim = params.size
        self._G = params.slices["G"]
        self._y = params.slices["y"]
        self._x = params.slices["x"]

    def _predict(self, x):
        mean, var, dmean, dvar = self.prior.predict_grad(x)
        sd = np.sqrt(var)
        return mean, sd[..., None] / self.prior.W, dmean, dvar / (2 * sd[..., None])

    def to_theta(self, phi):
        phi = np.asarray(phi, dtype=float)
        mean, s, _, _ = self._predict(phi[..., self._x])
        theta = phi.copy()
        theta[..., self._y] = mean + s * phi[..., self._y]
        return theta

    def to_phi(self, theta):
        theta = np.asarray(theta, dtype=float)
        mean, s, _, _ = self._predict(theta[..., self._x])
        phi = theta.copy()
        phi[..., self._y] = (theta[..., self._y] - mean) / s
        return phi

    def vjp(self, phi, g):
        """``(dθ/dφ)ᵀ g`` at φ ``(dim,)``: the gradient in φ of a function with θ-gradient g."""
        x = phi[self._x]
        delta = phi[self._y]
        _, s, dmean, dsd = self._predict(x)
        gy = g[self._y]
        out = g.copy()
        out[self._y] = s * gy
        # y = f(x) + (σ(x)/W) δ: dy/dx = df/dx + (δ/W) ⊗ dσ/dx.
        out[self._x] = g[self._x] + dmean.T @ gy + dsd * float(np.sum(delta / self.prior.W * gy))
        return out

    def wrap(self, density) -> Reparametrized:
        """The density in φ with no Jacobian term: the same objective, so its mode maps to θ's mode."""
        zero = lambda u: np.zeros(np.shape(u)[:-1])
        return Reparametrized(density, self.to_theta, self.to_phi, zero, vjp=self.vjp,
                              grad_log_abs_det_jac=lambda u: np.zeros(self.dim))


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

    Raises InputError for keypoint names unknown to the skeleton, or when the observations carry no
    ``init`` root pose (the MAP tracker does not search over the root's initial placement).
    """
    config = config or MapConfig()
    prior, skeleton, layout, train_y = _bundle_parts(bundle)
    kidx = _keypoint_indices(skeleton, observations.keypoints)
    if observations.init is None:
        raise InputError("the observations have no 'init' root pose; the MAP tracker needs one for frame 0")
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
    sigma_G = np.r_[np.full(3, config.sigma_G[0]), np.full(3, config.sigma_G[1])]
    sigma_y = np.maximum(config.sigma_y_fraction * train_y.std(axis=0), config.sigma_y_floor)
    coords = DeltaCoordinates(prior, params) if (use_prior and config.reparametrize) else None
    model = MapModel(skeleton, layout, observations.camera, kidx, prior if use_prior else None, params,
                     sigma_G, sigma_y, train_y, train_x, root_init, config, coords)
    return MapState(model)


# ---------------------------------------------------------------------------- optimisation
def _pack(model: MapModel, G, y, x) -> np.ndarray:
    return model.params.pack(G=G, y=y, x=x)


def frame_posterior(model: MapModel, uv, confidence, history=(), variance_weight: float | None = None,
                    extra_components=()) -> FramePosterior:
    """The posterior of one frame (eqs. 8-9) for ``uv (K, 2)``, ``confidence (K,)``.

    Components, in this order: the reprojection likelihood, the pose prior (when the model has one;
    ``variance_weight`` defaults to the config's), the dynamics, then ``extra_components``. ``history``
    holds the previous frames' θ: two give the second-order dynamics, one the looser zero-velocity
    dynamics of frame 1, none no dynamics. The MCMC backend samples exactly this density.
    """
    cfg = model.config
    weight = cfg.variance_weight if variance_weight is None else variance_weight
    components = [ReprojectionLikelihood(model.skeleton, model.layout, model.camera, model.keypoint_indices, uv,
                                         confidence, sigma=cfg.sigma_px, robust=cfg.robust, params=model.params)]
    if model.prior is not None:
        components.append(PosePrior(model.prior, model.params, weight))
    history = tuple(history)
    if len(history) >= 2:
        components.append(SecondOrderDynamics(history[-1], history[-2], model.sigma_G, model.sigma_y,
                                              model.params, cfg.damping_G, cfg.damping_y))
    elif len(history) == 1:
        s = cfg.first_frame_sigma_scale
        components.append(SecondOrderDynamics(history[-1], history[-1], s * model.sigma_G, s * model.sigma_y,
                                              model.params))
    components.extend(extra_components)
    return FramePosterior(components)


def _maximise(model: MapModel, density, theta0: np.ndarray, maxiter: int) -> tuple[np.ndarray, float, int]:
    """L-BFGS from θ0 on ``density`` (in φ coordinates when the model has them).

    Returns ``(θ, logp(θ), evaluations)``. Non-finite values (a joint crossing the camera plane) are
    reported to L-BFGS as a very poor point so the line search backs off instead of aborting.
    """
    target = model.coords.wrap(density) if model.coords is not None else density
    u0 = model.coords.to_phi(theta0) if model.coords is not None else theta0
    count = [0]

    def objective(u):
        count[0] += 1
        value, grad = target.logp_and_grad(u)
        if not np.isfinite(value) or not np.all(np.isfinite(grad)):
            return 1e300, np.zeros_like(u)
        return -value, -grad

    res = minimize(objective, u0, jac=True, method="L-BFGS-B", options={"maxiter": maxiter, "gtol": 1e-6})
    u = res.x if np.isfinite(res.fun) and res.fun < 1e300 else u0
    theta = model.coords.to_theta(u) if model.coords is not None else u
    return theta, float(density.logp(theta)), count[0]


def _continuation(model: MapModel, posterior: FramePosterior, theta0: np.ndarray) -> tuple[np.ndarray, float, int]:
    theta, evals = theta0, 0
    weights = model.config.prior_weights if model.prior is not None else (1.0,)
    for w in weights:
        theta, _, n = _maximise(model, posterior.with_prior_weight(w), theta, model.config.maxiter)
        evals += n
    return theta, float(posterior.logp(theta)), evals


def _best_of(model: MapModel, posterior: FramePosterior, starts: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Rank ``starts (S, dim)`` by the posterior, optimise the best ``n_starts``, keep the best result."""
    order = np.argsort(-np.nan_to_num(posterior.logp_batch(starts), nan=-np.inf))
    best, best_value, evals = starts[order[0]], -np.inf, 0
    for i in order[: model.config.n_starts]:
        theta, value, n = _continuation(model, posterior, starts[i])
        evals += n
        if value > best_value:
            best, best_value = theta, value
    return best, best_value, evals


def _fit_roots(model: MapModel, likelihood: ReprojectionLikelihood, G0: np.ndarray) -> tuple[np.ndarray, int]:
    """Fit the root of every training pose to the image (pose fixed) -> ``(θ (N, dim), evaluations)``.

    All N independent 6-parameter problems are solved as one L-BFGS run on their sum, with the
    batched likelihood gradient: one vectorised kinematics call per iteration instead of N.
    """
    N = len(model.train_y)
    base = _pack(model, np.broadcast_to(G0, (N, 6)), model.train_y, model.train_x)
    sl = model.params.slices["G"]

    def objective(flat):
        thetas = base.copy()
        thetas[:, sl] = flat.reshape(N, 6)
        value, grad = likelihood.logp_and_grad_batch(thetas)
        return -float(value.sum()), -grad[:, sl].ravel()

    res = minimize(objective, base[:, sl].ravel(), jac=True, method="L-BFGS-B",
                   options={"maxiter": model.config.init_root_iters})
    base[:, sl] = res.x.reshape(N, 6)
    return base, int(res.nfev) * N


def _first_frames(model: MapModel, likelihood, posterior, G0: np.ndarray, extra=None):
    """Frames 0 and 1: root-only fits of all training poses, then full MAP from the best few."""
    fitted, evals = _fit_roots(model, likelihood, G0)
    ranked = fitted[np.argsort(-posterior.logp_batch(fitted))[: model.config.init_candidates]]
    starts = ranked if extra is None else np.vstack([extra[None], ranked])
    best, best_value = starts[0], -np.inf
    for s in starts:
        theta, value, n = _continuation(model, posterior, s)
        evals += n
        if value > best_value:
            best, best_value = theta, value
    return best, best_value, evals


def _latent_starts(model: MapModel, G_hat, y_hat, history) -> np.ndarray:
    """Starts ``(S, dim)`` for a frame with a constant-velocity prediction (see the module docstring)."""
    sl_x = model.params.slices["x"]
    x1, x2 = history[-1][sl_x], history[-2][sl_x]
    prior = model.prior
    starts = [_pack(model, G_hat, y_hat, prior.infer_latent(y_hat)), _pack(model, G_hat, y_hat, x1)]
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
    posterior = frame_posterior(model, uv, confidence, history)
    likelihood, components = posterior.components[0], posterior.components
    missing = likelihood.n_visible == 0

    if missing:
        theta, evals = _predict_missing(model, posterior, history)
    elif len(history) < 2:
        G0 = model.root_init if not history else history[-1][model.params.slices["G"]]
        theta, _, evals = _first_frames(model, likelihood, posterior, G0, history[-1] if history else None)
    else:
        dyn = components[-1]
        sl = model.params.slices
        G_hat, y_hat = dyn.mean_theta[sl["G"]], dyn.mean_theta[sl["y"]]
        if model.prior is None:
            theta, _, evals = _continuation(model, posterior, dyn.mean_theta)
        else:
            theta, _, evals = _best_of(model, posterior, _latent_starts(model, G_hat, y_hat, history))
    value = float(posterior.logp(theta))
    estimate = FrameEstimate(theta, value, time.perf_counter() - started, missing)
    return replace(state, t=state.t + 1, history=(history + (theta,))[-2:], estimate=estimate,
                   n_evaluations=state.n_evaluations + evals)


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
    theta, _, evals = _maximise(model, posterior, start, model.config.maxiter)
    return theta, evals


def _single_blas_thread():
    """One BLAS thread while tracking: L-BFGS-B's vector operations on ~70 numbers are slowed down
    several-fold (measured 5x on 2 busy cores) by multi-threaded BLAS synchronisation."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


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
    with _single_blas_thread():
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
                "n_evaluations": np.array(state.n_evaluations)},
    )
