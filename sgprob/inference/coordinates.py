"""The non-centred pose coordinates ``φ = [G, δ, x]`` of the MCMC and particle-filter backends.

``y = f(x) + s(x) ⊙ δ`` with ``s(x) = σ(x) / W``: in φ the SGPLVM term ``|W(y − f(x))|²/(2σ²(x))`` of
eq. 5 is ``|δ|²/2``, unit-scaled, whereas in θ = [G, y, x] it is ``W²/σ²`` per angle, 1-2 orders of
magnitude stiffer than the image term. A sampler's proposals are therefore far better scaled in φ.
"""

from __future__ import annotations

import numba
import numpy as np

from sgprob.logdensity import ParameterLayout

__all__ = ["DeltaCoordinates"]


class DeltaCoordinates:
    """``θ = [G, y, x] ↔ φ = [G, δ, x]`` for a latent prior (f, σ² and their derivatives from
    ``prior.predict_grad``) and the frame layout ``params``; points are ``(…, dim)``."""

    def __init__(self, prior, params: ParameterLayout):
        self.prior = prior
        self.params = params
        self.dim = params.size
        self._y = params.slices["y"]
        self._x = params.slices["x"]
        self._D = self._y.stop - self._y.start
        self._q = self._x.stop - self._x.start

    def theta_and_variance(self, phi) -> tuple[np.ndarray, np.ndarray]:
        """θ ``(…, dim)`` of φ and σ²(x) ``(…,)``, from ``prior.predict`` alone (no derivatives, which only
        :meth:`vjp` needs): the map of the batched densities."""
        phi = np.asarray(phi, dtype=float)
        mean, var = self.prior.predict(phi[..., self._x])
        return self.theta_at(phi, mean, var), var

    def theta_at(self, phi, mean, var) -> np.ndarray:
        """θ ``(…, dim)`` of φ given the prediction ``mean (…, D)``, ``var (…,)`` at its latent."""
        phi = np.asarray(phi, dtype=float)
        flat = phi.reshape(-1, self.dim)
        theta = _theta_kernel(flat, np.asarray(mean, dtype=float).reshape(len(flat), self._D),
                              np.asarray(var, dtype=float).reshape(len(flat)), self.prior.W, self._y.start)
        return theta.reshape(phi.shape)

    def to_theta(self, phi):
        return self.theta_and_variance(phi)[0]

    def to_phi(self, theta):
        theta = np.asarray(theta, dtype=float)
        mean, var = self.prior.predict(theta[..., self._x])
        phi = theta.copy()
        phi[..., self._y] = (theta[..., self._y] - mean) * (self.prior.W / np.sqrt(var)[..., None])
        return phi

    def vjp(self, phi, g):
        """``(dθ/dφ)ᵀ g`` at φ ``(..., dim)``, row by row: the gradient in φ of a function with θ-gradient g."""
        phi = np.asarray(phi, dtype=float)
        _, var, dmean, dvar = self.prior.predict_grad(phi[..., self._x])
        return self.pull_back(phi, g, var, dmean, dvar)[0]

    def pull_back(self, phi, g, var, dmean, dvar, weight: float = 0.0, relief: float = 0.0):
        """``(grad, extra)`` at φ ``(..., dim)`` from the prior's ``predict_grad`` at its latent (``var, dmean,
        dvar``): ``grad`` is the φ-gradient of ``h(θ(φ)) + extra(φ)`` for a function h with θ-gradient ``g``,
        where ``extra = −weight (|δ|² + |x|²)/2 + relief · ln σ²(x)`` (``(…,)``; the closed-form pose prior and
        log-Jacobian of :func:`sgprob.inference.pose_mcmc.delta_density`; zero by default).

        One compiled pass per row: the same chain rule in numpy took ~20 array operations, 0.08 of the 0.32 ms
        of a 16-walker gradient of the Hamiltonian move on walk frame 91 (``docs/uncertainty.md``).
        """
        phi = np.asarray(phi, dtype=float)
        rows = phi.reshape(-1, self.dim)
        B = len(rows)
        grad, extra = _pull_back_kernel(
            rows, np.asarray(g, dtype=float).reshape(B, self.dim), np.asarray(var, dtype=float).reshape(B),
            np.asarray(dmean, dtype=float).reshape(B, self._D, self._q),
            np.asarray(dvar, dtype=float).reshape(B, self._q), self.prior.W, self._y.start, self._x.start,
            float(weight), float(relief))
        return grad.reshape(phi.shape), extra.reshape(phi.shape[:-1])

    def extra(self, phi, var, weight: float, relief: float) -> np.ndarray:
        """``extra (…,)`` of :meth:`pull_back` alone, at φ ``(…, dim)`` with σ²(x) ``var (…,)``."""
        phi = np.asarray(phi, dtype=float)
        rows = phi.reshape(-1, self.dim)
        out = _extra_kernel(rows, np.asarray(var, dtype=float).reshape(len(rows)), self._y.start, self._D,
                            self._x.start, self._q, float(weight), float(relief))
        return out.reshape(phi.shape[:-1])


@numba.njit(cache=True)
def _theta_kernel(phi, mean, var, W, y0):
    """θ ``(B, n)`` of φ ``(B, n)``: ``y = mean + σ/W ⊙ δ`` on the block that starts at ``y0``."""
    theta = phi.copy()
    for b in range(phi.shape[0]):
        sd = np.sqrt(var[b])
        for d in range(W.shape[0]):
            theta[b, y0 + d] = mean[b, d] + sd / W[d] * phi[b, y0 + d]
    return theta


@numba.njit(cache=True)
def _pull_back_kernel(phi, g, var, dmean, dvar, W, y0, x0, weight, relief):
    """:meth:`DeltaCoordinates.pull_back` on rows ``(B, n)``; ``dmean (B, D, q)``, ``dvar (B, q)``.

    ``y = f(x) + (σ(x)/W) δ``: ``dy/dδ = σ/W``, ``dy/dx = df/dx + (δ/W) ⊗ dσ/dx`` with ``dσ/dx = dσ²/dx / (2σ)``.
    """
    B, D, q = dmean.shape
    grad = g.copy()
    for b in range(B):
        sd = np.sqrt(var[b])
        along = 0.0
        for d in range(D):
            gy = g[b, y0 + d]
            grad[b, y0 + d] = sd / W[d] * gy - weight * phi[b, y0 + d]
            along += phi[b, y0 + d] / W[d] * gy
        for a in range(q):
            s = 0.0
            for d in range(D):
                s += g[b, y0 + d] * dmean[b, d, a]
            grad[b, x0 + a] += s + dvar[b, a] / (2.0 * sd) * along - weight * phi[b, x0 + a] \
                + relief * dvar[b, a] / var[b]
    return grad, _extra_kernel(phi, var, y0, D, x0, q, weight, relief)


@numba.njit(cache=True)
def _extra_kernel(phi, var, y0, D, x0, q, weight, relief):
    """``−weight (|δ|² + |x|²)/2 + relief · ln σ²(x)`` per row of φ ``(B, n)``."""
    extra = np.empty(phi.shape[0])
    for b in range(phi.shape[0]):
        sq = 0.0
        for d in range(D):
            sq += phi[b, y0 + d] ** 2
        for a in range(q):
            sq += phi[b, x0 + a] ** 2
        extra[b] = -0.5 * weight * sq + relief * np.log(var[b])
    return extra
