"""Probabilistic PCA (Tipping & Bishop 1999) behind the same interface as :class:`SGPLVM`.

``x ~ N(0, I_q)``, ``y | x ~ N(f(x), sigma2 W^-2)`` with ``f(x) = mean + (W_pca x) / W``: the
linear-Gaussian model is fitted in closed form to the scale-normalised poses ``W (y - mean)``
(``W_pca = U_q (Lambda_q - sigma2 I)^1/2``, ``sigma2`` = mean of the discarded eigenvalues).
``pose_nll`` is then the negative log of that joint density up to a constant, exactly eq. (5)
with a constant ``sigma2``, so trackers use either prior identically.

Scales: ``scale='none'`` (default) uses ``W = 1`` - classic PPCA on radians, the optimal linear
reconstruction in RMS degrees; ``scale='std'`` uses ``W_d = 1/sqrt(std_d^2 + scale_floor^2)``,
the same per-dimension normalisation and floor as the SGPLVM.
"""

from __future__ import annotations

import warnings

import numpy as np

from sgprob.blas import single_blas_thread
from sgprob.errors import InputError
from sgprob.models.base import LatentPrior, as_generator, check_training_poses
from sgprob.models.sgplvm import DEFAULT_SCALE_FLOOR


class PPCA(LatentPrior):
    """Probabilistic PCA pose prior.

    Fitted attributes: ``X (N,q)`` posterior-mean latents of the training poses, ``Y (N,D)``,
    ``W (D,)`` scales, ``mean (D,)``, ``W_pca (D,q)`` loadings (scaled units), ``sigma2``
    (noise variance, scaled units), ``beta = 1/sigma2``, ``active = arange(N)`` (every training
    pose supports the model), ``dropped (D,) bool`` constant columns.
    """

    kind = "pca"

    def __init__(self):
        self.X = None

    def fit(self, Y, latent_dim: int = 2, active_set=None, rng=None, *, scale: str = "none",
            scale_floor: float = DEFAULT_SCALE_FLOOR, min_std: float = 1e-6):
        """Fit to poses ``Y (N,D)`` (radians). ``active_set`` and ``rng`` are accepted for the
        common interface and ignored (the fit is closed form)."""
        as_generator(rng)
        Y, keep = check_training_poses(Y, latent_dim, min_std)
        if scale not in ("none", "std"):
            raise InputError(f"scale must be 'none' or 'std', got {scale!r}")
        if active_set is not None and active_set > len(Y):
            raise InputError(f"active_set={active_set} exceeds the number of training poses "
                             f"({len(Y)})")
        if not keep.all():
            warnings.warn(f"dropping {int((~keep).sum())} constant pose column(s) "
                          f"{np.nonzero(~keep)[0].tolist()} from the fit", RuntimeWarning,
                          stacklevel=2)
        q = int(latent_dim)
        N, D = Y.shape
        self.mean = Y.mean(0)
        W = np.ones(D)
        if scale == "std":
            W = 1.0 / np.sqrt(Y.std(0) ** 2 + scale_floor ** 2)
        Ys = ((Y - self.mean) * W)[:, keep]
        with single_blas_thread():
            _, S, Vt = np.linalg.svd(Ys, full_matrices=False)
        lam = np.zeros(keep.sum())
        lam[:len(S)] = S ** 2 / N
        sigma2 = max(lam[q:].mean(), 1e-10 * lam[0])
        Wp = np.zeros((D, q))
        Wp[keep] = Vt[:q].T * np.sqrt(np.maximum(lam[:q] - sigma2, 0.0))
        self.W, self.W_pca, self.sigma2 = W, Wp, float(sigma2)
        self.Y, self.dropped = Y, ~keep
        self._precompute()
        self.X = self._posterior_mean(Y)
        return self

    def _precompute(self):
        self.beta = 1.0 / self.sigma2
        self.active = np.arange(len(self.Y))
        Mq = self.W_pca.T @ self.W_pca + self.sigma2 * np.eye(self.W_pca.shape[1])
        self._proj = np.linalg.solve(Mq, self.W_pca.T)  # (q, D): scaled residual -> latent

    def _posterior_mean(self, y2):
        return ((y2 - self.mean) * self.W) @ self._proj.T

    def infer_latent(self, y, n_starts: int = 1, maxiter: int = 0):
        """Closed-form ``argmin_x L(x, y)`` (the posterior mean); ``(D,)`` -> ``(q,)`` or
        ``(B,D)`` -> ``(B,q)``. ``n_starts``/``maxiter`` are accepted for the common interface."""
        self._check_fitted()
        y = np.asarray(y, dtype=float)
        if y.ndim not in (1, 2):
            raise InputError(f"y must have shape (D,) or (B, D), got {y.shape}")
        y2 = self._poses(y, y.shape[:-1])
        x = self._posterior_mean(y2)
        return x.reshape(y.shape[:-1] + (self.latent_dim,))

    def latent_start(self, y) -> np.ndarray:
        """The exact ``argmin_x L(x, y)`` ``(q,)`` of a pose ``(D,)``: closed form, as cheap as any guess."""
        y = np.asarray(y, dtype=float)
        if y.ndim != 1:
            raise InputError(f"y must have shape (D,), got {y.shape}")
        return self.infer_latent(y)

    def _mean_var(self, x):
        mean = self.mean + (x @ self.W_pca.T) / self.W
        return mean, np.full(len(x), self.sigma2)

    def _mean_var_pullback(self, x):
        mean, var = self._mean_var(x)
        return mean, var, lambda v, u: (v / self.W) @ self.W_pca

    def _dmean_dx(self, x):
        dm = np.broadcast_to(self.W_pca / self.W[:, None], (len(x),) + self.W_pca.shape)
        return dm.copy(), np.zeros_like(x)

    def to_arrays(self) -> dict:
        """Plain arrays (keys: kind, X, Y, W, mean, W_pca, sigma2, dropped)."""
        self._check_fitted()
        return {"kind": np.str_(self.kind), "X": self.X, "Y": self.Y, "W": self.W,
                "mean": self.mean, "W_pca": self.W_pca, "sigma2": np.float64(self.sigma2),
                "dropped": self.dropped}

    @classmethod
    def from_arrays(cls, arrays: dict) -> PPCA:
        """Inverse of :meth:`to_arrays`; shapes are validated by ``sgprob.models.io``."""
        m = cls()
        m.X = np.asarray(arrays["X"], float)
        m.Y = np.asarray(arrays["Y"], float)
        m.W = np.asarray(arrays["W"], float)
        m.mean = np.asarray(arrays["mean"], float)
        m.W_pca = np.asarray(arrays["W_pca"], float)
        m.sigma2 = float(arrays["sigma2"])
        m.dropped = np.asarray(arrays["dropped"], bool)
        m._precompute()
        return m
