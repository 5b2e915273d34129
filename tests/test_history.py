"""Gaussian history propagation (sgprob.inference.history) against the Kalman filter, and the
GaussianPrediction density it feeds (gradient, batched value, curvature)."""

from __future__ import annotations

import numpy as np
import pytest

from sgprob.densities import GaussianPrediction, frame_layout
from sgprob.errors import InputError
from sgprob.inference.history import GaussianHistory
from sgprob.logdensity import check_gradient


def _exact_update(m, S, H, R, obs):
    """Posterior moments of z ~ N(m, S) observed as obs = H z + N(0, R)."""
    P = np.linalg.inv(np.linalg.inv(S) + H.T @ np.linalg.solve(R, H))
    return P @ (np.linalg.solve(S, m) + H.T @ np.linalg.solve(R, obs)), P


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
    _, _, curv = dens.logp_grad_and_curvature(thetas[0])
    np.testing.assert_allclose(curv[:10, :10], np.linalg.inv(cov), atol=1e-9)
    assert not curv[10:].any() and not curv[:, 10:].any()
    with pytest.raises(InputError):
        GaussianPrediction(mean, -cov, params)
    with pytest.raises(InputError):
        GaussianPrediction(mean[:5], cov, params)
