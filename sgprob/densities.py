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

from collections.abc import Sequence

import numpy as np

from sgprob.errors import InputError
from sgprob.logdensity import ParameterLayout

__all__ = [
    "PosePrior",
    "ReprojectionLikelihood",
    "SecondOrderDynamics",
    "FramePosterior",
    "dynamics_sigmas",
]


def _as_theta(theta, dim: int) -> np.ndarray:
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (dim,):
        raise InputError(f"expected a parameter vector of shape ({dim},), got {theta.shape}")
    return theta


def _as_thetas(thetas, dim: int) -> np.ndarray:
    thetas = np.asarray(thetas, dtype=float)
    if thetas.ndim != 2 or thetas.shape[1] != dim:
        raise InputError(f"expected parameter vectors of shape (B, {dim}), got {thetas.shape}")
    return thetas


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

    Parameters
    ----------
    prior:
        a fitted model with ``pose_nll(x (…,q), y (…,D)) -> (…,)`` and
        ``pose_nll_grad(x (q,), y (D,)) -> (L, dL/dx (q,), dL/dy (D,))``.
    params:
        the :class:`ParameterLayout` of θ; its pose and latent sizes must match the model.
    """

    def __init__(self, prior, params: ParameterLayout):
        self.prior = prior
        self.params = params
        self.dim = params.dim

    def logp(self, theta) -> float:
        theta = _as_theta(theta, self.dim)
        p = self.params
        return -float(self.prior.pose_nll(theta[p.x], theta[p.y]))

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        theta = _as_theta(theta, self.dim)
        p = self.params
        value, d_x, d_y = self.prior.pose_nll_grad(theta[p.x], theta[p.y])
        grad = np.zeros(self.dim)
        grad[p.y] = -np.asarray(d_y)
        grad[p.x] = -np.asarray(d_x)
        return -float(value), grad

    def logp_batch(self, thetas) -> np.ndarray:
        thetas = _as_thetas(thetas, self.dim)
        p = self.params
        return -np.asarray(self.prior.pose_nll(thetas[:, p.x], thetas[:, p.y]), dtype=float)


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
        self.params = params if params is not None else ParameterLayout(n_pose, 0)
        if self.params.pose_dim != n_pose:
            raise InputError(f"parameter layout has {self.params.pose_dim} pose entries, the pose layout {n_pose}")
        self.dim = self.params.dim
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
        uv = np.asarray(uv, dtype=float)
        conf = np.asarray(confidence, dtype=float)
        if kidx.ndim != 1 or uv.shape != (len(kidx), 2) or conf.shape != (len(kidx),):
            raise InputError(
                f"keypoint_indices (K,), uv (K, 2) and confidence (K,) disagree: "
                f"{kidx.shape}, {uv.shape}, {conf.shape}")
        if not np.issubdtype(kidx.dtype, np.integer) or np.any((kidx < 0) | (kidx >= len(skeleton.names))):
            raise InputError(f"keypoint indices must be joint indices in [0, {len(skeleton.names)})")
        conf = np.where(np.isfinite(conf), conf, 0.0)
        if np.any(conf < 0):
            raise InputError("keypoint confidences must be non-negative")
        keep = (conf > 0) & np.all(np.isfinite(uv), axis=1)
        self.joint_index = kidx[keep]
        self.uv = uv[keep]
        self.confidence = conf[keep]
        self.n_visible = int(keep.sum())

        self._base, self._chan = _channel_map(layout, self.params.root_dim, n_pose)
        # The (G, y) block of θ, contiguous by construction of ParameterLayout.
        self._gy = np.r_[np.arange(self.dim)[self.params.G], np.arange(self.dim)[self.params.y]]

    def channels(self, thetas) -> np.ndarray:
        """``(…, C)`` skeleton channels of parameter vectors ``(…, dim)``."""
        thetas = np.asarray(thetas, dtype=float)
        out = np.broadcast_to(self._base, thetas.shape[:-1] + self._base.shape).copy()
        out[..., self._chan] = thetas[..., self._gy]
        return out

    def _weights(self, sq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-keypoint log density ``(…, K)`` and ``−d logp / d(|r|²)`` from squared residuals."""
        s2 = self.sigma ** 2
        if self.robust is None:
            return -self.confidence * sq / (2 * s2), np.broadcast_to(self.confidence / (2 * s2), sq.shape)
        nu = self.robust
        value = -self.confidence * (nu + 2) / 2 * np.log1p(sq / (nu * s2))
        return value, self.confidence * (nu + 2) / (2 * (nu * s2 + sq))

    def logp(self, theta) -> float:
        return float(self.logp_batch(_as_theta(theta, self.dim)[None])[0])

    def logp_batch(self, thetas) -> np.ndarray:
        thetas = _as_thetas(thetas, self.dim)
        if self.n_visible == 0:
            return np.zeros(len(thetas))
        positions = self.skeleton.forward(self.channels(thetas))[:, self.joint_index]
        residual = self.uv - self.camera.project(positions)
        value, _ = self._weights(np.sum(residual ** 2, axis=-1))
        return value.sum(axis=-1)

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        theta = _as_theta(theta, self.dim)
        grad = np.zeros(self.dim)
        if self.n_visible == 0:
            return 0.0, grad
        positions, dpos = self.skeleton.jacobian(self.channels(theta))
        # Only the keypoint joints and the channels that G and y drive enter the chain rule.
        dpos = dpos[self.joint_index][:, :, self._chan]                  # (K, 3, 6+D)
        projected, dproj = self.camera.project_jacobian(positions[self.joint_index])  # (K,2), (K,2,3)
        residual = self.uv - projected
        value, w = self._weights(np.sum(residual ** 2, axis=-1))
        # d logp / d projected = 2 w r (w = −d logp / d|r|², r = u − P).
        d_proj = 2 * w[:, None] * residual                                 # (K, 2)
        d_pos = np.einsum("ka,kab->kb", d_proj, dproj)                     # (K, 3)
        grad[self._gy] = np.einsum("kb,kbc->c", d_pos, dpos)
        return float(value.sum()), grad

    def residuals(self, theta) -> np.ndarray:
        """``(K_visible, 2)`` pixel residuals ``u − P(p)`` at θ (for diagnostics)."""
        theta = _as_theta(theta, self.dim)
        positions = self.skeleton.forward(self.channels(theta))[self.joint_index]
        return self.uv - self.camera.project(positions)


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
    rms = lambda a: np.sqrt(np.mean(np.diff(a, n=2, axis=0) ** 2, axis=0))  # noqa: E731
    floor = np.r_[np.full(3, floor_G[0]), np.full(3, floor_G[1])]
    return np.maximum(scale * rms(G), floor), np.maximum(scale * rms(y), floor_y)


