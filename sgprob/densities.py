"""Per-frame log-density components of the tracker (paper §4, eqs. 8-12).

Every component implements the :class:`sgprob.logdensity.LogDensity` protocol over the frame's
parameter vector ``θ = [G (6 root channels), y (D pose angles), x (q latent)]`` whose blocks are named
by a :class:`sgprob.logdensity.ParameterLayout`:

- :class:`PosePrior` — ``−L(x, y)``, the learned pose prior (paper eqs. 5 and 10);
- :class:`ReprojectionLikelihood` — the image term, 2D keypoints vs. projected joints (eq. 12);
- :class:`SecondOrderDynamics` — constant-velocity Gaussian dynamics on ``G`` and ``y`` (eq. 11);
- :class:`FramePosterior` — their sum, the (unnormalised) log posterior of one frame (eqs. 8-9).

All values are log densities up to additive constants; gradients are analytic and returned with
respect to the whole of ``θ`` (zeros for blocks a component does not depend on).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import numpy as np

from sgprob.errors import InputError
from sgprob.image_term import reprojection
from sgprob.logdensity import LogDensity, ParameterLayout, logp_and_grad_batch
from sgprob.logdensity import as_theta as _as_theta
from sgprob.logdensity import as_thetas as _as_thetas
from sgprob.mocap.keypoints import KeypointKinematics

__all__ = [
    "FramePosterior",
    "GaussianPrediction",
    "LogDensity",
    "ParameterLayout",
    "PhasedRootDrift",
    "PosePrior",
    "ReprojectionLikelihood",
    "RootDrift",
    "SecondOrderDynamics",
    "dynamics_sigmas",
    "frame_layout",
    "no_prior_pose_sd",
    "per_root_channel",
]


def frame_layout(pose_dim: int, latent_dim: int = 0) -> ParameterLayout:
    """The layout of a frame's θ: ``[('G', 6), ('y', pose_dim), ('x', latent_dim)]``."""
    return ParameterLayout([("G", 6), ("y", int(pose_dim)), ("x", int(latent_dim))])


def _blocks(params: ParameterLayout) -> tuple[slice, slice, slice]:
    """The G, y and x slices of θ (x is empty when the layout has no latent block)."""
    if not isinstance(params, ParameterLayout) or params.names[:2] != ("G", "y") or \
            params.sizes[0] != 6 or not set(params.names) <= {"G", "y", "x"}:
        raise InputError(f"expected a layout [('G', 6), ('y', D), ('x', q)], got {params!r}")
    empty = slice(params.size, params.size)
    return params.slices["G"], params.slices["y"], params.slices.get("x", empty)


