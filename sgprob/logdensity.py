"""The log-density protocol: the only thing the inference backends know about a model.

A target distribution over a flat parameter vector θ of length ``dim`` is any object with

- ``dim: int``
- ``logp(theta (n,)) -> float``: the log density up to an additive constant (``-inf`` outside the support),
- ``logp_and_grad(theta (n,)) -> (float, grad (n,))``: the same value and its gradient dlogp/dθ,
- ``logp_batch(thetas (B, n)) -> (B,)``: the log density of many points at once, vectorised,
- optionally ``logp_and_grad_batch(thetas (B, n)) -> ((B,), (B, n))``: values and gradients of many points
  (:func:`logp_and_grad_batch` falls back to one ``logp_and_grad`` call per point without it).

MAP optimisers use ``logp_and_grad``, the ensemble MCMC and the particle filter use ``logp_batch``, the MCMC's
Hamiltonian move ``logp_and_grad_batch``. Nothing else is assumed (BlackJAX style): the pose prior, the
reprojection likelihood and the dynamics are combined into such an object by :mod:`sgprob.densities`, and any
other model can be plugged in the same way.

This module also holds the pieces shared by models, backends and tests:

- :class:`ParameterLayout` names the blocks of θ (e.g. ``[('G', 6), ('y', D), ('x', q)]``),
- :class:`GaussianLogDensity` is a reference target with a known answer,
- :class:`Reparametrized` samples in better-conditioned coordinates ``u`` with ``θ = T(u)``,
- :func:`check_gradient` and :func:`check_batch_consistency` verify an implementation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np
from scipy import linalg

from sgprob.errors import InputError

__all__ = [
    "GaussianLogDensity",
    "LogDensity",
    "ParameterLayout",
    "Reparametrized",
    "as_theta",
    "as_thetas",
    "check_batch_consistency",
    "check_gradient",
    "check_gradient_batch",
    "logp_and_grad_batch",
]

_LOG_2PI = float(np.log(2.0 * np.pi))


@runtime_checkable
class LogDensity(Protocol):
    """A (possibly unnormalised) log density over θ ∈ R^dim. See the module docstring."""

    dim: int

    def logp(self, theta: np.ndarray) -> float: ...

    def logp_and_grad(self, theta: np.ndarray) -> tuple[float, np.ndarray]: ...

    def logp_batch(self, thetas: np.ndarray) -> np.ndarray: ...


def logp_and_grad_batch(density: LogDensity, thetas) -> tuple[np.ndarray, np.ndarray]:
    """Values ``(B,)`` and gradients ``(B, n)`` of ``density`` at ``thetas (B, n)``: its own vectorised
    ``logp_and_grad_batch`` if it has one, else ``logp_and_grad`` point by point."""
    x = as_thetas(thetas, int(density.dim))
    batched = getattr(density, "logp_and_grad_batch", None)
    if batched is not None:
        value, grad = batched(x)
        return np.asarray(value, dtype=float), np.asarray(grad, dtype=float)
    value = np.empty(len(x))
    grad = np.empty(x.shape)
    for i, row in enumerate(x):
        value[i], grad[i] = density.logp_and_grad(row)
    return value, grad


def as_theta(theta, dim: int, name: str = "theta") -> np.ndarray:
    """Validate one parameter vector: return it as a float array of shape ``(dim,)`` or raise InputError."""
    arr = np.asarray(theta, dtype=float)
    if arr.shape != (dim,):
        raise InputError(f"{name} must have shape ({dim},), got {arr.shape}")
    return arr


def as_thetas(thetas, dim: int, name: str = "thetas") -> np.ndarray:
    """Validate a batch of parameter vectors: return a float array ``(B, dim)`` or raise InputError."""
    arr = np.asarray(thetas, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise InputError(f"{name} must have shape (B, {dim}), got {arr.shape}")
    return arr


class ParameterLayout:
    """Ordered, named blocks of a flat parameter vector.

    ``ParameterLayout([('G', 6), ('y', 20), ('x', 2)])`` describes θ = [G, y, x] of length 28.
    ``pack`` and ``unpack`` work on single vectors ``(n,)`` and on batches ``(..., n)`` alike; ``unpack``
    returns views into the input, so writing to a block writes to θ.
    """

    def __init__(self, blocks: Sequence[tuple[str, int]]):
        names: list[str] = []
        sizes: list[int] = []
        for item in blocks:
            try:
                name, size = item
            except (TypeError, ValueError):
                raise InputError(f"a layout block must be a (name, size) pair, got {item!r}") from None
            if not isinstance(name, str) or not name:
                raise InputError(f"block names must be non-empty strings, got {name!r}")
            if name in names:
                raise InputError(f"duplicate block name {name!r}")
            if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 0:
                raise InputError(f"block {name!r} must have a non-negative integer size, got {size!r}")
            names.append(name)
            sizes.append(int(size))
        self.names: tuple[str, ...] = tuple(names)
        self.sizes: tuple[int, ...] = tuple(sizes)
        stops = np.cumsum([0, *sizes])
        self.slices: dict[str, slice] = {
            n: slice(int(a), int(b)) for n, a, b in zip(names, stops[:-1], stops[1:])
        }
        self.size: int = int(stops[-1])

    def __repr__(self) -> str:
        inner = ", ".join(f"({n!r}, {s})" for n, s in zip(self.names, self.sizes))
        return f"ParameterLayout([{inner}])"

    def __eq__(self, other) -> bool:
        return isinstance(other, ParameterLayout) and (self.names, self.sizes) == (other.names, other.sizes)

    def __hash__(self) -> int:
        return hash((self.names, self.sizes))

    @property
    def blocks(self) -> list[tuple[str, int]]:
        return list(zip(self.names, self.sizes))

    def flat_names(self) -> list[str]:
        """One name per component of θ: ``'G[0]', ..., 'x[1]'`` (for tables and ArviZ)."""
        return [f"{n}[{i}]" for n, s in zip(self.names, self.sizes) for i in range(s)]

    def pack(self, **blocks) -> np.ndarray:
        """Concatenate named blocks (each ``(..., size)``; leading shapes broadcast) into θ ``(..., n)``."""
        missing = [n for n in self.names if n not in blocks]
        extra = [n for n in blocks if n not in self.slices]
        if missing or extra:
            raise InputError(f"pack() needs exactly the blocks {list(self.names)}; "
                             f"missing {missing}, unexpected {extra}")
        arrays = []
        for n, s in zip(self.names, self.sizes):
            a = np.asarray(blocks[n], dtype=float)
            if a.ndim == 0 and s == 1:
                a = a.reshape(1)
            if a.ndim == 0 or a.shape[-1] != s:
                raise InputError(f"block {n!r} must have last dimension {s}, got shape {a.shape}")
            arrays.append(a)
        try:
            lead = np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
        except ValueError:
            raise InputError("the leading shapes of the blocks do not broadcast: "
                             + ", ".join(f"{n}{a.shape}" for n, a in zip(self.names, arrays))) from None
        return np.concatenate([np.broadcast_to(a, lead + a.shape[-1:]) for a in arrays], axis=-1)

    def unpack(self, theta) -> dict[str, np.ndarray]:
        """Split θ ``(..., n)`` into a dict of blocks ``(..., size)`` (views, in layout order)."""
        arr = np.asarray(theta, dtype=float)
        if arr.ndim == 0 or arr.shape[-1] != self.size:
            raise InputError(f"theta must have last dimension {self.size}, got shape {arr.shape}")
        return {n: arr[..., sl] for n, sl in self.slices.items()}


class GaussianLogDensity:
    """Multivariate normal N(mean, cov), normalised; the reference target with a known answer.

    ``mean (n,)``, ``cov (n, n)`` symmetric positive definite. Evaluated through the Cholesky factor
    L (cov = L Lᵀ), so it stays accurate for correlated, badly scaled covariances.
    """

    def __init__(self, mean, cov):
        mean = np.asarray(mean, dtype=float)
        cov = np.asarray(cov, dtype=float)
        if mean.ndim != 1:
            raise InputError(f"mean must be a vector, got shape {mean.shape}")
        n = mean.shape[0]
        if cov.shape != (n, n):
            raise InputError(f"cov must have shape ({n}, {n}), got {cov.shape}")
        if not np.allclose(cov, cov.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(cov).max())):
            raise InputError("cov must be symmetric")
        try:
            self.chol = linalg.cholesky(cov, lower=True)
        except linalg.LinAlgError:
            raise InputError("cov must be positive definite") from None
        self.dim = n
        self.mean = mean
        self.cov = cov
        self._chol_inv = linalg.solve_triangular(self.chol, np.eye(n), lower=True)
        self._precision = self._chol_inv.T @ self._chol_inv
        self._log_norm = -0.5 * n * _LOG_2PI - float(np.sum(np.log(np.diag(self.chol))))

    def _whiten(self, d: np.ndarray) -> np.ndarray:
        # z = L⁻¹ d row-wise, so that the quadratic form is |z|². A precomputed L⁻¹ and a matmul: scipy's
        # solve_triangular costs ~1 ms per call in overhead, which dominated whole MCMC runs.
        return d @ self._chol_inv.T

    def logp_batch(self, thetas) -> np.ndarray:
        x = as_thetas(thetas, self.dim)
        z = self._whiten(x - self.mean)
        return self._log_norm - 0.5 * np.einsum("bi,bi->b", z, z)

    def logp(self, theta) -> float:
        x = as_theta(theta, self.dim)
        return float(self.logp_batch(x[None])[0])

    def logp_and_grad(self, theta) -> tuple[float, np.ndarray]:
        x = as_theta(theta, self.dim)
        d = x - self.mean
        z = self._whiten(d[None])[0]
        grad = -self._precision @ d
        return float(self._log_norm - 0.5 * z @ z), grad

    def sample(self, n: int, rng=None) -> np.ndarray:
        """``n`` independent draws, shape ``(n, dim)``."""
        rng = np.random.default_rng(rng)
        return self.mean + rng.standard_normal((int(n), self.dim)) @ self.chol.T


class Reparametrized:
    """A density over new coordinates u, with θ = forward(u).

    ``logp_u(u) = base.logp(forward(u)) + log|det dθ/du|`` - the change-of-variables formula - so that
    samples of u mapped through ``forward`` are samples of the base density. Use it to let a sampler
    work in well-conditioned coordinates (e.g. whitened by the Laplace approximation at the MAP point,
    see :meth:`affine`) or on an unconstrained space (:meth:`log_transform`).

    Parameters
    ----------
    base : LogDensity over θ (n,).
    forward : u (..., n) -> θ (..., n).
    inverse : θ (..., n) -> u (..., n); used by :meth:`to_u` to map e.g. a MAP point into u.
    log_abs_det_jac : u (..., n) -> (...,), log|det dforward/du|.
    vjp : optional (u (..., n), g (..., n)) -> Jᵀ g with J = dforward/du at u, row by row; needed for the
        gradients.
    grad_log_abs_det_jac : optional u (..., n) -> (..., n); needed for the gradients.
    """

    def __init__(
        self,
        base: LogDensity,
        forward: Callable[[np.ndarray], np.ndarray],
        inverse: Callable[[np.ndarray], np.ndarray],
        log_abs_det_jac: Callable[[np.ndarray], np.ndarray],
        vjp: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        grad_log_abs_det_jac: Callable[[np.ndarray], np.ndarray] | None = None,
    ):
        self.base = base
        self.dim = int(base.dim)
        self.forward = forward
        self.inverse = inverse
        self.log_abs_det_jac = log_abs_det_jac
        self._vjp = vjp
        self._grad_ladj = grad_log_abs_det_jac

    @classmethod
    def affine(cls, base: LogDensity, shift, scale) -> Reparametrized:
        """θ = shift + scale · u, with ``scale (n, n)`` invertible (or ``(n,)`` for a diagonal).

        With ``shift`` the MAP point and ``scale`` the Cholesky factor of the inverse Hessian, u is
        roughly standard normal, which is what samplers mix best on.
        """
        n = int(base.dim)
        shift = as_theta(shift, n, "shift")
        scale = np.asarray(scale, dtype=float)
        if scale.shape == (n,):
            scale = np.diag(scale)
        if scale.shape != (n, n):
            raise InputError(f"scale must have shape ({n},) or ({n}, {n}), got {scale.shape}")
        sign, logdet = np.linalg.slogdet(scale)
        if sign == 0 or not np.isfinite(logdet):
            raise InputError("scale must be invertible")
        lu = linalg.lu_factor(scale)
        return cls(
            base,
            forward=lambda u: shift + np.asarray(u, dtype=float) @ scale.T,
            inverse=lambda th: linalg.lu_solve(lu, (np.asarray(th, dtype=float) - shift).T).T,
            log_abs_det_jac=lambda u: np.full(np.shape(u)[:-1], logdet),
            vjp=lambda u, g: np.asarray(g, dtype=float) @ scale,
            grad_log_abs_det_jac=lambda u: np.zeros(np.shape(u)),
        )

    @classmethod
    def log_transform(cls, base: LogDensity, mask=None) -> Reparametrized:
        """θ_i = exp(u_i) for the components where ``mask (n,) bool`` is true (all if None), else θ_i = u_i.

        For positive parameters (scales, variances): the sampler sees an unconstrained space.
        log|det dθ/du| = Σ_{i in mask} u_i.
        """
        n = int(base.dim)
        m = np.ones(n, bool) if mask is None else np.asarray(mask, dtype=bool)
        if m.shape != (n,):
            raise InputError(f"mask must have shape ({n},), got {m.shape}")

        def forward(u):
            u = np.asarray(u, dtype=float)
            return np.where(m, np.exp(np.where(m, u, 0.0)), u)

        def inverse(th):
            th = np.asarray(th, dtype=float)
            if np.any(th[..., m] <= 0):
                raise InputError("log_transform: the transformed components must be positive")
            return np.where(m, np.log(np.where(m, th, 1.0)), th)

        return cls(
            base,
            forward=forward,
            inverse=inverse,
            log_abs_det_jac=lambda u: np.sum(np.asarray(u, dtype=float) * m, axis=-1),
            vjp=lambda u, g: g * np.where(m, np.exp(np.where(m, u, 0.0)), 1.0),
            grad_log_abs_det_jac=lambda u: np.broadcast_to(m.astype(float), np.shape(u)),
        )

    def to_u(self, theta) -> np.ndarray:
        """Map θ (..., n) to u (e.g. to start a sampler at the MAP point)."""
        return np.asarray(self.inverse(theta), dtype=float)

    def to_theta(self, u) -> np.ndarray:
        """Map u (..., n) - e.g. the samples of a backend - back to θ."""
        return np.asarray(self.forward(u), dtype=float)

    def logp_batch(self, us) -> np.ndarray:
        u = as_thetas(us, self.dim, "us")
        lp = np.asarray(self.base.logp_batch(self.to_theta(u)), dtype=float)
        # Outside the base's support the result stays -inf even if the Jacobian term overflowed to +inf.
        return np.where(np.isneginf(lp), -np.inf, lp + np.asarray(self.log_abs_det_jac(u), dtype=float))

    def logp(self, u) -> float:
        u = as_theta(u, self.dim, "u")
        lp = float(self.base.logp(self.to_theta(u)))
        if lp == -np.inf:
            return lp
        return lp + float(self.log_abs_det_jac(u))

    def _check_gradient_maps(self) -> None:
        if self._vjp is None or self._grad_ladj is None:
            raise NotImplementedError(
                "this Reparametrized density was built without vjp / grad_log_abs_det_jac, "
                "so it has no gradient; pass them to the constructor")

    def logp_and_grad(self, u) -> tuple[float, np.ndarray]:
        self._check_gradient_maps()
        u = as_theta(u, self.dim, "u")
        lp, g = self.base.logp_and_grad(self.to_theta(u))
        value = float(lp) + float(self.log_abs_det_jac(u))
        grad = np.asarray(self._vjp(u, np.asarray(g, dtype=float)), dtype=float) + self._grad_ladj(u)
        return value, grad

    def logp_and_grad_batch(self, us) -> tuple[np.ndarray, np.ndarray]:
        """Values ``(B,)`` and gradients ``(B, n)`` at ``us (B, n)``, from the base's batched gradient."""
        self._check_gradient_maps()
        u = as_thetas(us, self.dim, "us")
        lp, g = logp_and_grad_batch(self.base, self.to_theta(u))
        value = lp + np.asarray(self.log_abs_det_jac(u), dtype=float)
        return value, np.asarray(self._vjp(u, g), dtype=float) + self._grad_ladj(u)


