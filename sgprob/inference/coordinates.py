"""The non-centred pose coordinates ``φ = [G, δ, x]`` of the MCMC and particle-filter backends.

``y = f(x) + s(x) ⊙ δ`` with ``s(x) = σ(x) / W``: in φ the SGPLVM term ``|W(y − f(x))|²/(2σ²(x))`` of
eq. 5 is ``|δ|²/2``, unit-scaled, whereas in θ = [G, y, x] it is ``W²/σ²`` per angle, 1-2 orders of
magnitude stiffer than the image term. A sampler's proposals are therefore far better scaled in φ.
"""

from __future__ import annotations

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

    def theta_and_variance(self, phi) -> tuple[np.ndarray, np.ndarray]:
        """θ ``(…, dim)`` of φ and σ²(x) ``(…,)``, from ``prior.predict`` alone (no derivatives, which only
        :meth:`vjp` needs): the map of the batched densities."""
        phi = np.asarray(phi, dtype=float)
        mean, var = self.prior.predict(phi[..., self._x])
        return self._theta(phi, mean, var), var

    def _theta(self, phi, mean, var) -> np.ndarray:
        theta = phi.copy()
        theta[..., self._y] = mean + (np.sqrt(var)[..., None] / self.prior.W) * phi[..., self._y]
        return theta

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
        return self.pullback(phi, *self.prior.predict_grad(phi[..., self._x]))[1](g)

    def pullback(self, phi, mean, var, dmean, dvar):
        """``(θ, vjp)`` at φ ``(..., dim)`` from the prior's ``predict_grad`` at its latent (``mean, var, dmean,
        dvar``): one prediction for the map and its gradient. ``vjp(g)`` is :meth:`vjp` at φ."""
        theta = self._theta(phi, mean, var)
        delta = phi[..., self._y]
        sd = np.sqrt(var)[..., None]

        def vjp(g):
            g = np.asarray(g, dtype=float)
            gy = g[..., self._y]
            out = g.copy()
            out[..., self._y] = sd / self.prior.W * gy
            # y = f(x) + (σ(x)/W) δ: dy/dx = df/dx + (δ/W) ⊗ dσ/dx.
            along = np.sum(delta / self.prior.W * gy, axis=-1, keepdims=True)
            out[..., self._x] = g[..., self._x] + (gy[..., None, :] @ dmean)[..., 0, :] + dvar / (2 * sd) * along
            return out

        return theta, vjp