def _channel_map(pose_layout, n_root: int, n_pose: int) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(base (C,), index (6+D,))`` with ``join(G, y) = base`` except ``base[index] = [G, y]``.

    ``PoseLayout.join`` scatters G and y into the channel vector and fills the other channels with
    their fixed values. It is linear in (G, y) up to that constant, so probing it with unit vectors
    recovers the scatter map once; the hot paths then use plain fancy indexing.
    """
    base = np.asarray(pose_layout.join(np.zeros((1, n_root)), np.zeros((1, n_pose))), dtype=float)[0]
    n = n_root + n_pose
    eye = np.eye(n)
    probes = np.asarray(pose_layout.join(eye[:, :n_root], eye[:, n_root:]), dtype=float) - base
    index = np.argmax(np.abs(probes), axis=1)
    if not np.allclose(probes, np.eye(probes.shape[1])[index]):
        raise InputError("the pose layout does not map each of G and y to exactly one channel")
    return base, index


class PosePrior:
    """``log p(x, y | M) = −L(x, y)`` for an SGPLVM or PPCA prior (paper eqs. 5 and 10).

    ``L = |W(y − f(x))|² / (2σ²(x)) + (D/2) ln σ²(x) + |x|²/2``. With ``variance_weight = v`` the
    middle term is multiplied by ``v``: ``v = 1`` is eq. 5; ``v = 0`` is the density of the
    non-centred coordinates ``(δ, x)``, ``y = f(x) + σ(x) δ / W`` (eq. 5 plus the log-Jacobian
    ``(D/2) ln σ²(x)`` of that change of variables), i.e. ``|δ|²/2 + |x|²/2``. The MAP point of eq. 5
    is pulled towards the latent regions where σ(x) is smallest (with D ≈ 60, halving σ is worth
    ``D ln 2 ≈ 42`` nats, more than a 3-pixel error on every keypoint); the mode in (δ, x) is not.

    Parameters
    ----------
    prior:
        a fitted model with ``pose_nll(x (…,q), y (…,D)) -> (…,)``,
        ``pose_nll_grad(x, y) -> (L, dL/dx, dL/dy)`` and ``predict_grad(x) -> (f, σ², df/dx, dσ²/dx)``.
    params:
        the :class:`ParameterLayout` of θ; its pose and latent sizes must match the model.
    variance_weight:
        weight of the ``(D/2) ln σ²(x)`` term, in [0, 1].
    """

    def __init__(self, prior, params: ParameterLayout, variance_weight: float = 1.0):
        _, self._y, self._x = _blocks(params)
        if params.slices["y"].stop - params.slices["y"].start != prior.pose_dim or \
                self._x.stop - self._x.start != prior.latent_dim:
            raise InputError(f"layout {params!r} does not match the prior "
                             f"(D={prior.pose_dim}, q={prior.latent_dim})")
        if not (0.0 <= variance_weight <= 1.0):
            raise InputError(f"variance_weight must lie in [0, 1], got {variance_weight}")
        self.prior = prior
        self.params = params
        self.dim = params.size
        self.variance_weight = float(variance_weight)
        self._relief = 0.5 * prior.pose_dim * (1.0 - self.variance_weight)

    def logp(self, theta) -> float:
        return float(self.logp_batch(_as_theta(theta, self.dim)[None])[0])

    def _residual_form(self, theta):
        """``(logp, grad (dim,), scale (D,), dr/dx (D, q))`` from one ``predict_grad`` call, with
        ``−logp = |r|²/2 + v (D/2) ln σ²(x) + |x|²/2``, ``r = scale ⊙ (y − f(x))``, ``scale = W/σ(x)``."""
        theta = _as_theta(theta, self.dim)
        x, y = theta[self._x], theta[self._y]
        mean, var, dmean, dvar = self.prior.predict_grad(x)
        scale = self.prior.W / np.sqrt(var)
        r = scale * (y - mean)
        # dr/dx: the mean moves (−W/σ · df/dx) and σ rescales r (−r · dσ/dx / σ = −r · dvar/dx / (2σ²)).
        jx = -scale[:, None] * dmean - np.outer(r, dvar / (2 * var))
        log_weight = self.variance_weight * 0.5 * self.prior.pose_dim
        value = 0.5 * float(r @ r) + log_weight * float(np.log(var)) + 0.5 * float(x @ x)
        grad = np.zeros(self.dim)
        grad[self._y] = -scale * r
        grad[self._x] = -(jx.T @ r + log_weight * dvar / var + x)
        return -value, grad, scale, jx

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        value, grad, _, _ = self._residual_form(theta)
        return value, grad

    def logp_grad_and_curvature(self, theta) -> tuple[float, np.ndarray, np.ndarray]:
        """``(logp, grad (dim,), curvature (dim, dim))``: the curvature is the Gauss-Newton ``JᵀJ`` of the
        sum of squares ``|r|²/2 + |x|²/2``, ``r = W(y − f(x))/σ(x)``, a positive semi-definite
        approximation of ``−∇² logp``; the ``v (D/2) ln σ²(x)`` term contributes its gradient only."""
        value, grad, scale, jx = self._residual_form(theta)
        curvature = np.zeros((self.dim, self.dim))
        y_index = np.arange(self._y.start, self._y.stop)
        curvature[y_index, y_index] = scale * scale
        curvature[self._y, self._x] = scale[:, None] * jx
        curvature[self._x, self._y] = curvature[self._y, self._x].T
        x_block = jx.T @ jx
        x_block.flat[:: x_block.shape[0] + 1] += 1.0                    # + I, the |x|²/2 term
        curvature[self._x, self._x] = x_block
        return value, grad, curvature

    def logp_batch(self, thetas) -> np.ndarray:
        thetas = _as_thetas(thetas, self.dim)
        x = thetas[:, self._x]
        value = np.asarray(self.prior.pose_nll(x, thetas[:, self._y]), dtype=float)
        if self._relief:
            value = value - self._relief * np.log(self.prior.predict(x)[1])
        return -value


class ReprojectionLikelihood:
    """Image term: observed 2D keypoints vs. the projected skeleton joints (paper eq. 12).

    ``log p(I | G, y) = −Σ_k c_k |u_k − P(p_k(G, y))|² / (2σ²)`` (Gaussian), or, with ``robust=ν``,
    the bivariate Student-t ``−Σ_k c_k (ν+2)/2 · log(1 + |u_k − P(p_k)|² / (ν σ²))``, which tolerates
    mislabelled keypoints. Keypoints with confidence 0 or a NaN pixel position are dropped.

    Parameters
    ----------
    skeleton:
        the :class:`~sgprob.mocap.Skeleton` (``forward`` / ``jacobian``).
    layout:
        the :class:`~sgprob.mocap.PoseLayout` mapping ``(G, y)`` to the channel vector.
    camera:
        a :class:`~sgprob.camera.Camera` (``project`` / ``project_jacobian``).
    keypoint_indices:
        ``(K,)`` skeleton joint index of each keypoint.
    uv, confidence:
        ``(K, 2)`` pixels and ``(K,)`` confidences in [0, 1] of this frame.
    sigma:
        pixel noise standard deviation (px).
    robust:
        ``None`` for the Gaussian, or the Student-t degrees of freedom ``ν > 0``.
    params:
        the :class:`ParameterLayout` of θ (default: ``[G, y]`` with no latent block).
    """

    def __init__(self, skeleton, layout, camera, keypoint_indices, uv, confidence, sigma: float = 3.0,
                 robust: float | None = None, params: ParameterLayout | None = None):
        n_pose = len(layout.pose_names)
        self.params = params if params is not None else frame_layout(n_pose, 0)
        sl_G, sl_y, _ = _blocks(self.params)
        if sl_y.stop - sl_y.start != n_pose:
            raise InputError(f"parameter layout has {sl_y.stop - sl_y.start} pose entries, "
                             f"the pose layout {n_pose}")
        self.dim = self.params.size
        self.skeleton = skeleton
        self.layout = layout
        self.camera = camera
        if not (np.isfinite(sigma) and sigma > 0):
            raise InputError(f"sigma must be a positive number of pixels, got {sigma}")
        if robust is not None and not (np.isfinite(robust) and robust > 0):
            raise InputError(f"robust (Student-t degrees of freedom) must be positive, got {robust}")
        self.sigma = float(sigma)
        self.robust = None if robust is None else float(robust)

        kidx = np.asarray(keypoint_indices)
        if kidx.ndim != 1:
            raise InputError(f"keypoint_indices must have shape (K,), got {kidx.shape}")
        if not np.issubdtype(kidx.dtype, np.integer) or np.any((kidx < 0) | (kidx >= len(skeleton.names))):
            raise InputError(f"keypoint indices must be joint indices in [0, {len(skeleton.names)})")
        self.keypoint_indices = kidx
        self._base, self._chan = _channel_map(layout, 6, n_pose)
        self._gy = np.r_[np.arange(self.dim)[sl_G], np.arange(self.dim)[sl_y]]
        # Kinematics of each visible subset, shared with the copies made by with_observations.
        self._kinematics: dict = {}
        self._observe(uv, confidence)

    def _observe(self, uv, confidence) -> None:
        kidx = self.keypoint_indices
        uv = np.asarray(uv, dtype=float)
        conf = np.asarray(confidence, dtype=float)
        if uv.shape != (len(kidx), 2) or conf.shape != (len(kidx),):
            raise InputError(
                f"keypoint_indices (K,), uv (K, 2) and confidence (K,) disagree: "
                f"{kidx.shape}, {uv.shape}, {conf.shape}")
        conf = np.where(np.isfinite(conf), conf, 0.0)
        if np.any(conf < 0):
            raise InputError("keypoint confidences must be non-negative")
        keep = (conf > 0) & np.all(np.isfinite(uv), axis=1)
        self.joint_index = kidx[keep]
        self.uv = uv[keep]
        self.confidence = conf[keep]
        self.n_visible = int(keep.sum())
        key = tuple(self.joint_index.tolist())
        if self.n_visible and key not in self._kinematics:
            self._kinematics[key] = KeypointKinematics(self.skeleton, self.joint_index, self._chan)
        self._kin = self._kinematics.get(key)

    def with_observations(self, uv, confidence) -> ReprojectionLikelihood:
        """The same term for another frame of the same keypoints, ``uv (K, 2)``, ``confidence (K,)``.

        Shares the channel map and the kinematics (built once per visible subset, ~4 ms on the golf
        skeleton), so a tracker pays them once per sequence instead of once per frame.
        """
        new = copy.copy(self)
        new._observe(uv, confidence)
        return new

    def channels(self, thetas) -> np.ndarray:
        """``(…, C)`` skeleton channels of parameter vectors ``(…, dim)``."""
        thetas = np.asarray(thetas, dtype=float)
        out = np.empty(thetas.shape[:-1] + self._base.shape)
        out[...] = self._base
        out[..., self._chan] = thetas[..., self._gy]
        return out

    def _terms(self, thetas, want_grad: bool, want_jacobian: bool = False):
        """Compiled value ``(B,)``, channel gradient ``(B, 6+D)``, weights ``−d logp / d|r|²`` ``(B, K)`` and
        (``want_jacobian``) the pixels' channel Jacobian ``(B, K, 2, 6+D)``."""
        return reprojection(self._kin, self.camera, self.channels(thetas), self.uv, self.confidence, self.sigma,
                            self.robust, want_grad, want_jacobian)

    def logp(self, theta) -> float:
        return float(self.logp_batch(_as_theta(theta, self.dim)[None])[0])

    def logp_batch(self, thetas) -> np.ndarray:
        thetas = _as_thetas(thetas, self.dim)
        if self.n_visible == 0:
            return np.zeros(len(thetas))
        return self._terms(thetas, want_grad=False)[0]

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        value, grad = self.logp_and_grad_batch(_as_theta(theta, self.dim)[None])
        return float(value[0]), grad[0]

    def logp_and_grad_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """Values ``(B,)`` and gradients ``(B, dim)`` of many parameter vectors in one compiled pass
        (:func:`sgprob.image_term.reprojection`)."""
        thetas = _as_thetas(thetas, self.dim)
        grad = np.zeros(thetas.shape)
        if self.n_visible == 0:
            return np.zeros(len(thetas)), grad
        value, grad[:, self._gy], _, _ = self._terms(thetas, want_grad=True)
        return value, grad

    def logp_grad_and_curvature(self, theta) -> tuple[float, np.ndarray, np.ndarray]:
        """``(logp, grad (dim,), curvature (dim, dim))`` with the Gauss-Newton curvature
        ``Σ_k 2 w_k J_kᵀ J_k`` (``J_k = dP(p_k)/dθ``, ``(2, dim)`` pixels per unit of θ): the exact
        ``−∇² logp`` of the Gaussian term at zero residual, and for the Student-t the iteratively
        reweighted least-squares curvature, positive semi-definite either way."""
        theta = _as_theta(theta, self.dim)
        grad = np.zeros(self.dim)
        curvature = np.zeros((self.dim, self.dim))
        if self.n_visible == 0:
            return 0.0, grad, curvature
        value, grad_gy, w, jac = self._terms(theta[None], want_grad=True, want_jacobian=True)
        grad[self._gy] = grad_gy[0]
        weighted = np.repeat(np.sqrt(2 * w[0]), 2)[:, None] * jac[0].reshape(2 * self.n_visible, -1)
        # G and y are the leading, adjacent blocks of θ (_blocks checks it), so _gy is a slice.
        block = slice(0, len(self._gy))
        curvature[block, block] = weighted.T @ weighted
        return float(value[0]), grad, curvature

    def residuals(self, theta) -> np.ndarray:
        """``(K_visible, 2)`` pixel residuals ``u − P(p)`` at θ (for diagnostics)."""
        theta = _as_theta(theta, self.dim)
        if self.n_visible == 0:
            return np.zeros((0, 2))
        return self.uv - self.camera.project(self._kin.positions(self.channels(theta[None]))[0])