class SecondOrderDynamics:
    """Constant-velocity Gaussian dynamics on G and y (paper eq. 11).

    ``log p(G_t, y_t | θ_{t−1}, θ_{t−2}) = −½ |(θ_t − (2 θ_{t−1} − θ_{t−2})) / σ|²`` over the G and y
    blocks (the paper prints ``2y_{t−1} + y_{t−2}``, a typo for the constant-velocity prediction).
    The latent x has no dynamics: the pose prior ties it to y.

    Parameters
    ----------
    prev1, prev2:
        θ at frames t−1 and t−2, ``(dim,)``.
    sigma_G, sigma_y:
        noise standard deviations, scalars or ``(6,)`` / ``(D,)`` (see :func:`dynamics_sigmas`).
    params:
        the :class:`ParameterLayout` of θ.
    """

    def __init__(self, prev1, prev2, sigma_G, sigma_y, params: ParameterLayout):
        self.params = params
        self.dim = params.dim
        prev1 = _as_theta(prev1, self.dim)
        prev2 = _as_theta(prev2, self.dim)
        p = params
        self._gy = np.r_[np.arange(self.dim)[p.G], np.arange(self.dim)[p.y]]
        sg = np.broadcast_to(np.asarray(sigma_G, dtype=float), (p.root_dim,))
        sy = np.broadcast_to(np.asarray(sigma_y, dtype=float), (p.pose_dim,))
        sigma = np.r_[sg, sy]
        if not np.all(np.isfinite(sigma) & (sigma > 0)):
            raise InputError("dynamics standard deviations must be positive and finite")
        self.sigma = sigma
        self.mean_theta = prev1.copy()
        self.mean_theta[self._gy] = 2 * prev1[self._gy] - prev2[self._gy]

    @property
    def mean(self) -> np.ndarray:
        """``(6+D,)`` the constant-velocity prediction of ``[G, y]``."""
        return self.mean_theta[self._gy]

    def logp(self, theta) -> float:
        z = (_as_theta(theta, self.dim)[self._gy] - self.mean) / self.sigma
        return -0.5 * float(z @ z)

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        z = (_as_theta(theta, self.dim)[self._gy] - self.mean) / self.sigma
        grad = np.zeros(self.dim)
        grad[self._gy] = -z / self.sigma
        return -0.5 * float(z @ z), grad

    def logp_batch(self, thetas) -> np.ndarray:
        z = (_as_thetas(thetas, self.dim)[:, self._gy] - self.mean) / self.sigma
        return -0.5 * np.sum(z ** 2, axis=1)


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
                grad += w * g
        return value, grad

    def logp_batch(self, thetas) -> np.ndarray:
        thetas = _as_thetas(thetas, self.dim)
        total = np.zeros(len(thetas))
        for w, c in zip(self._weights, self.components):
            if w:
                total += w * c.logp_batch(thetas)
        return total
