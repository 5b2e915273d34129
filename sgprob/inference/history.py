"""Gaussian propagation of the tracking posterior from frame to frame (assumed-density filtering).

Eq. 9 conditions frame t on the previous frames' *estimates*; an error of the track then enters every
later frame as certain. Here the history is a Gaussian instead: with ``z = [G, y]`` (the dynamics'
state, n values) and the history ``h = (z_{t−1}, z_{t−2}) ~ N(μ_h, P_h)`` given the images so far, the
second-order dynamics ``z_t = A h + w``, ``w ~ N(0, Q)`` (eq. 11; ``A = [(1+κ) I, −κ I]``) give the
prediction ``N(z_t; A μ_h, A P_h Aᵀ + Q)``, which replaces the dynamics term of frame t's posterior
(:class:`~sgprob.densities.GaussianPrediction`). After frame t is sampled, the moments of its draws of
z_t (mean μ_t, covariance P_t) update the history to ``(z_t, z_{t−1})``: the image and the pose prior
depend on z_t (and x_t) only, so given z_t the history keeps its Gaussian conditional, and

    E[h | I_t]      = μ_h + K (μ_t − m),           K = P_h Aᵀ S⁻¹,  m = A μ_h,  S = A P_h Aᵀ + Q
    Cov(h | I_t)    = P_h − K S Kᵀ + K P_t Kᵀ
    Cov(h, z_t|I_t) = K P_t.

With a linear-Gaussian image term and exact moments this is the Kalman filter on the stacked state
(tested); here the only approximation is that the previous posterior is summarised by its mean and
covariance. Frame 1 (one previous frame) uses zero-velocity dynamics, ``A = I``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgprob.errors import InputError

__all__ = ["GaussianHistory"]


@dataclass(frozen=True)
class GaussianHistory:
    """``N(mean, cov)`` over the previous frames' states, newest first: ``(k·n,)`` and ``(k·n, k·n)``.

    n: size of one frame's state z; k = 1 (after frame 0) or 2 (after that).
    """

    mean: np.ndarray
    cov: np.ndarray
    n: int

    @classmethod
    def start(cls, mean, cov) -> GaussianHistory:
        """The history after the first frame: its posterior mean ``(n,)`` and covariance ``(n, n)``."""
        mean = np.asarray(mean, dtype=float)
        cov = np.asarray(cov, dtype=float)
        if mean.ndim != 1 or cov.shape != (mean.size, mean.size):
            raise InputError(f"mean must be (n,) and cov (n, n), got {mean.shape} and {cov.shape}")
        return cls(mean, cov, mean.size)

    @property
    def frames(self) -> int:
        return self.mean.size // self.n

    def transition(self, damping) -> np.ndarray:
        """``A (n, k·n)``: the constant-velocity prediction ``z_{t−1} + κ (z_{t−1} − z_{t−2})``
        (``damping`` κ, scalar or ``(n,)``) with two frames, the previous state with one."""
        eye = np.eye(self.n)
        if self.frames == 1:
            return eye
        kappa = np.broadcast_to(np.asarray(damping, dtype=float), (self.n,))
        return np.hstack([eye + np.diag(kappa), -np.diag(kappa)])

    def predict(self, A, noise_cov) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``(n,)`` and covariance ``(n, n)`` of ``z_t = A h + w``, ``w ~ N(0, noise_cov)``."""
        return A @ self.mean, A @ self.cov @ A.T + noise_cov

    def update(self, A, noise_cov, mean_t, cov_t) -> GaussianHistory:
        """The history ``(z_t, z_{t−1})`` given frame t's posterior moments ``mean_t (n,)``, ``cov_t (n, n)``."""
        m, S = self.predict(A, noise_cov)
        gain = np.linalg.solve(S, A @ self.cov).T                  # P_h Aᵀ S⁻¹ (S and P_h are symmetric)
        mean_h = self.mean + gain @ (mean_t - m)
        cov_h = self.cov - gain @ S @ gain.T + gain @ cov_t @ gain.T
        cross = gain @ cov_t                                       # Cov(h, z_t)
        n = self.n
        mean = np.r_[mean_t, mean_h[:n]]
        cov = np.block([[cov_t, cross[:n].T], [cross[:n], cov_h[:n, :n]]])
        return GaussianHistory(mean, 0.5 * (cov + cov.T), n)