def no_prior_pose_sd(train_y, factor: float) -> np.ndarray:
    """``(D,)``: the sd of frame 0's pose prior around the mean training pose when a track has no learned prior
    (``--no-prior``), ``factor`` training standard deviations floored at 0.1 rad. Frame 0 has no dynamics, and
    without it the directions of y the image does not see (all of them on a frame without keypoints) would be
    improper for the MCMC and particle-filter backends."""
    return np.maximum(float(factor) * np.asarray(train_y, dtype=float).std(axis=0), 0.1)


def per_root_channel(value, name: str) -> np.ndarray:
    """``(6,)`` values for the root channels (translations first) from one number or a pair
    ``(translation, rotation)``; ``name`` names the setting in the error."""
    try:
        pair = np.broadcast_to(np.asarray(value, dtype=float), (2,))
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number or a pair (translation, rotation), got {value!r}") from None
    return np.repeat(pair, 3)


def dynamics_sigmas(poses_G, poses_y, scale: float = 2.0, floor_G=(0.005, 0.01), floor_y: float = 0.01):
    """Dynamics noise standard deviations from a training motion's second differences.

    ``poses_G (T, 6)`` and ``poses_y (T, D)`` must be sampled at the tracking frame rate. The
    constant-velocity prediction error of the exemplar is ``Δ²θ_t = θ_t − 2θ_{t−1} + θ_{t−2}``; its
    root-mean-square per channel, times ``scale`` (> 1: a test motion may be faster or jerkier than the
    exemplar), is the noise level. Floors keep channels that barely move in training from freezing:
    ``floor_G = (metres, radians)`` for the root's position and rotation channels, ``floor_y`` radians.

    Returns ``(sigma_G (6,), sigma_y (D,))``.
    """
    G = np.asarray(poses_G, dtype=float)
    y = np.asarray(poses_y, dtype=float)
    if G.ndim != 2 or G.shape[1] != 6 or y.ndim != 2 or len(y) != len(G):
        raise InputError(f"expected G (T, 6) and y (T, D) with the same T, got {G.shape} and {y.shape}")
    if len(G) < 3:
        raise InputError("at least 3 frames are needed for second differences")
    rms = lambda a: np.sqrt(np.mean(np.diff(a, n=2, axis=0) ** 2, axis=0))
    floor = per_root_channel(floor_G, "floor_G")
    return np.maximum(scale * rms(G), floor), np.maximum(scale * rms(y), floor_y)


