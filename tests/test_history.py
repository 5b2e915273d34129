"""Gaussian history propagation (sgprob.inference.history) against the Kalman filter, and the
GaussianPrediction density it feeds (gradient, batched value, curvature)."""

from __future__ import annotations

import numpy as np
import pytest

from sgprob.densities import GaussianPrediction, frame_layout
from sgprob.errors import InputError
from sgprob.inference.history import GaussianHistory, gaussian_transport
from sgprob.logdensity import check_gradient, check_gradient_batch


def _exact_update(m, S, H, R, obs):
    """Posterior moments of z ~ N(m, S) observed as obs = H z + N(0, R)."""
    P = np.linalg.inv(np.linalg.inv(S) + H.T @ np.linalg.solve(R, H))
    return P @ (np.linalg.solve(S, m) + H.T @ np.linalg.solve(R, obs)), P


def test_prediction_offset_shifts_the_prediction_and_not_the_history():
    """``z_t = A h + b + w``: the prediction moves by b, and a frame observed b further along updates the
    history exactly as the same frame without the offset."""
    rng = np.random.default_rng(4)
    n = 3
    h = GaussianHistory.start(rng.standard_normal(n), np.eye(n))
    h = h.update(h.transition(0.5), 0.1 * np.eye(n), rng.standard_normal(n), 0.5 * np.eye(n))
    A, Q, b = h.transition(0.5), 0.2 * np.eye(n), np.array([0.3, -0.1, 0.05])
    m, S = h.predict(A, Q)
    mb, Sb = h.predict(A, Q, b)
    np.testing.assert_allclose(mb, m + b)
    np.testing.assert_allclose(Sb, S)
    mean_t, cov_t = rng.standard_normal(n), 0.3 * np.eye(n)
    plain = h.update(A, Q, mean_t, cov_t)
    shifted = h.update(A, Q, mean_t + b, cov_t, offset=b)
    np.testing.assert_allclose(shifted.mean[n:], plain.mean[n:], atol=1e-12)
    np.testing.assert_allclose(shifted.cov, plain.cov, atol=1e-12)


def test_gaussian_history_is_the_kalman_filter_on_a_linear_gaussian_model():
    rng = np.random.default_rng(0)
    n, kappa, T = 3, 0.6, 7
    Q = np.diag([0.2, 0.1, 0.3])
    Q1 = 9 * Q                                   # looser zero-velocity dynamics of frame 1
    H = rng.standard_normal((2, n))              # observes 2 of 3 directions: the third is carried by dynamics
    R = 0.05 * np.eye(2)
    obs = rng.standard_normal((T, 2))
    # Kalman filter on the stacked state s = (z_t, z_{t-1}).
    m0, P0 = _exact_update(np.zeros(n), 4 * np.eye(n), H, R, obs[0])
    s = np.r_[m0, m0]
    C = np.block([[P0 + Q1, P0], [P0, P0]])
    Hs = np.hstack([H, np.zeros((2, n))])
    F = np.block([[(1 + kappa) * np.eye(n), -kappa * np.eye(n)], [np.eye(n), np.zeros((n, n))]])
    Qs = np.block([[Q, np.zeros((n, n))], [np.zeros((n, n)), np.zeros((n, n))]])
    history = GaussianHistory.start(m0, P0)
    for t in range(1, T):
        if t > 1:
            s, C = F @ s, F @ C @ F.T + Qs
        gain = C @ Hs.T @ np.linalg.inv(Hs @ C @ Hs.T + R)
        s, C = s + gain @ (obs[t] - Hs @ s), C - gain @ Hs @ C
        A = history.transition(kappa)
        noise = Q1 if t == 1 else Q
        m, S = history.predict(A, noise)
        history = history.update(A, noise, *_exact_update(m, S, H, R, obs[t]))
        np.testing.assert_allclose(history.mean, s, atol=1e-10)
        np.testing.assert_allclose(history.cov, C, atol=1e-10)
    assert history.frames == 2
    with pytest.raises(InputError):
        GaussianHistory.start(np.zeros(3), np.eye(2))


