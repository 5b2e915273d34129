"""SGPLVM unit tests on synthetic poses: gradients, shapes, bad input, sampling."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from sgprob.errors import InputError
from sgprob.models import SGPLVM
from sgprob.models.sgplvm import (
    default_active_size,
    distinct_poses,
    greedy_active_set,
    neg_log_posterior,
    rbf,
    stable_cholesky,
)


def curve_poses(N=30, D=8, noise=0.01, seed=0):
    """Poses on a closed 1-D curve in D dimensions (radians), like one gait cycle."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, N, endpoint=False)
    basis = np.stack([np.sin(t), np.cos(t), np.sin(2 * t), np.cos(2 * t)], 1)
    Y = basis @ rng.normal(size=(4, D)) * 0.3 + noise * rng.normal(size=(N, D))
    return Y


@pytest.fixture(scope="module")
def model():
    return SGPLVM().fit(curve_poses(), latent_dim=2, active_set=12)


def fd(f, x, eps=1e-6):
    """Central finite-difference gradient of scalar f at x (any shape)."""
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = eps
        g[i] = (f(x + e) - f(x - e)) / (2 * eps)
    return g


@pytest.mark.parametrize("floor", [0.0, 0.3])
def test_neg_log_posterior_gradient(floor):
    rng = np.random.default_rng(1)
    M, D, q = 7, 5, 3
    X, Y, u = rng.normal(size=(M, q)), rng.normal(size=(M, D)), rng.normal(size=D)
    lb, lg = 1.3, -0.4
    _, g_lb, g_lg, g_u, g_X = neg_log_posterior(lb, lg, u, X, Y, floor)

    def val(lb=lb, lg=lg, u=u, X=X):
        return neg_log_posterior(lb, lg, u, X, Y, floor, grad=False)

    assert np.isclose(g_lb, fd(lambda a: val(lb=a[0]), np.array([lb]))[0], rtol=1e-5)
    assert np.isclose(g_lg, fd(lambda a: val(lg=a[0]), np.array([lg]))[0], rtol=1e-5)
    np.testing.assert_allclose(g_u, fd(lambda a: val(u=a), u), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(g_X, fd(lambda a: val(X=a), X), rtol=1e-5, atol=1e-7)


def test_neg_log_posterior_matches_gaussian_density():
    """Eq. (1) per dimension is a zero-mean Gaussian with covariance K / w_d^2."""
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(2)
    M, D = 6, 3
    X, Y, u = rng.normal(size=(M, 2)), rng.normal(size=(M, D)), rng.normal(size=D)
    lb, lg = 0.5, 0.2
    K = rbf(X, X, np.exp(lg)) + np.exp(-lb) * np.eye(M)
    W = np.exp(-u / 2)
    nll = -sum(multivariate_normal(np.zeros(M), K / W[d] ** 2).logpdf(Y[:, d]) for d in range(D))
    expected = nll - 0.5 * M * D * np.log(2 * np.pi) + 0.5 * (X ** 2).sum() + lb + lg
    assert np.isclose(neg_log_posterior(lb, lg, u, X, Y, 0.0, grad=False), expected)


def test_pose_nll_grad_matches_finite_differences(model):
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 2))
    y = model.Y[:4] + 0.05 * rng.normal(size=(4, model.pose_dim))
    L, gx, gy = model.pose_nll_grad(x, y)
    np.testing.assert_allclose(L, model.pose_nll(x, y))
    for b in range(4):
        np.testing.assert_allclose(gx[b], fd(lambda z, b=b: model.pose_nll(z, y[b]), x[b]),
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(gy[b], fd(lambda z, b=b: model.pose_nll(x[b], z), y[b]),
                                   rtol=1e-5, atol=1e-6)


def test_predict_grad_matches_finite_differences(model):
    x = np.array([[0.3, -0.2], [1.0, 0.5]])
    _, _, dm, dv = model.predict_grad(x)
    for b in range(2):
        num_m = np.stack([fd(lambda z, d=d: model.predict(z)[0][d], x[b])
                          for d in range(model.pose_dim)])
        np.testing.assert_allclose(dm[b], num_m, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(dv[b], fd(lambda z: model.predict(z)[1], x[b]), rtol=1e-5,
                                   atol=1e-9)


def test_pose_nll_is_eq5(model):
    x = np.array([0.1, 0.4])
    y = model.Y[3]
    f, s2 = model.predict(x)
    expected = ((model.W * (y - f)) ** 2).sum() / (2 * s2) + model.pose_dim / 2 * np.log(s2) \
        + 0.5 * (x ** 2).sum()
    assert np.isclose(model.pose_nll(x, y), expected)


def test_batch_shapes_and_consistency(model):
    rng = np.random.default_rng(4)
    x = rng.normal(size=(3, 5, 2))
    y = rng.normal(size=(3, 5, model.pose_dim)) * 0.1
    L, gx, gy = model.pose_nll_grad(x, y)
    assert L.shape == (3, 5) and gx.shape == (3, 5, 2) and gy.shape == (3, 5, model.pose_dim)
    L1, gx1, gy1 = model.pose_nll_grad(x[1, 2], y[1, 2])
    assert L1.shape == () and gx1.shape == (2,)
    assert np.isclose(L1, L[1, 2]) and np.allclose(gx1, gx[1, 2]) and np.allclose(gy1, gy[1, 2])
    m, v = model.predict(x)
    assert m.shape == (3, 5, model.pose_dim) and v.shape == (3, 5) and np.all(v > 0)


def test_large_batch_is_fast(model):
    import time

    rng = np.random.default_rng(5)
    x = rng.normal(size=(10_000, 2))
    y = rng.normal(size=(10_000, model.pose_dim))
    t = time.perf_counter()
    model.pose_nll_grad(x, y)
    assert time.perf_counter() - t < 0.5


def test_prediction_uses_active_set(model):
    """At an active latent the mean is near its pose and the variance near the noise 1/beta."""
    a = model.active[0]
    f, s2 = model.predict(model.X[a])
    assert np.abs(f - model.Y[a]).max() < 0.05
    assert s2 < 0.1 * (1 + 1 / model.beta)
    far, s2_far = model.predict(np.array([8.0, 8.0]))
    np.testing.assert_allclose(far, model.mean, atol=1e-8)
    assert np.isclose(s2_far, model.alpha + 1 / model.beta)


def test_greedy_active_set_takes_highest_variance_first():
    rng = np.random.default_rng(6)
    X = rng.normal(size=(20, 2))
    gamma, beta = 2.0, 50.0
    idx = greedy_active_set(X, gamma, beta, 6)
    assert len(set(idx.tolist())) == 6
    for i in range(1, 6):
        A = idx[:i]
        K = rbf(X[A], X[A], gamma) + np.eye(i) / beta
        k = rbf(X, X[A], gamma)
        var = 1 + 1 / beta - np.einsum("nm,mk,nk->n", k, np.linalg.inv(K), k)
        var[A] = -np.inf
        assert idx[i] == np.argmax(var)


def test_default_active_size_and_dedup():
    assert default_active_size(35) == 18 and default_active_size(139) == 18
    assert default_active_size(5) == 5
    Y = np.repeat(curve_poses(10), 3, axis=0)
    kept = distinct_poses(Y, 1e-3)
    assert len(kept) == 10 and kept[0] == 0


def test_training_pose_reconstruction(model):
    x = model.infer_latent(model.Y)
    f, _ = model.predict(x)
    assert np.sqrt(((f - model.Y) ** 2).mean()) < 0.03
    assert model.infer_latent(model.Y[0]).shape == (2,)


def test_latent_start_is_the_nearest_training_latent(model):
    """The SGPLVM's cheap latent is the nearest training pose's (W-weighted; the start of infer_latent with
    n_starts=1): a training pose's own, and for a pose between two training poses the closer one's."""
    for i in (0, 7):
        np.testing.assert_array_equal(model.latent_start(model.Y[i]), model.X[i])
    between = 0.7 * model.Y[3] + 0.3 * model.Y[4]
    np.testing.assert_array_equal(model.latent_start(between), model.X[3])
    with pytest.raises(InputError, match="shape"):
        model.latent_start(model.Y[:2])
    with pytest.raises(InputError, match="NaN"):
        model.latent_start(np.full(model.pose_dim, np.nan))


def test_stable_cholesky_warns_on_singular_matrix():
    v = np.ones((4, 1))
    with pytest.warns(RuntimeWarning, match="jitter"):
        L = stable_cholesky(v @ v.T)
    assert np.allclose(L @ L.T, v @ v.T, atol=1e-6)


def test_sampling(model):
    xs = model.sample_latent(500, rng=1)
    assert xs.shape == (500, 2)
    np.testing.assert_array_equal(xs, model.sample_latent(500, rng=1))
    x = model.X[model.active[2]]
    ys = model.sample_pose(np.repeat(x[None], 4000, 0), rng=np.random.default_rng(2))
    f, s2 = model.predict(x)
    np.testing.assert_allclose(ys.mean(0), f, atol=4 * np.sqrt(s2 / 4000) / model.W.min())
    np.testing.assert_allclose(ys.std(0), np.sqrt(s2) / model.W, rtol=0.1)


@pytest.mark.parametrize("q", [1, 3])
def test_any_latent_dimension(q):
    m = SGPLVM().fit(curve_poses(), latent_dim=q)
    assert m.X.shape == (30, q) and m.predict(np.zeros(q))[0].shape == (8,)


def test_ivm_schedule_runs():
    m = SGPLVM().fit(curve_poses(), latent_dim=2, active_set=10, schedule="ivm", n_outer=2)
    assert len(m.active) == 10 and m.info["schedule"] == "ivm"


def test_constant_columns_are_dropped_with_warning():
    Y = curve_poses()
    Y = np.insert(Y, 2, 0.7, axis=1)
    with pytest.warns(RuntimeWarning, match="constant"):
        m = SGPLVM().fit(Y, latent_dim=2)
    assert m.dropped.tolist() == [i == 2 for i in range(9)]
    f, _ = m.predict(np.array([0.2, -0.1]))
    assert np.isclose(f[2], 0.7)


@pytest.mark.parametrize(
    "Y, kwargs, match",
    [
        (np.full((30, 8), np.nan), {}, "NaN"),
        (np.where(np.eye(30, 8) > 0, np.inf, 0.0), {}, "NaN/inf"),
        (np.zeros(8), {}, "shape"),
        (None, {"active_set": 31}, "exceeds"),
        (None, {"latent_dim": 8}, "latent_dim"),
        (None, {"latent_dim": 0}, "latent_dim"),
        (None, {"schedule": "magic"}, "schedule"),
    ],
)
def test_bad_training_input(Y, kwargs, match):
    Y = curve_poses() if Y is None else Y
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(InputError, match=match):
            SGPLVM().fit(Y, **kwargs)


def test_bad_query_input(model):
    with pytest.raises(InputError, match="shape"):
        model.predict(np.zeros(3))
    with pytest.raises(InputError, match="NaN"):
        model.pose_nll(np.array([np.nan, 0.0]), model.Y[0])
    with pytest.raises(InputError, match="shape"):
        model.pose_nll_grad(np.zeros((4, 2)), np.zeros((3, 8)))
    with pytest.raises(InputError, match="not fitted"):
        SGPLVM().predict(np.zeros(2))
    with pytest.raises(InputError):
        model.sample_latent(-1)