class RootDrift:
    """The exemplar's mean root velocity, in the root's own frame: where a damped root velocity decays to.

    The constant-velocity dynamics damp the root's velocity (κ < 1) so that a velocity the image does not
    observe - the depth, seen from one camera - cannot integrate into a drift. Damped toward zero, though,
    the prediction also holds back a walker, whose root travels at ~1.3 m/s (the oblique walks' depth then
    lagged by 0.5-0.8 m, docs/tracking.md, "The exemplar's root velocity"). Damped toward the velocity the
    exemplar moved at, in the root's frame (a walker walks forward; a golfer's root stays nearly put: 0.08
    m/s), the prediction keeps a walker walking and still lets an unobserved velocity decay.

    ``velocity (3,)``: metres per second along the root frame's axes. :meth:`from_exemplar` measures it.
    """

    def __init__(self, skeleton, velocity):
        velocity = np.asarray(velocity, dtype=float)
        if velocity.shape != (3,) or not np.all(np.isfinite(velocity)):
            raise InputError(f"velocity must be 3 finite numbers (m/s), got {velocity!r}")
        self.skeleton = skeleton
        self.velocity = velocity
        axis = skeleton.root_translation_axis
        self._moves = axis >= 0                      # the root channels that translate, and their world axes
        self._axes = axis[self._moves]

    @classmethod
    def from_exemplar(cls, skeleton, root_channels, times) -> RootDrift:
        """From the exemplar's root channels ``(N, 6)`` at ``times (N,)`` seconds (increasing, N >= 2): the
        mean over consecutive pairs of ``R_iᵀ (p_{i+1} − p_i) / (t_{i+1} − t_i)`` (``R_i``, ``p_i``: the root's
        world rotation and position at frame i)."""
        G = np.asarray(root_channels, dtype=float)
        t = np.asarray(times, dtype=float)
        if G.ndim != 2 or G.shape[1] != 6 or t.shape != (len(G),) or len(G) < 2:
            raise InputError(f"expected root channels (N >= 2, 6) and times (N,), got {G.shape} and {t.shape}")
        dt = np.diff(t)
        if not np.all(np.isfinite(G)) or not np.all(np.isfinite(dt) & (dt > 0)):
            raise InputError("root channels must be finite and times strictly increasing")
        position, rotation = skeleton.root_frame_from_channels(G)
        local = np.einsum("nji,nj->ni", rotation[:-1], np.diff(position, axis=0) / dt[:, None])
        return cls(skeleton, local.mean(axis=0))

    def per_frame(self, G, dt: float, pose=None, before=None) -> np.ndarray:
        """``(…, 6)``: the change of the root channels ``G (…, 6)`` over ``dt`` seconds at the drift
        velocity (rotations unchanged). The mean drift does not depend on the last two poses ``pose``,
        ``before`` (:class:`PhasedRootDrift` does)."""
        G = np.asarray(G, dtype=float)
        _, rotation = self.skeleton.root_frame_from_channels(G)
        step = float(dt) * rotation @ self.velocity                    # (…, 3) world metres
        out = np.zeros(G.shape)
        out[..., self._moves] = step[..., self._axes]
        return out