def check_gradient(density: LogDensity, theta, eps: float = 1e-6, atol: float = 1e-6) -> float:
    """Compare ``logp_and_grad`` with central finite differences of ``logp``; return the max relative error.

    The error of component i is ``|g_i - fd_i| / max(|g_i|, |fd_i|, atol)``: relative where the gradient
    is large, absolute (scaled by 1/atol) where it is near zero, so that round-off of tiny components
    does not dominate. Also checks that ``logp_and_grad`` returns the same value as ``logp`` (an
    inconsistency counts as a relative error of the value). Typical passing value with eps=1e-6: < 1e-5.
    """
    n = int(density.dim)
    x = as_theta(theta, n)
    value, grad = density.logp_and_grad(x)
    grad = np.asarray(grad, dtype=float)
    if grad.shape != (n,):
        raise InputError(f"logp_and_grad returned a gradient of shape {grad.shape}, expected ({n},)")
    steps = eps * np.maximum(1.0, np.abs(x))
    fd = np.empty(n)
    for i in range(n):
        e = np.zeros(n)
        e[i] = steps[i]
        fd[i] = (density.logp(x + e) - density.logp(x - e)) / (2.0 * steps[i])
    rel = np.abs(grad - fd) / np.maximum(np.maximum(np.abs(grad), np.abs(fd)), atol)
    v0 = float(density.logp(x))
    value_err = abs(float(value) - v0) / max(abs(v0), 1.0)
    return float(max(rel.max(initial=0.0), value_err))


