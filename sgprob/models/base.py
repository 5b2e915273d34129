"""Common interface of the latent-variable pose priors (:class:`SGPLVM`, :class:`PPCA`).

A prior maps a latent position ``x`` (q,) to a Gaussian over poses ``y`` (D,) (radians):
``y | x ~ N(f(x), sigma2(x) W^-2)`` with a standard-normal latent prior ``x ~ N(0, I)``. Its
negative log density (up to a constant) is paper eq. (5)::

    L(x, y) = |W (y - f(x))|^2 / (2 sigma2(x)) + D/2 ln sigma2(x) + |x|^2 / 2

Subclasses provide the predictive mean/variance and their pull-back; everything else
(validation, batching, the loss and its gradient, latent inference, sampling) lives here so that
both priors behave identically for the trackers.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from sgprob.blas import single_blas_thread
from sgprob.errors import InputError


def as_generator(rng) -> np.random.Generator:
    """``numpy.random.default_rng`` that also accepts an existing Generator."""
    return np.random.default_rng(rng)


def check_training_poses(Y, latent_dim: int, min_std: float):
    """Validate training poses; return (Y float (N,D), keep (D,) bool of non-constant columns).

    Raises InputError for non-2D input, non-finite values, fewer than 2 poses, or ``q`` not
    smaller than the number of non-constant columns.
    """
    try:
        Y = np.asarray(Y, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"training poses must be a numeric (N, D) array: {exc}") from None
    if Y.ndim != 2:
        raise InputError(f"training poses must have shape (N, D), got {Y.shape}")
    N, D = Y.shape
    if N < 2:
        raise InputError(f"need at least 2 training poses, got {N}")
    bad = ~np.isfinite(Y)
    if bad.any():
        rows = np.unique(np.nonzero(bad)[0])
        raise InputError(
            f"training poses contain NaN/inf in {len(rows)} pose(s), first at row {rows[0]}"
        )
    if not isinstance(latent_dim, (int, np.integer)) or latent_dim < 1:
        raise InputError(f"latent_dim must be a positive integer, got {latent_dim!r}")
    keep = Y.std(axis=0) > min_std
    if latent_dim >= keep.sum():
        raise InputError(
            f"latent_dim={latent_dim} must be smaller than the number of non-constant pose "
            f"dimensions ({int(keep.sum())} of {D})"
        )
    return Y, keep


class LatentPrior:
    """Base class; see the module docstring. Attributes set by ``fit``/``from_arrays``:

    ``X (N,q)`` latent positions of the training poses, ``W (D,)`` per-dimension scales,
    ``mean (D,)`` pose mean (radians), ``Y (N,D)`` training poses, ``dropped (D,) bool``
    columns that were constant in training (predicted by their mean).
    """

    kind = "base"

    # -- subclass hooks ---------------------------------------------------------------
    def _mean_var(self, x):
        """x (B,q) -> mean (B,D), var (B,)."""
        raise NotImplementedError

    def _mean_var_pullback(self, x):
        """x (B,q) -> (mean (B,D), var (B,), pullback); ``pullback(v (B,D), u (B,))`` returns
        ``v . dmean/dx + u * dvar/dx`` (B,q)."""
        raise NotImplementedError

    def _dmean_dx(self, x):
        """x (B,q) -> (dmean/dx (B,D,q), dvar/dx (B,q))."""
        raise NotImplementedError

    def _mean_var_grad(self, x):
        """x (B,q) -> ``_mean_var(x) + _dmean_dx(x)``; a subclass may share work between them."""
        return self._mean_var(x) + self._dmean_dx(x)

    # -- shape handling ------------------------------------------------------------------
    @property
    def latent_dim(self) -> int:
        return self.X.shape[1]

    @property
    def pose_dim(self) -> int:
        return self.W.shape[0]

    def _check_fitted(self):
        if getattr(self, "X", None) is None:
            raise InputError(f"{type(self).__name__} is not fitted; call fit() or from_arrays()")

    def _latents(self, x, name="x"):
        self._check_fitted()
        x = np.asarray(x, dtype=float)
        q = self.latent_dim
        if x.ndim == 0 or x.shape[-1] != q:
            raise InputError(f"{name} must have shape (..., {q}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise InputError(f"{name} contains NaN/inf")
        return x.reshape(-1, q), x.shape[:-1]

    def _poses(self, y, batch_shape, name="y"):
        y = np.asarray(y, dtype=float)
        D = self.pose_dim
        if y.ndim == 0 or y.shape[-1] != D:
            raise InputError(f"{name} must have shape (..., {D}), got {y.shape}")
        try:
            y = np.broadcast_to(y, batch_shape + (D,))
        except ValueError:
            raise InputError(
                f"{name} of shape {y.shape} does not match latent batch shape {batch_shape}"
            ) from None
        if not np.all(np.isfinite(y)):
            raise InputError(f"{name} contains NaN/inf")
        return y.reshape(-1, D)

    # -- public API ------------------------------------------------------------------------
    def predict(self, x):
        """Predictive pose mean ``f(x)`` (..., D) radians and variance ``sigma2(x)`` (...,)
        (paper eqs. 6, 7; the per-dimension variance is ``sigma2 / W**2``)."""
        x2, bs = self._latents(x)
        m, v = self._mean_var(x2)
        return m.reshape(bs + (self.pose_dim,)), v.reshape(bs)

    def predict_grad(self, x):
        """Return ``(mean (...,D), var (...,), dmean/dx (...,D,q), dvar/dx (...,q))``."""
        x2, bs = self._latents(x)
        m, v, dm, dv = self._mean_var_grad(x2)
        D, q = self.pose_dim, self.latent_dim
        return m.reshape(bs + (D,)), v.reshape(bs), dm.reshape(bs + (D, q)), dv.reshape(bs + (q,))

    def pose_nll(self, x, y):
        """Paper eq. (5): ``L (...,)`` for latents ``x (...,q)`` and poses ``y (...,D)``."""
        x2, bs = self._latents(x)
        y2 = self._poses(y, bs)
        m, v = self._mean_var(x2)
        r = (y2 - m) * self.W
        L = (r * r).sum(1) / (2 * v) + 0.5 * self.pose_dim * np.log(v) + 0.5 * (x2 * x2).sum(1)
        return L.reshape(bs)

    def pose_nll_grad(self, x, y):
        """Return ``(L (...,), dL/dx (...,q), dL/dy (...,D))``; vectorised over the batch."""
        x2, bs = self._latents(x)
        y2 = self._poses(y, bs)
        L, gx, gy = self._nll_grad(x2, y2)
        return L.reshape(bs), gx.reshape(bs + (self.latent_dim,)), gy.reshape(bs + (self.pose_dim,))

    def _nll_grad(self, x2, y2):
        m, v, pullback = self._mean_var_pullback(x2)
        W2 = self.W * self.W
        d = y2 - m
        wd = d * W2
        e = (d * wd).sum(1)
        D = self.pose_dim
        L = e / (2 * v) + 0.5 * D * np.log(v) + 0.5 * (x2 * x2).sum(1)
        gy = wd / v[:, None]
        gx = pullback(-gy, -e / (2 * v * v) + 0.5 * D / v) + x2
        return L, gx, gy

    def infer_latent(self, y, n_starts: int = 3, maxiter: int = 200):
        """``argmin_x L(x, y)`` for one pose ``(D,)`` -> ``(q,)`` or a batch ``(B,D)`` -> ``(B,q)``.

        Starts: the latents of the ``n_starts`` training poses nearest to ``y`` in W-weighted pose
        space. All starts of all poses are optimised jointly by one L-BFGS run (the objective is a
        sum of independent terms), then the best start per pose is kept.
        """
        self._check_fitted()
        y = np.asarray(y, dtype=float)
        if y.ndim not in (1, 2):
            raise InputError(f"y must have shape (D,) or (B, D), got {y.shape}")
        single = y.ndim == 1
        y2 = self._poses(y[None] if single else y, (1,) if single else y.shape[:1])
        B, q = y2.shape[0], self.latent_dim
        S = int(max(1, min(n_starts, self.X.shape[0])))
        x0 = self.X[self._nearest_training_poses(y2, S)].reshape(-1, q)
        yy = np.repeat(y2, S, axis=0)
        x_opt = self._minimise_latents(x0, yy, maxiter)
        L = self._nll_grad(x_opt, yy)[0].reshape(B, S)
        best = np.argmin(L, axis=1)
        out = x_opt.reshape(B, S, q)[np.arange(B), best]
        return out[0] if single else out

    def _nearest_training_poses(self, y2, n: int) -> np.ndarray:
        """``(B, n)`` indices of the training poses nearest to each of ``y2 (B, D)`` in W-weighted pose space."""
        d2 = (((y2[:, None, :] - self.Y[None]) * self.W) ** 2).sum(-1)
        return np.argsort(d2, axis=1)[:, :n]

    def latent_start(self, y) -> np.ndarray:
        """A cheap latent ``(q,)`` for the pose ``y (D,)``, to start a joint search of x and y from: here the
        latent of the training pose nearest to ``y`` in W-weighted pose space (the start of :meth:`infer_latent`
        with ``n_starts=1``, without its optimisation); a model whose ``argmin_x L(x, y)`` has a closed form
        returns that."""
        self._check_fitted()
        y = np.asarray(y, dtype=float)
        if y.ndim != 1:
            raise InputError(f"y must have shape (D,), got {y.shape}")
        return self.X[self._nearest_training_poses(self._poses(y[None], (1,)), 1)[0, 0]].copy()

    def _minimise_latents(self, x0, y2, maxiter):
        """Minimise sum_b L(x_b, y_b) over x (B,q) from x0."""
        shape = x0.shape

        def fun(flat):
            L, gx, _ = self._nll_grad(flat.reshape(shape), y2)
            return L.sum(), gx.ravel()

        with single_blas_thread():
            res = minimize(fun, x0.ravel(), jac=True, method="L-BFGS-B",
                           options={"maxiter": maxiter, "gtol": 1e-6 * len(x0)})
        return res.x.reshape(shape)

    def sample_latent(self, n: int, rng=None):
        """Draw ``n`` latent positions (n, q) from the model's latent density.

        The density used is a kernel estimate over the training latents: pick a training latent
        uniformly and add isotropic Gaussian noise with standard deviation ``h`` = half the median
        nearest-neighbour distance between training latents. (The ``exp(-L)`` marginal over ``y``
        of eq. (5) is exactly the ``N(0, I)`` prior - the ``D/2 ln sigma2`` term cancels the
        normaliser - and so carries no information about where the training poses lie.)
        """
        self._check_fitted()
        if not isinstance(n, (int, np.integer)) or n < 0:
            raise InputError(f"n must be a non-negative integer, got {n!r}")
        rng = as_generator(rng)
        idx = rng.integers(0, self.X.shape[0], size=n)
        return self.X[idx] + self.latent_bandwidth() * rng.standard_normal((n, self.latent_dim))

    def latent_bandwidth(self) -> float:
        """Half the median nearest-neighbour distance between training latents."""
        d2 = ((self.X[:, None, :] - self.X[None]) ** 2).sum(-1)
        np.fill_diagonal(d2, np.inf)
        return 0.5 * float(np.sqrt(np.median(d2.min(axis=1))))

    def sample_pose(self, x, rng=None):
        """Draw ``y ~ N(f(x), sigma2(x) W^-2)`` for ``x (...,q)`` -> ``(...,D)``."""
        rng = as_generator(rng)
        m, v = self.predict(x)
        eps = rng.standard_normal(m.shape)
        return m + np.sqrt(v)[..., None] * eps / self.W