class PhasedRootDrift(RootDrift):
    """The exemplar's root velocity *at the phase of the motion* the tracked pose is in (opt-in,
    ``MapConfig(exemplar_drift="phase")``).

    A golfer's hips turn at up to 5 rad/s in the downswing and back the other way in the backswing: the mean
    velocity of the whole exemplar (:class:`RootDrift`) is ~0 there, so a damped prediction lags the turn
    (docs/tracking.md, "Why the downswing fails"). This drift is a kernel regression over the training frames
    of the exemplar's root translation velocity (in the root's frame) and root rotation-channel rates, weighed
    by how close the tracked pose and pose velocity are to each training pose's: the pose alone does not tell
    the backswing from the downswing, which pass through similar poses in opposite directions.

    ``velocity (3,)``: the mean velocity, used without a pose; ``poses (N, D)``,
    ``pose_rates (N, D)`` (rad/s), ``velocities (N, 3)`` (m/s, root frame), ``rotation_rates (N, 6)`` (rad/s
    of the root rotation channels, 0 on the translation channels): the training frames'. The kernel's widths
    are the median distances between consecutive training poses and between consecutive pose rates.
    """

    def __init__(self, skeleton, velocity, poses, pose_rates, velocities, rotation_rates):
        super().__init__(skeleton, velocity)
        self.poses, self.pose_rates = np.asarray(poses, dtype=float), np.asarray(pose_rates, dtype=float)
        self.velocities, self.rotation_rates = np.asarray(velocities, dtype=float), np.asarray(rotation_rates, dtype=float)
        N = len(self.poses)
        if N < 3 or self.pose_rates.shape != self.poses.shape or self.velocities.shape != (N, 3) \
                or self.rotation_rates.shape != (N, 6):
            raise InputError(f"need >= 3 training frames with poses, pose rates (N, D), velocities (N, 3) and "
                             f"rotation rates (N, 6); got {self.poses.shape}, {self.pose_rates.shape}, "
                             f"{self.velocities.shape}, {self.rotation_rates.shape}")
        width = lambda a: max(float(np.median(np.linalg.norm(np.diff(a, axis=0), axis=1))), 1e-9)
        self.pose_width, self.rate_width = width(self.poses), width(self.pose_rates)

    @classmethod
    def from_exemplar(cls, skeleton, root_channels, times, poses) -> PhasedRootDrift:
        """From the exemplar's root channels ``(N, 6)``, poses ``(N, D)`` at ``times (N,)`` seconds (increasing):
        rates by central differences (one-sided at the ends), rotation channels unwrapped first."""
        mean = RootDrift.from_exemplar(skeleton, root_channels, times)
        G, t = np.asarray(root_channels, dtype=float), np.asarray(times, dtype=float)
        poses = np.asarray(poses, dtype=float)
        if poses.ndim != 2 or len(poses) != len(G) or len(G) < 3:
            raise InputError(f"expected >= 3 poses (N, D) for the root channels {G.shape}, got {poses.shape}")
        position, rotation = skeleton.root_frame_from_channels(G)
        velocities = np.einsum("nji,nj->ni", rotation, np.gradient(position, t, axis=0))
        turns = ~mean._moves
        rotation_rates = np.zeros(G.shape)
        rotation_rates[:, turns] = np.gradient(np.unwrap(G[:, turns], axis=0), t, axis=0)
        return cls(skeleton, mean.velocity, poses, np.gradient(poses, t, axis=0), velocities, rotation_rates)

    def per_frame(self, G, dt: float, pose=None, before=None) -> np.ndarray:
        """``(…, 6)``: the change of the root channels ``G (…, 6)`` over ``dt`` seconds (one frame) at the
        exemplar's velocity and rotation rates at the phase of the last frame's ``pose (…, D)`` and its rate
        ``(pose − before) / dt`` from the frame before (``before`` None: the pose alone); without a pose,
        :class:`RootDrift`'s mean velocity."""
        if pose is None:
            return super().per_frame(G, dt)
        pose = np.asarray(pose, dtype=float)
        d2 = np.sum((self.poses - pose[..., None, :]) ** 2, axis=-1) / self.pose_width ** 2   # (…, N)
        if before is not None:
            rate = (pose - np.asarray(before, dtype=float)) / float(dt)
            d2 = d2 + np.sum((self.pose_rates - rate[..., None, :]) ** 2, axis=-1) / self.rate_width ** 2
        w = np.exp(-0.5 * (d2 - d2.min(axis=-1, keepdims=True)))
        w /= w.sum(axis=-1, keepdims=True)
        _, rotation = self.skeleton.root_frame_from_channels(np.asarray(G, dtype=float))
        out = float(dt) * (w @ self.rotation_rates)
        step = float(dt) * (rotation @ (w @ self.velocities)[..., None])[..., 0]               # (…, 3) world metres
        out[..., self._moves] += step[..., self._axes]
        return out