def check_gradient_batch(density: LogDensity, thetas) -> float:
    """Max relative difference between :func:`logp_and_grad_batch` and ``logp_and_grad`` row by row (values and
    gradients, relative to ``max(1, |value|)`` and ``max(1, |gradient|)``; should be ~1e-12)."""
    x = as_thetas(thetas, int(density.dim))
    value, grad = logp_and_grad_batch(density, x)
    if value.shape != (len(x),) or grad.shape != x.shape:
        raise InputError(f"logp_and_grad_batch returned shapes {value.shape} and {grad.shape}, expected "
                         f"({len(x)},) and {x.shape}")
    worst = 0.0
    for row, v, g in zip(x, value, grad):
        v1, g1 = density.logp_and_grad(row)
        g1 = np.asarray(g1, dtype=float)
        gradient_error = float(np.max(np.abs(g - g1))) / max(1.0, float(np.max(np.abs(g1))))
        worst = max(worst, abs(v - v1) / max(1.0, abs(v1)), gradient_error)
    return worst


def check_batch_consistency(density: LogDensity, thetas) -> float:
    """Max absolute difference between ``logp_batch(thetas)`` and ``logp`` row by row (should be ~1e-12)."""
    x = as_thetas(thetas, int(density.dim))
    batch = np.asarray(density.logp_batch(x), dtype=float)
    if batch.shape != (x.shape[0],):
        raise InputError(f"logp_batch returned shape {batch.shape}, expected ({x.shape[0]},)")
    single = np.array([density.logp(row) for row in x])
    both_inf = (batch == single) & np.isinf(batch)
    diff = np.where(both_inf, 0.0, np.abs(batch - single))
    return float(np.max(diff, initial=0.0))
