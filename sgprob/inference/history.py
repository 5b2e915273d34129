"""Gaussian propagation of the tracking posterior from frame to frame (assumed-density filtering).

Eq. 9 conditions frame t on the previous frames' *estimates*; an error of the track then enters every
later frame as certain. Here the history is a Gaussian instead: with ``z = [G, y]`` (the dynamics'
state, n values) and the history ``h = (z_{t−1}, z_{t−2}) ~ N(μ_h, P_h)`` given the images so far, the
second-order dynamics ``z_t = A h + b + w``, ``w ~ N(0, Q)`` (eq. 11; ``A = [(1+κ) I, −κ I]``, b the
damped velocity's drift, :class:`~sgprob.densities.RootDrift`) give the prediction ``N(z_t; A μ_h + b, A P_h Aᵀ + Q)``, which replaces the dynamics term of frame t's posterior
(:class:`~sgprob.densities.GaussianPrediction`). After frame t is sampled, the moments of its draws of
z_t (mean μ_t, covariance P_t) update the history to ``(z_t, z_{t−1})``: the image and the pose prior
depend on z_t (and x_t) only, so given z_t the history keeps its Gaussian conditional, and

    E[h | I_t]      = μ_h + K (μ_t − m),           K = P_h Aᵀ S⁻¹,  m = A μ_h + b,  S = A P_h Aᵀ + Q
    Cov(h | I_t)    = P_h − K S Kᵀ + K P_t Kᵀ
    Cov(h, z_t|I_t) = K P_t.

With a linear-Gaussian image term and exact moments this is the Kalman filter on the stacked state
(tested); here the only approximation is that the previous posterior is summarised by its mean and
covariance. Frame 1 (one previous frame) uses zero-velocity dynamics, ``A = I``.

A history may keep more frames than the dynamics need (``window`` > 2): the same update then carries the
Gaussian over ``(z_t, …, z_{t−window+1})`` given the images so far, whose blocks are the fixed-lag smoothed
moments of the earlier frames (:meth:`GaussianHistory.marginal`; tested against the exact Gaussian posterior).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgprob.errors import InputError

__all__ = ["GaussianHistory", "gaussian_transport"]


@dataclass(frozen=True)
class GaussianHistory:
    """``N(mean, cov)`` over the previous frames' states, newest first: ``(k·n,)`` and ``(k·n, k·n)``.

    n: size of one frame's state z; k: frames kept, 1 after frame 0, then growing to ``window`` (>= 2, the
    two frames the second-order dynamics need, more for fixed-lag smoothing).
    """

    mean: np.ndarray
    cov: np.ndarray
    n: int
    window: int = 2

    @classmethod
    def start(cls, mean, cov, window: int = 2) -> GaussianHistory:
        """The history after the first frame: its posterior mean ``(n,)`` and covariance ``(n, n)``."""
        mean = np.asarray(mean, dtype=float)
        cov = np.asarray(cov, dtype=float)
        if mean.ndim != 1 or cov.shape != (mean.size, mean.size):
            raise InputError(f"mean must be (n,) and cov (n, n), got {mean.shape} and {cov.shape}")
        if int(window) < 2:
            raise InputError(f"window must be >= 2 (the frames the dynamics need), got {window}")
        return cls(mean, cov, mean.size, int(window))

    @property
    def frames(self) -> int:
        return self.mean.size // self.n

    def marginal(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``(n,)`` and covariance ``(n, n)`` of ``z_{t−k}`` (k = 0: the newest frame) given the images so far."""
        if not 0 <= int(k) < self.frames:
            raise InputError(f"the history holds {self.frames} frames; no frame {k} back")
        sl = slice(int(k) * self.n, (int(k) + 1) * self.n)
        return self.mean[sl], self.cov[sl, sl]

    def transition(self, damping) -> np.ndarray:
        """``A (n, k·n)``: the constant-velocity prediction ``z_{t−1} + κ (z_{t−1} − z_{t−2})``
        (``damping`` κ, scalar or ``(n,)``) with two or more frames, the previous state with one."""
        eye = np.eye(self.n)
        if self.frames == 1:
            return eye
        kappa = np.broadcast_to(np.asarray(damping, dtype=float), (self.n,))
        older = np.zeros((self.n, (self.frames - 2) * self.n))
        return np.hstack([eye + np.diag(kappa), -np.diag(kappa), older])

    def predict(self, A, noise_cov, offset=0.0) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``(n,)`` and covariance ``(n, n)`` of ``z_t = A h + offset + w``, ``w ~ N(0, noise_cov)``."""
        return A @ self.mean + offset, A @ self.cov @ A.T + noise_cov

    def update(self, A, noise_cov, mean_t, cov_t, offset=0.0) -> GaussianHistory:
        """The history ``(z_t, z_{t−1}, …)`` (at most ``window`` frames) given frame t's posterior moments
        ``mean_t (n,)``, ``cov_t (n, n)``; ``A``, ``noise_cov``, ``offset``: the prediction's, as in :meth:`predict`."""
        m, S = self.predict(A, noise_cov, offset)
        gain = np.linalg.solve(S, A @ self.cov).T                  # P_h Aᵀ S⁻¹ (S and P_h are symmetric)
        mean_h = self.mean + gain @ (mean_t - m)
        cov_h = self.cov - gain @ S @ gain.T + gain @ cov_t @ gain.T
        cross = gain @ cov_t                                       # Cov(h, z_t)
        kept = min(self.frames, self.window - 1) * self.n
        mean = np.r_[mean_t, mean_h[:kept]]
        cov = np.block([[cov_t, cross[:kept].T], [cross[:kept], cov_h[:kept, :kept]]])
        return GaussianHistory(mean, 0.5 * (cov + cov.T), self.n, self.window)


def gaussian_transport(mean_from, cov_from, mean_to, cov_to) -> tuple[np.ndarray, np.ndarray]:
    """The affine map ``z -> mean_to + M (z − mean_from)`` that takes ``N(mean_from, cov_from)`` to
    ``N(mean_to, cov_to)`` with the least mean squared displacement: ``M = C^{-1/2} (C^{1/2} S C^{1/2})^{1/2}
    C^{-1/2}`` (C = cov_from, S = cov_to; symmetric positive definite). Returns ``(M, offset)``, the map being
    ``z @ M.T + offset``. Eigenvalues of C below 1e-12 of its largest are floored.
    """
    def sqrt_and_inverse(P):
        lam, vec = np.linalg.eigh(0.5 * (P + P.T))
        lam = np.maximum(lam, 1e-12 * max(lam.max(), 1e-300))
        return (vec * np.sqrt(lam)) @ vec.T, (vec / np.sqrt(lam)) @ vec.T

    root, inv_root = sqrt_and_inverse(np.asarray(cov_from, dtype=float))
    middle, _ = sqrt_and_inverse(root @ np.asarray(cov_to, dtype=float) @ root)
    M = inv_root @ middle @ inv_root
    return M, np.asarray(mean_to, dtype=float) - M @ np.asarray(mean_from, dtype=float)