class SecondOrderDynamics:
    """Constant-velocity Gaussian dynamics on G and y (paper eq. 11).

    ``log p(G_t, y_t | θ_{t−1}, θ_{t−2}) = −½ |(θ_t − (2 θ_{t−1} − θ_{t−2})) / σ|²`` over the G and y
    blocks (the paper prints ``2y_{t−1} + y_{t−2}``, a typo for the constant-velocity prediction).
    The latent x has no dynamics: the pose prior ties it to y.

    ``damping_G`` (scalar or ``(6,)``), ``damping_y`` (κ, default 1 = the paper) shrink the velocity of the
    prediction, ``θ_{t−1} + κ (θ_{t−1} − θ_{t−2})``. With κ = 1 a constant velocity costs nothing, so a velocity the
    image does not observe (the root's depth, seen from one camera) persists and integrates into a
    drift of metres; κ < 1 lets such a velocity decay - toward zero, or toward ``drift`` ((6,) per frame, for
    G: the :class:`RootDrift` of the exemplar), ``θ_{t−1} + κ (θ_{t−1} − θ_{t−2}) + (1 − κ) drift``.

    ``rotation_df = ν`` (opt-in; None: Gaussian) makes the noise of the root's three rotation channels a
    Student-t with ν degrees of freedom and scale σ, ``−(ν+1)/2 · log(1 + z²/ν)`` per channel: a turn of the
    body faster than the prediction costs logarithmically instead of quadratically, so a track that lags a
    fast turn can catch up (docs/tracking.md, "Heavy-tailed root rotation").

    Parameters
    ----------
    prev1, prev2:
        θ at frames t−1 and t−2, ``(dim,)``.
    sigma_G, sigma_y:
        noise standard deviations, scalars or ``(6,)`` / ``(D,)`` (see :func:`dynamics_sigmas`).
    params:
        the :class:`ParameterLayout` of θ.
    """

    def __init__(self, prev1, prev2, sigma_G, sigma_y, params: ParameterLayout, damping_G=1.0,
                 damping_y: float = 1.0, drift=None, rotation_df: float | None = None):
        sl_G, sl_y, _ = _blocks(params)
        self.params = params
        self.dim = params.size
        prev1 = _as_theta(prev1, self.dim)
        prev2 = _as_theta(prev2, self.dim)
        self._gy = np.r_[np.arange(self.dim)[sl_G], np.arange(self.dim)[sl_y]]
        # G and y are the leading, adjacent blocks of θ (_blocks checks it): the batched methods slice them.
        self._block = slice(0, len(self._gy))
        try:
            sg = np.broadcast_to(np.asarray(sigma_G, dtype=float), (6,))
            sy = np.broadcast_to(np.asarray(sigma_y, dtype=float), (sl_y.stop - sl_y.start,))
        except ValueError:
            raise InputError("sigma_G must be a scalar or (6,), sigma_y a scalar or (D,)") from None
        sigma = np.r_[sg, sy]
        if not np.all(np.isfinite(sigma) & (sigma > 0)):
            raise InputError("dynamics standard deviations must be positive and finite")
        try:
            kappa = np.r_[np.broadcast_to(np.asarray(damping_G, dtype=float), (6,)),
                          np.full(len(sy), float(damping_y))]
        except (TypeError, ValueError):
            raise InputError("damping_G must be a scalar or (6,), damping_y a scalar") from None
        if not np.all((kappa >= 0.0) & (kappa <= 1.0)):
            raise InputError(f"dampings must lie in [0, 1], got {damping_G}, {damping_y}")
        self.sigma = sigma
        self._precision = 1.0 / sigma ** 2
        self.mean_theta = prev1.copy()
        self.mean_theta[self._gy] = prev1[self._gy] + kappa * (prev1[self._gy] - prev2[self._gy])
        if drift is not None:
            drift = np.asarray(drift, dtype=float)
            if drift.shape != (6,) or not np.all(np.isfinite(drift)):
                raise InputError(f"drift must be 6 finite numbers (the root channels' change per frame), got {drift!r}")
            self.mean_theta[sl_G] += (1.0 - kappa[:6]) * drift
        if rotation_df is not None and not (np.isfinite(rotation_df) and rotation_df > 0):
            raise InputError(f"rotation_df must be positive (or None for Gaussian dynamics), got {rotation_df!r}")
        self.rotation_df = None if rotation_df is None else float(rotation_df)

    @property
    def mean(self) -> np.ndarray:
        """``(6+D,)`` the constant-velocity prediction of ``[G, y]``."""
        return self.mean_theta[self._gy]

    def _rotation_logp(self, rot: np.ndarray) -> np.ndarray:
        """The Student-t log density of standardised rotation residuals (elementwise)."""
        return -0.5 * (self.rotation_df + 1) * np.log1p(rot ** 2 / self.rotation_df)

    def _value(self, z: np.ndarray):
        """``logp`` of standardised residuals ``z (6+D,)`` (a float) or ``(B, 6+D)`` (``(B,)``). The Gaussian sum
        is the paper's; the Student-t channels replace their ``−z²/2``."""
        # Not the sum of channel_logp: summed in this order the Gaussian default keeps its exact arithmetic, and
        # with it the tracks and chains the documents record (a different order moved them at round-off).
        value = -0.5 * (float(z @ z) if z.ndim == 1 else np.sum(z ** 2, axis=1))
        if self.rotation_df is None:
            return value
        rot = z[..., 3:6]
        return value + np.sum(0.5 * rot ** 2 + self._rotation_logp(rot), axis=-1)

    def _weights(self, z: np.ndarray) -> np.ndarray:
        """``−d logp / d(z²/2)`` per channel, ``z (..., 6+D)``: 1, and ``(ν+1)/(ν+z²)`` on the Student-t
        channels."""
        weights = np.ones(z.shape)
        if self.rotation_df is not None:
            weights[..., 3:6] = (self.rotation_df + 1) / (self.rotation_df + z[..., 3:6] ** 2)
        return weights

    def channel_logp(self, theta) -> np.ndarray:
        """``(6+D,)`` the log density of each channel of ``[G, y]`` at θ (they sum to :meth:`logp`): which part of
        the motion the dynamics penalise (``benchmarks/diagnose_map_frames.py``)."""
        z = (_as_theta(theta, self.dim)[self._gy] - self.mean) / self.sigma
        values = -0.5 * z ** 2
        if self.rotation_df is not None:
            values[3:6] = self._rotation_logp(z[3:6])
        return values

    def logp(self, theta) -> float:
        return float(self._value((_as_theta(theta, self.dim)[self._gy] - self.mean) / self.sigma))

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        value, grad, _ = self._value_grad_weights(theta)
        return value, grad

    def _value_grad_weights(self, theta):
        z = (_as_theta(theta, self.dim)[self._gy] - self.mean) / self.sigma
        weights = self._weights(z)
        grad = np.zeros(self.dim)
        grad[self._gy] = -weights * z / self.sigma
        return float(self._value(z)), grad, weights

    def logp_grad_and_curvature(self, theta) -> tuple[float, np.ndarray, np.ndarray]:
        """``(logp, grad (dim,), curvature (dim, dim))``; the curvature ``diag(1/σ²)`` is exact for the Gaussian
        channels; on the Student-t ones it is the reweighted ``diag(w/σ²)`` (positive, as in the image term)."""
        value, grad, weights = self._value_grad_weights(theta)
        curvature = np.zeros((self.dim, self.dim))
        curvature[self._gy, self._gy] = self._precision * weights
        return value, grad, curvature

    def logp_batch(self, thetas) -> np.ndarray:
        return self._value((_as_thetas(thetas, self.dim)[:, self._block] - self.mean) / self.sigma)

    def logp_and_grad_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        thetas = _as_thetas(thetas, self.dim)
        z = (thetas[:, self._block] - self.mean) / self.sigma
        grad = np.zeros(thetas.shape)
        grad[:, self._block] = -(z if self.rotation_df is None else self._weights(z) * z) / self.sigma
        return self._value(z), grad