def test_a_longer_window_gives_the_fixed_lag_smoothed_moments():
    """With window 4 the history's blocks are the exact posterior moments of z_t, z_{t-1}, z_{t-2}, z_{t-3}
    given all observations so far (the Gaussian posterior of the whole linear model, computed in one piece),
    and its newest two frames are those of the window-2 history."""
    rng = np.random.default_rng(3)
    n, kappa, T, window = 2, 0.5, 6, 4
    Q, Q1, P_init = np.diag([0.3, 0.1]), np.diag([2.7, 0.9]), 4 * np.eye(n)
    H, R = rng.standard_normal((1, n)), np.array([[0.1]])     # one direction observed per frame
    obs = rng.standard_normal((T, 1))
    # z = L e, e = (z_0, w_1, ..., w_{T-1}) independent: the prior over all frames, then plain conditioning.
    L = np.zeros((T * n, T * n))
    for t in range(T):
        L[t * n:(t + 1) * n, t * n:(t + 1) * n] = np.eye(n)
        if t == 1:
            L[n:2 * n] += L[:n]
        elif t > 1:
            L[t * n:(t + 1) * n] += (1 + kappa) * L[(t - 1) * n:t * n] - kappa * L[(t - 2) * n:(t - 1) * n]
    D = np.zeros((T * n, T * n))
    for t, block in enumerate([P_init, Q1] + [Q] * (T - 2)):
        D[t * n:(t + 1) * n, t * n:(t + 1) * n] = block

    def exact(t):
        """Posterior mean and covariance of (z_0 .. z_t) given obs_0 .. obs_t."""
        k = (t + 1) * n
        prior = (L @ D @ L.T)[:k, :k]
        Hs = np.kron(np.eye(t + 1), H)
        gain = prior @ Hs.T @ np.linalg.inv(Hs @ prior @ Hs.T + np.kron(np.eye(t + 1), R))
        return gain @ obs[:t + 1].ravel(), prior - gain @ Hs @ prior

    long = GaussianHistory.start(*_exact_update(np.zeros(n), P_init, H, R, obs[0]), window=window)
    short = GaussianHistory.start(long.mean, long.cov)
    for t in range(1, T):
        noise = Q1 if t == 1 else Q
        for name in ("long", "short"):
            h = long if name == "long" else short
            A = h.transition(kappa)
            m, S = h.predict(A, noise)
            h = h.update(A, noise, *_exact_update(m, S, H, R, obs[t]))
            long, short = (h, short) if name == "long" else (long, h)
        mean, cov = exact(t)
        assert long.frames == min(t + 1, window)
        for k in range(long.frames):
            s = slice((t - k) * n, (t - k + 1) * n)
            got_mean, got_cov = long.marginal(k)
            np.testing.assert_allclose(got_mean, mean[s], atol=1e-10)
            np.testing.assert_allclose(got_cov, cov[s, s], atol=1e-10)
        np.testing.assert_allclose(long.mean[:2 * n], short.mean, atol=1e-10)
    with pytest.raises(InputError):
        long.marginal(window)
    with pytest.raises(InputError):
        GaussianHistory.start(np.zeros(2), np.eye(2), window=1)


def test_gaussian_transport_maps_the_moments_with_the_least_displacement():
    rng = np.random.default_rng(5)
    A, B = rng.standard_normal((2, 4, 4))
    C, S = A @ A.T + 0.1 * np.eye(4), B @ B.T + 0.1 * np.eye(4)
    mu, nu = rng.standard_normal((2, 4))
    # Draws with exactly the moments (mu, C): whitened sample, recoloured.
    z = rng.standard_normal((500, 4))
    z = (z - z.mean(0)) @ np.linalg.inv(np.linalg.cholesky(np.cov(z.T))).T @ np.linalg.cholesky(C).T + mu
    M, offset = gaussian_transport(mu, C, nu, S)
    moved = z @ M.T + offset
    np.testing.assert_allclose(moved.mean(0), nu, atol=1e-10)
    np.testing.assert_allclose(np.cov(moved.T), S, atol=1e-10)
    np.testing.assert_allclose(M, M.T, atol=1e-10)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    # Another map between the same Gaussians (Cholesky factors) moves the draws further.
    K = np.linalg.cholesky(S) @ np.linalg.inv(np.linalg.cholesky(C))
    other = (z - mu) @ K.T + nu
    assert np.mean(np.sum((moved - z) ** 2, 1)) < np.mean(np.sum((other - z) ** 2, 1))


def test_gaussian_prediction_density():
    params = frame_layout(4, 2)
    rng = np.random.default_rng(1)
    A = rng.standard_normal((10, 10))
    cov = A @ A.T / 10 + 0.1 * np.eye(10)
    mean = rng.standard_normal(10)
    dens = GaussianPrediction(mean, cov, params)
    thetas = rng.standard_normal((5, 12))
    r = thetas[:, :10] - mean
    want = -0.5 * np.einsum("bi,ij,bj->b", r, np.linalg.inv(cov), r)
    np.testing.assert_allclose(dens.logp_batch(thetas), want, atol=1e-10)
    assert dens.logp(thetas[0]) == pytest.approx(want[0], abs=1e-10)
    assert check_gradient(dens, thetas[0]) < 1e-6
    assert check_gradient_batch(dens, thetas) < 1e-12
    _, _, curv = dens.logp_grad_and_curvature(thetas[0])
    np.testing.assert_allclose(curv[:10, :10], np.linalg.inv(cov), atol=1e-9)
    assert not curv[10:].any() and not curv[:, 10:].any()
    with pytest.raises(InputError):
        GaussianPrediction(mean, -cov, params)
    with pytest.raises(InputError):
        GaussianPrediction(mean[:5], cov, params)
