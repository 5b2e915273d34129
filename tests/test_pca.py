"""PPCA: closed-form fit, the shared prior interface, gradients."""

from __future__ import annotations

import numpy as np
import pytest
from test_sgplvm import curve_poses, fd

from sgprob.errors import InputError
from sgprob.models import PPCA


@pytest.fixture(scope="module", params=["none", "std"])
def model(request):
    return PPCA().fit(curve_poses(), latent_dim=2, scale=request.param)


def test_matches_tipping_bishop_density(model):
    """pose_nll equals -log N(y; mean + W_pca x / W, sigma2 W^-2) N(x; 0, I) up to a constant."""
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(2, 2)), model.Y[:2]
    D = model.pose_dim
    cov = model.sigma2 * np.diag(model.W ** -2.0)
    lp = [multivariate_normal(model.predict(x[b])[0], cov).logpdf(y[b])
          + multivariate_normal(np.zeros(2), np.eye(2)).logpdf(x[b]) for b in range(2)]
    const = 0.5 * (D + 2) * np.log(2 * np.pi) - np.log(model.W).sum()
    np.testing.assert_allclose(model.pose_nll(x, y), -np.array(lp) - const)


def test_marginal_covariance_is_ppca(model):
    """Marginal covariance of scaled poses, W_pca W_pca^T + sigma2 I, matches the sample
    covariance on the principal subspace (the ML solution)."""
    Ys = (model.Y - model.mean) * model.W
    S = Ys.T @ Ys / len(Ys)
    C = model.W_pca @ model.W_pca.T + model.sigma2 * np.eye(model.pose_dim)
    _, V = np.linalg.eigh(S)
    top = V[:, -2:]
    np.testing.assert_allclose(top.T @ C @ top, top.T @ S @ top, rtol=1e-8, atol=1e-10)
    assert np.isclose(np.trace(C), np.trace(S))


def test_gradients(model):
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(3, 2)), model.Y[:3] + 0.1
    _L, gx, gy = model.pose_nll_grad(x, y)
    for b in range(3):
        np.testing.assert_allclose(gx[b], fd(lambda z, b=b: model.pose_nll(z, y[b]), x[b]), rtol=1e-6,
                                   atol=1e-6)
        np.testing.assert_allclose(gy[b], fd(lambda z, b=b: model.pose_nll(x[b], z), y[b]), rtol=1e-6,
                                   atol=1e-6)
    _, _, dm, dv = model.predict_grad(x)
    assert dm.shape == (3, model.pose_dim, 2) and np.all(dv == 0)


def test_infer_latent_is_argmin(model):
    y = model.Y[:5] + 0.05
    x = model.infer_latent(y)
    _, g, _ = model.pose_nll_grad(x, y)
    assert np.abs(g).max() < 1e-8
    assert model.infer_latent(y[0]).shape == (2,)
    np.testing.assert_allclose(model.X, model.infer_latent(model.Y))
    # Its cheap latent for a tracker's start is that exact argmin.
    np.testing.assert_allclose(model.latent_start(y[0]), x[0], rtol=0, atol=1e-12)
    with pytest.raises(InputError, match="shape"):
        model.latent_start(y)


def test_reconstruction_beats_mean(model):
    f, _ = model.predict(model.infer_latent(model.Y))
    err = np.sqrt(((f - model.Y) ** 2).mean())
    assert err < 0.5 * np.sqrt(((model.Y - model.mean) ** 2).mean())


def test_sampling_and_kind(model):
    assert model.kind == "pca"
    assert model.sample_latent(7, rng=0).shape == (7, 2)
    assert model.sample_pose(np.zeros((4, 2)), rng=0).shape == (4, model.pose_dim)


def test_bad_input():
    with pytest.raises(InputError, match="latent_dim"):
        PPCA().fit(curve_poses(), latent_dim=8)
    with pytest.raises(InputError, match="NaN"):
        PPCA().fit(np.full((5, 4), np.nan))
    with pytest.raises(InputError, match="scale"):
        PPCA().fit(curve_poses(), scale="bogus")
    with pytest.raises(InputError, match="exceeds"):
        PPCA().fit(curve_poses(), active_set=100)