class GaussianPrediction:
    """``log N([G, y]; mean, cov)`` (unnormalised): a predictive density of the frame's root and pose.

    The dynamics of eq. 11 with the previous frames' uncertainty integrated out
    (:mod:`sgprob.inference.history`): with the history Gaussian rather than known, the prediction's
    covariance is the dynamics noise plus the propagated history covariance, a full ``(6+D, 6+D)`` matrix.

    Parameters
    ----------
    mean: ``(6+D,)``; cov: ``(6+D, 6+D)`` symmetric positive definite.
    params: the :class:`ParameterLayout` of θ.
    template: optional ``(dim,)`` θ whose latent block fills :attr:`mean_theta` (e.g. the previous
        frame's, as :class:`SecondOrderDynamics` does); zeros if None.
    """

    def __init__(self, mean, cov, params: ParameterLayout, template=None):
        sl_G, sl_y, _ = _blocks(params)
        self.params = params
        self.dim = params.size
        self._gy = np.r_[np.arange(self.dim)[sl_G], np.arange(self.dim)[sl_y]]
        n = len(self._gy)
        self.mean = np.asarray(mean, dtype=float)
        cov = np.asarray(cov, dtype=float)
        if self.mean.shape != (n,) or cov.shape != (n, n):
            raise InputError(f"mean must be ({n},) and cov ({n}, {n}), got {self.mean.shape} and {cov.shape}")
        if not (np.all(np.isfinite(self.mean)) and np.all(np.isfinite(cov))):
            raise InputError("mean and cov must be finite")
        try:
            chol = np.linalg.cholesky(0.5 * (cov + cov.T))
        except np.linalg.LinAlgError:
            raise InputError("cov must be positive definite") from None
        self.cov = cov
        self.mean_theta = np.zeros(self.dim) if template is None else _as_theta(template, self.dim).copy()
        self.mean_theta[self._gy] = self.mean
        # Whitening z = L^-1 (θ − mean) as one matrix: the batched value is then a single matmul.
        self._white = np.linalg.inv(chol)
        self.precision = self._white.T @ self._white

    def logp(self, theta) -> float:
        z = self._white @ (_as_theta(theta, self.dim)[self._gy] - self.mean)
        return -0.5 * float(z @ z)

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        r = _as_theta(theta, self.dim)[self._gy] - self.mean
        pr = self.precision @ r
        grad = np.zeros(self.dim)
        grad[self._gy] = -pr
        return -0.5 * float(r @ pr), grad

    def logp_grad_and_curvature(self, theta) -> tuple[float, np.ndarray, np.ndarray]:
        """``(logp, grad (dim,), curvature (dim, dim))``; the curvature (the precision) is exact."""
        value, grad = self.logp_and_grad(theta)
        curvature = np.zeros((self.dim, self.dim))
        curvature[np.ix_(self._gy, self._gy)] = self.precision
        return value, grad, curvature

    def logp_batch(self, thetas) -> np.ndarray:
        z = (_as_thetas(thetas, self.dim)[:, self._gy] - self.mean) @ self._white.T
        return -0.5 * np.sum(z * z, axis=1)

    def logp_and_grad_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        thetas = _as_thetas(thetas, self.dim)
        r = thetas[:, self._gy] - self.mean
        pr = r @ self.precision
        grad = np.zeros(thetas.shape)
        grad[:, self._gy] = -pr
        return -0.5 * np.sum(r * pr, axis=1), grad


