"""Scaled Gaussian process latent variable model (Urtasun et al. 2005, Grochow et al. 2004).

Model (paper eqs. 1, 2)::

    p(Y | X, theta) = |W|^M / sqrt((2 pi)^(M D) |K|^D) exp(-1/2 sum_d w_d^2 Y_d^T K^-1 Y_d)
    k(x, x') = alpha exp(-gamma/2 |x - x'|^2) + delta(x, x') / beta
    p(alpha, beta, gamma) ∝ (alpha beta gamma)^-1,   x ~ N(0, I)

with ``Y`` the mean-subtracted poses (radians) of the M points the likelihood is evaluated on.
The factor ``|W|^M`` is the paper's (GPmat uses ``|W|``).

Gauge. Eq. (1) and the hyperprior are exactly invariant under
``(W, alpha, beta) -> (c W, c^2 alpha, beta / c^2)``, so alpha is not identifiable; we fix
``alpha = 1`` (no loss of generality: any optimum maps onto it), which makes ``1/W_d`` the
model's signal standard deviation of pose dimension d in radians.

Learning (``schedule='joint'``, default): PCA initialisation; one L-BFGS-B run on
``beta, gamma, W`` and all latents maximising eq. (1) x priors over the training poses; then the
active set of M poses is chosen greedily, highest predictive variance first (§3.2), and
prediction (eqs. 6, 7) uses only it. What keeps this from degenerating (docs/prior.md has the
measurements):

- ``scale_floor`` (default 5 degrees): a floor on each dimension's signal standard deviation,
  ``W_d = (exp(u_d) + scale_floor^2)^-1/2``. Without it channels that barely move (std < 1
  degree) get weights up to ~300 and their mocap jitter dominates both the fit and eq. (5).
- ``noise_floor`` (default 1e-3): ``1/beta >= noise_floor`` (L-BFGS-B bound).
- a small active set (default 18 = the paper's 19 of 35 golf poses): eq. (5) evaluated on a
  sparse active set keeps a finite variance between active poses, so poses from other trials are
  reconstructed on the training manifold instead of being explained by ``sigma2 -> alpha``.

``schedule='ivm'`` is the IVM-style alternative of Lawrence (2004): ``n_outer`` rounds of (i)
greedy active set, (ii) L-BFGS on ``beta, gamma, W`` and the active latents on the active set
only, (iii) inactive latents by minimising eq. (5). ``min_separation`` > 0 leaves near-duplicate
poses out of the joint fit. Both are kept for the ablation; neither helped on golf or walk.
"""

from __future__ import annotations

import warnings

import numba
import numpy as np
from scipy.linalg import cho_solve
from scipy.linalg.lapack import dpotri
from scipy.optimize import minimize

from sgprob.blas import single_blas_thread
from sgprob.errors import InputError
from sgprob.models.base import LatentPrior, as_generator, check_training_poses

#: default floor on a dimension's signal standard deviation (radians) - 5 degrees
DEFAULT_SCALE_FLOOR = np.deg2rad(5.0)
#: default floor on the noise variance 1/beta (relative to alpha = 1)
DEFAULT_NOISE_FLOOR = 1e-3
#: default minimum RMS distance (radians) between poses fitted jointly - off
DEFAULT_SEPARATION = 0.0


def stable_cholesky(K, what="kernel matrix"):
    """Lower Cholesky factor of a symmetric matrix, adding diagonal jitter if needed.

    Jitter grows from 1e-10 to 1e-2 times the mean diagonal; a RuntimeWarning reports the amount
    used. Raises numpy.linalg.LinAlgError if even the largest jitter fails.
    """
    try:
        return np.linalg.cholesky(K)
    except np.linalg.LinAlgError:
        pass
    scale = float(np.mean(np.diag(K)))
    for rel in 10.0 ** np.arange(-10, -1):
        try:
            Lc = np.linalg.cholesky(K + rel * scale * np.eye(len(K)))
        except np.linalg.LinAlgError:
            continue
        warnings.warn(f"{what} not positive definite; added jitter {rel * scale:.3g}",
                      RuntimeWarning, stacklevel=2)
        return Lc
    raise np.linalg.LinAlgError(f"{what} is not positive definite even with jitter")


def rbf(X1, X2, gamma, X2_sq=None):
    """``exp(-gamma/2 |x1 - x2|^2)`` for X1 (n,q), X2 (m,q) -> (n,m); ``X2_sq (m,)`` = ``|x2|^2`` if
    precomputed (prediction reuses that of the active set)."""
    X2_sq = (X2 * X2).sum(1) if X2_sq is None else X2_sq
    d2 = (X1 * X1).sum(1)[:, None] + X2_sq[None] - 2 * X1 @ X2.T
    return np.exp(-0.5 * gamma * np.maximum(d2, 0.0))


def scales_from_u(u, floor):
    """``W = (exp(u) + floor^2)^-1/2`` and ``d ln W / d u``."""
    v = np.exp(u)
    s = v + floor * floor
    return 1.0 / np.sqrt(s), -0.5 * v / s


def neg_log_posterior(log_beta, log_gamma, u, X, Yc, scale_floor, grad=True):
    """Negative log of eq. (1) x hyperprior x latent prior on one point set, and its gradient.

    Parameters: ``log_beta, log_gamma`` scalars; ``u (D,)`` scale parameters (see
    ``scales_from_u``); ``X (M,q)`` latents; ``Yc (M,D)`` mean-subtracted poses (radians).
    Returns ``(value, d/dlog_beta, d/dlog_gamma, d/du (D,), d/dX (M,q))`` (or just the value).
    """
    M, D = Yc.shape
    beta, gamma = np.exp(log_beta), np.exp(log_gamma)
    W, dlnW_du = scales_from_u(u, scale_floor)
    sq = (X * X).sum(1)
    d2 = np.maximum(sq[:, None] + sq[None] - 2 * X @ X.T, 0.0)
    Kf = np.exp(-0.5 * gamma * d2)
    K = Kf + (1.0 / beta) * np.eye(M)
    Lc = stable_cholesky(K)
    # K^-1 from the Cholesky factor (LAPACK potri fills one triangle)
    Kinv, info = dpotri(Lc, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError("kernel matrix inversion failed")
    Kinv = np.tril(Kinv) + np.tril(Kinv, -1).T
    Yw = Yc * W
    A = Kinv @ Yw  # K^-1 Y W
    c = (Yw * A).sum(0)  # w_d^2 Y_d^T K^-1 Y_d
    logdet = 2.0 * np.log(np.diag(Lc)).sum()
    val = (0.5 * D * logdet + 0.5 * c.sum() - M * np.log(W).sum()
           + 0.5 * (X * X).sum() + log_beta + log_gamma)
    if not grad:
        return val
    G = 0.5 * (D * Kinv - A @ A.T)  # dval/dK
    g_lb = -np.trace(G) / beta + 1.0
    GK = G * Kf
    g_lg = -0.5 * gamma * (GK * d2).sum() + 1.0
    g_u = (c - M) * dlnW_du
    g_X = -2.0 * gamma * (GK.sum(1)[:, None] * X - GK @ X) + X
    return val, g_lb, g_lg, g_u, g_X


def distinct_poses(Y, min_separation):
    """Indices of the poses kept when near-duplicates are dropped, in order.

    A pose is kept if its RMS distance (radians, over dimensions) to every pose kept before it
    exceeds ``min_separation``; the first pose is always kept.
    """
    D = Y.shape[1]
    kept = [0]
    for i in range(1, len(Y)):
        d = np.sqrt(((Y[kept] - Y[i]) ** 2).sum(1).min() / D)
        if d > min_separation:
            kept.append(i)
    return np.array(kept)


def greedy_active_set(X, gamma, beta, M, first=None):
    """Indices (M,) chosen greedily by highest predictive variance (pivoted Cholesky of K).

    The first point is ``first`` or, by default, the latent nearest the origin; each further
    point is the one whose predictive variance given the points chosen so far is largest.
    """
    N = len(X)
    var = np.full(N, 1.0 + 1.0 / beta)
    V = np.zeros((M, N))
    chosen = []
    j = int(np.argmin((X * X).sum(1))) if first is None else int(first)
    for i in range(M):
        chosen.append(j)
        kj = rbf(X[j:j + 1], X, gamma)[0]
        kj[j] += 1.0 / beta
        V[i] = (kj - V[:i, j] @ V[:i]) / np.sqrt(var[j])
        var = var - V[i] ** 2
        var[chosen] = -np.inf
        j = int(np.argmax(var))
    return np.array(chosen)


def default_active_size(N: int) -> int:
    """Default number of active points, ``min(N, 18)`` (the paper keeps 19 of 35 golf and 24 of
    139 walk poses; 18 generalised best across golf and walk, see docs/prior.md)."""
    return int(min(N, 18))


class SGPLVM(LatentPrior):
    """Scaled GPLVM pose prior; see the module docstring for the model and learning schedule.

    Fitted attributes: ``X (N,q)`` training latents, ``Y (N,D)`` training poses, ``active (M,)``
    indices of the active set, ``alpha`` (= 1, see gauge), ``beta``, ``gamma``, ``W (D,)``,
    ``mean (D,)``, ``dropped (D,) bool`` (constant columns: predicted by their mean, weight
    ``1/scale_floor``), ``objective`` (final value of the optimised negative log posterior),
    ``info`` (dict of fit options and diagnostics).
    """

    kind = "sgplvm"

    def __init__(self):
        self.X = None

    # -- learning ------------------------------------------------------------------------
    def fit(self, Y, latent_dim: int = 2, active_set: int | None = None, rng=None, *,
            schedule: str = "joint", scale_floor: float = DEFAULT_SCALE_FLOOR,
            noise_floor: float = DEFAULT_NOISE_FLOOR,
            min_separation: float = DEFAULT_SEPARATION, n_outer: int = 4, maxiter: int = 100,
            min_std: float = 1e-6):
        """Learn the prior from poses ``Y (N,D)`` (radians).

        ``active_set``: number of active points M (default ``default_active_size(N)``).
        ``schedule``: 'joint' (default) or 'ivm' (see module docstring). ``scale_floor``
        (radians) and ``noise_floor`` as described there (0 disables). ``n_outer``: IVM
        iterations. ``maxiter``: L-BFGS iterations per parameter fit (held-out errors at
        100, 150, 200 and 3000 iterations agree within 0.4 degrees, docs/prior.md). ``rng`` is
        accepted for the common interface; the fit is deterministic (PCA initialisation, greedy
        selection).
        Columns with standard deviation <= ``min_std`` are dropped from the fit with a warning.
        ``min_separation`` (radians, 'joint' schedule): poses closer than this RMS distance to an
        earlier pose are left out of the joint fit and get their latents from eq. (5) afterwards.
        """
        # Small dense problems: multi-threaded BLAS only adds contention (the golf fit measured
        # 13x slower on 2 busy cores), so the whole fit runs single-threaded.
        with single_blas_thread():
            return self._fit(Y, latent_dim, active_set, rng, schedule, scale_floor, noise_floor,
                             min_separation, n_outer, maxiter, min_std)

    def _fit(self, Y, latent_dim, active_set, rng, schedule, scale_floor, noise_floor,
             min_separation, n_outer, maxiter, min_std):
        as_generator(rng)
        Y, keep = check_training_poses(Y, latent_dim, min_std)
        N = Y.shape[0]
        if schedule not in ("joint", "ivm"):
            raise InputError(f"schedule must be 'joint' or 'ivm', got {schedule!r}")
        M = default_active_size(N) if active_set is None else active_set
        if not isinstance(M, (int, np.integer)) or M < 2:
            raise InputError(f"active_set must be an integer >= 2, got {active_set!r}")
        if M > N:
            raise InputError(f"active_set={M} exceeds the number of training poses ({N})")
        if scale_floor < 0 or noise_floor < 0:
            raise InputError("scale_floor and noise_floor must be >= 0")
        if n_outer < 1 or maxiter < 1:
            raise InputError("n_outer and maxiter must be >= 1")
        if not keep.all():
            warnings.warn(f"dropping {int((~keep).sum())} constant pose column(s) "
                          f"{np.nonzero(~keep)[0].tolist()} from the fit", RuntimeWarning,
                          stacklevel=3)
        q = int(latent_dim)
        self.mean = Y.mean(0)
        Yc = (Y - self.mean)[:, keep]
        std = Yc.std(0)

        # PCA initialisation on the scale-normalised poses; latents scaled so the leading
        # component has unit variance (matching the N(0, I) prior without distorting shape).
        Ys = Yc / std
        U, S, _ = np.linalg.svd(Ys, full_matrices=False)
        X = U[:, :q] * S[:q]
        X /= X[:, 0].std()
        u = np.log(np.maximum(std ** 2 - scale_floor ** 2, 1e-4 * std ** 2))
        log_beta, log_gamma = np.log(100.0), 0.0
        lb_max = np.inf if noise_floor == 0 else -np.log(noise_floor)

        def fit_params(idx, lb, lg, u, X):
            Xa, Ya = X[idx], Yc[idx]
            m = len(idx)
            n_u = len(u)

            def fun(p):
                v, g_lb, g_lg, g_u, g_X = neg_log_posterior(
                    p[0], p[1], p[2:2 + n_u], p[2 + n_u:].reshape(m, q), Ya, scale_floor)
                return v / m, np.concatenate([[g_lb, g_lg], g_u, g_X.ravel()]) / m

            p0 = np.concatenate([[lb, lg], u, Xa.ravel()])
            bounds = ([(None, lb_max), (np.log(1e-3), np.log(1e4))]
                      + [(None, None)] * (n_u + m * q))
            res = minimize(fun, p0, jac=True, method="L-BFGS-B", bounds=bounds,
                           options={"maxiter": maxiter})
            p = res.x
            X = X.copy()
            X[idx] = p[2 + n_u:].reshape(m, q)
            return p[0], p[1], p[2:2 + n_u], X, res.fun * m

        n_lbfgs = 0
        if schedule == "joint":
            fitted = distinct_poses(Y, min_separation)
            log_beta, log_gamma, u, X, obj = fit_params(fitted, log_beta, log_gamma, u, X)
            n_lbfgs += 1
            M = min(M, len(fitted))
            active = fitted[greedy_active_set(X[fitted], np.exp(log_gamma), np.exp(log_beta), M)]
            self._set_state(X, Y, Yc, keep, active, log_beta, log_gamma, u, scale_floor)
            rest = np.setdiff1d(np.arange(N), fitted)
            if len(rest):
                # near-duplicates start at the latent of the closest fitted pose
                d2 = (((Y[rest, None, :] - Y[None, fitted, :]) * self.W) ** 2).sum(-1)
                X = X.copy()
                X[rest] = self._minimise_latents(X[fitted[d2.argmin(1)]], Y[rest], maxiter)
        else:
            for _ in range(n_outer):
                active = greedy_active_set(X, np.exp(log_gamma), np.exp(log_beta), M)
                log_beta, log_gamma, u, X, obj = fit_params(active, log_beta, log_gamma, u, X)
                n_lbfgs += 1
                self._set_state(X, Y, Yc, keep, active, log_beta, log_gamma, u, scale_floor)
                inactive = np.setdiff1d(np.arange(N), active)
                if len(inactive):
                    X = X.copy()
                    X[inactive] = self._minimise_latents(X[inactive], Y[inactive], maxiter)
        self._set_state(X, Y, Yc, keep, active, log_beta, log_gamma, u, scale_floor)
        self.objective = float(obj)
        self.info = {"schedule": schedule, "active_size": int(M), "scale_floor": float(scale_floor),
                     "noise_floor": float(noise_floor), "n_outer": int(n_outer), "n_lbfgs": n_lbfgs}
        return self

    def _set_state(self, X, Y, Yc, keep, active, log_beta, log_gamma, u, scale_floor):
        """Store parameters and precompute K_A^-1 and K_A^-1 (Y_A - mean) for prediction."""
        D = Y.shape[1]
        W_fit, _ = scales_from_u(u, scale_floor)
        W = np.empty(D)
        W[keep] = W_fit
        W[~keep] = 1.0 / scale_floor if scale_floor > 0 else W_fit.max()
        self.X, self.Y = np.asarray(X, float), Y
        self.active = np.asarray(active, dtype=np.int64)
        self.alpha, self.beta, self.gamma = 1.0, float(np.exp(log_beta)), float(np.exp(log_gamma))
        self.W, self.dropped = W, ~keep
        self._precompute()

    def _precompute(self):
        XA = self.X[self.active]
        K = self.alpha * rbf(XA, XA, self.gamma) + np.eye(len(XA)) / self.beta
        Lc = stable_cholesky(K, "active-set kernel matrix")
        self._XA = XA
        self._XA_sq = (XA * XA).sum(1)
        self._Kinv = cho_solve((Lc, True), np.eye(len(XA)))
        self._Kinv = np.ascontiguousarray(0.5 * (self._Kinv + self._Kinv.T))
        self._KinvY = np.ascontiguousarray(self._Kinv @ (self.Y[self.active] - self.mean))
        self._kxx = self.alpha + 1.0 / self.beta

    # -- prediction (eqs. 6, 7) ---------------------------------------------------------
    def _kvec(self, x):
        return self.alpha * rbf(x, self._XA, self.gamma, self._XA_sq)  # (B, M)

    def _mean_var(self, x):
        return self._compiled(x, want_grad=False)[:2]

    def _mean_var_grad(self, x):
        mean, var, dmean, dvar = self._compiled(x, want_grad=True)
        return mean, var, dmean.transpose(0, 2, 1), dvar

    def _compiled(self, x, want_grad: bool):
        # The prediction of a point or of 16 walkers (the MAP search, the Hamiltonian move) costs more in
        # numpy's ~15 array operations than in arithmetic: compiled, it is one call (predict_grad 2.2-2.9x faster at
        # B = 1-1000, benchmarks/bench_prior.py).
        return _predict(np.ascontiguousarray(x), self._XA, self._Kinv, self._KinvY, self.mean, self.alpha,
                        self.gamma, self._kxx, want_grad)

    def _mean_var_pullback(self, x):
        k = self._kvec(x)
        mean = self.mean + k @ self._KinvY
        kK = k @ self._Kinv  # (B, M)
        var = np.maximum(self._kxx - (kK * k).sum(1), 1e-12 * self._kxx)
        g = self.gamma

        def pullback(v, u):
            # d k_m / dx = -gamma (x - x_m) k_m; combine both uses of dk/dx into one weight.
            c = (v @ self._KinvY.T - 2.0 * u[:, None] * kK) * k
            return -g * (c.sum(1)[:, None] * x - c @ self._XA)

        return mean, var, pullback

    def _dmean_dx(self, x):
        return self._mean_var_grad(x)[2:]

    # -- serialisation -------------------------------------------------------------------
    def to_arrays(self) -> dict:
        """Plain arrays describing the fitted model (keys: kind, X, Y, active, alpha, beta,
        gamma, W, mean, dropped)."""
        self._check_fitted()
        return {"kind": np.str_(self.kind), "X": self.X, "Y": self.Y, "active": self.active,
                "alpha": np.float64(self.alpha), "beta": np.float64(self.beta),
                "gamma": np.float64(self.gamma), "W": self.W, "mean": self.mean,
                "dropped": self.dropped}

    @classmethod
    def from_arrays(cls, arrays: dict) -> SGPLVM:
        """Inverse of :meth:`to_arrays`; shapes are validated by ``sgprob.models.io``."""
        m = cls()
        m.X = np.asarray(arrays["X"], float)
        m.Y = np.asarray(arrays["Y"], float)
        m.active = np.asarray(arrays["active"], np.int64)
        m.alpha, m.beta, m.gamma = (float(arrays[k]) for k in ("alpha", "beta", "gamma"))
        m.W = np.asarray(arrays["W"], float)
        m.mean = np.asarray(arrays["mean"], float)
        m.dropped = np.asarray(arrays["dropped"], bool)
        m._precompute()
        return m


@numba.njit(cache=True)
def _predict(x, XA, Kinv, KinvY, mean0, alpha, gamma, kxx, want_grad):
    """Predictive mean ``(B, D)`` and variance ``(B,)`` (floored at 1e-12 kxx) at latents ``x (B, q)``, and with
    ``want_grad`` their derivatives ``dmean (B, q, D)``, ``dvar (B, q)`` (else empty): ``k_m = α exp(−γ/2 |x −
    x_m|²)``, ``mean = mean0 + k K⁻¹Y``, ``var = kxx − k K⁻¹ kᵀ``, ``dk_m/dx = −γ (x − x_m) k_m``."""
    B, q = x.shape
    M, D = KinvY.shape
    n_grad = B * q if want_grad else 0
    k = np.empty((B, M))
    dk = np.empty((n_grad, M))                  # row b q + a: d k / d x_a of point b
    for b in range(B):
        for m in range(M):
            d2 = 0.0
            for a in range(q):
                diff = x[b, a] - XA[m, a]
                d2 += diff * diff
            k[b, m] = alpha * np.exp(-0.5 * gamma * d2)
            if want_grad:
                for a in range(q):
                    dk[b * q + a, m] = -gamma * (x[b, a] - XA[m, a]) * k[b, m]
    mean = mean0 + k @ KinvY
    kK = k @ Kinv
    var = np.empty(B)
    for b in range(B):
        v = kxx
        for m in range(M):
            v -= kK[b, m] * k[b, m]
        var[b] = max(v, 1e-12 * kxx)
    dmean = (dk @ KinvY).reshape(n_grad // q, q, D)
    dvar = np.empty((n_grad // q, q))
    for b in range(n_grad // q):
        for a in range(q):
            g = 0.0
            for m in range(M):
                g += kK[b, m] * dk[b * q + a, m]
            dvar[b, a] = -2.0 * g
    return mean, var, dmean, dvar