class FramePosterior:
    """Unnormalised log posterior of one frame: the sum of its components (paper eqs. 8-9).

    ``prior_weight`` multiplies every :class:`PosePrior` component; ``1`` is the posterior, smaller
    values relax the prior for a continuation (start image-driven, then tighten the prior).
    """

    def __init__(self, components: Sequence, prior_weight: float = 1.0):
        components = list(components)
        if not components:
            raise InputError("a frame posterior needs at least one component")
        dims = {c.dim for c in components}
        if len(dims) != 1:
            raise InputError(f"components disagree on the parameter dimension: {sorted(dims)}")
        if not (np.isfinite(prior_weight) and prior_weight >= 0):
            raise InputError(f"prior_weight must be non-negative, got {prior_weight}")
        self.components = components
        self.dim = dims.pop()
        self.prior_weight = float(prior_weight)
        self._weights = [self.prior_weight if isinstance(c, PosePrior) else 1.0 for c in components]

    def with_prior_weight(self, prior_weight: float) -> FramePosterior:
        """The same posterior with another prior weight (components are shared, not copied)."""
        return FramePosterior(self.components, prior_weight)

    def logp(self, theta) -> float:
        return float(sum(w * c.logp(theta) for w, c in zip(self._weights, self.components) if w))

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        value = 0.0
        grad = np.zeros(self.dim)
        for w, c in zip(self._weights, self.components):
            if w:
                v, g = c.logp_and_grad(theta)
                value += w * v
                grad += g if w == 1.0 else w * g
        return value, grad

    def logp_grad_and_curvature(self, theta) -> tuple[float, np.ndarray, np.ndarray]:
        """``(logp, grad (dim,), curvature (dim, dim))``: the weighted sums of the components' values,
        gradients and positive semi-definite curvatures (for Gauss-Newton / Levenberg-Marquardt)."""
        value, grad, curvature = 0.0, np.zeros(self.dim), np.zeros((self.dim, self.dim))
        for w, c in zip(self._weights, self.components):
            if w:
                v, g, h = c.logp_grad_and_curvature(theta)
                # w * h is h when w = 1 (the posterior itself): skip the (dim, dim) product.
                value += w * v
                grad += g if w == 1.0 else w * g
                curvature += h if w == 1.0 else w * h
        return value, grad, curvature

    def logp_batch(self, thetas) -> np.ndarray:
        thetas = _as_thetas(thetas, self.dim)
        total = np.zeros(len(thetas))
        for w, c in zip(self._weights, self.components):
            if w:
                total += w * c.logp_batch(thetas)
        return total

    def logp_and_grad_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        thetas = _as_thetas(thetas, self.dim)
        value, grad = np.zeros(len(thetas)), np.zeros(thetas.shape)
        for w, c in zip(self._weights, self.components):
            if w:
                v, g = logp_and_grad_batch(c, thetas)
                value += w * v
                grad += g if w == 1.0 else w * g
        return value, grad
