"""Tests of the LogDensity protocol helpers: layout, Gaussian reference, reparametrisation, checkers."""

import numpy as np
import pytest
from scipy import stats

from sgprob.errors import InputError
from sgprob.logdensity import (
    GaussianLogDensity,
    LogDensity,
    ParameterLayout,
    Reparametrized,
    check_batch_consistency,
    check_gradient,
    check_gradient_batch,
    logp_and_grad_batch,
)


def random_cov(n, rng, cond=100.0):
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return q @ np.diag(np.logspace(0, np.log10(cond), n)) @ q.T


# ---------------------------------------------------------------- ParameterLayout

def test_layout_pack_unpack_roundtrip_single_and_batch():
    lay = ParameterLayout([("G", 6), ("y", 4), ("x", 2)])
    assert lay.size == 12
    assert lay.slices == {"G": slice(0, 6), "y": slice(6, 10), "x": slice(10, 12)}
    rng = np.random.default_rng(0)
    theta = rng.standard_normal(12)
    parts = lay.unpack(theta)
    assert list(parts) == ["G", "y", "x"]
    np.testing.assert_array_equal(lay.pack(**parts), theta)
    batch = rng.standard_normal((3, 5, 12))
    parts = lay.unpack(batch)
    assert parts["y"].shape == (3, 5, 4)
    np.testing.assert_array_equal(lay.pack(**parts), batch)


def test_layout_pack_broadcasts_leading_shapes():
    lay = ParameterLayout([("a", 2), ("b", 1)])
    out = lay.pack(a=np.zeros((4, 2)), b=np.array([7.0]))
    assert out.shape == (4, 3)
    np.testing.assert_array_equal(out[:, 2], 7.0)


def test_layout_unpack_returns_views():
    lay = ParameterLayout([("a", 2), ("b", 3)])
    theta = np.zeros(5)
    lay.unpack(theta)["b"][:] = 1.0
    np.testing.assert_array_equal(theta, [0, 0, 1, 1, 1])


def test_layout_flat_names_and_equality():
    lay = ParameterLayout([("G", 2), ("x", 1)])
    assert lay.flat_names() == ["G[0]", "G[1]", "x[0]"]
    assert lay == ParameterLayout([("G", 2), ("x", 1)])
    assert lay != ParameterLayout([("G", 2), ("x", 2)])


@pytest.mark.parametrize("blocks", [[("a", 2), ("a", 1)], [("a", -1)], [("", 2)], [("a", 1.5)], ["ab"]])
def test_layout_rejects_bad_blocks(blocks):
    with pytest.raises(InputError):
        ParameterLayout(blocks)


def test_layout_rejects_bad_inputs():
    lay = ParameterLayout([("a", 2), ("b", 1)])
    with pytest.raises(InputError, match="last dimension 3"):
        lay.unpack(np.zeros(4))
    with pytest.raises(InputError, match="missing"):
        lay.pack(a=np.zeros(2))
    with pytest.raises(InputError, match="block 'a'"):
        lay.pack(a=np.zeros(3), b=np.zeros(1))
    with pytest.raises(InputError, match="broadcast"):
        lay.pack(a=np.zeros((2, 2)), b=np.zeros((3, 1)))


# ---------------------------------------------------------------- Gaussian reference

def test_gaussian_matches_scipy_and_is_a_logdensity():
    rng = np.random.default_rng(1)
    n = 6
    mean, cov = rng.standard_normal(n), random_cov(n, rng, cond=1e4)
    g = GaussianLogDensity(mean, cov)
    assert isinstance(g, LogDensity)
    x = rng.standard_normal((20, n)) * 3
    ref = stats.multivariate_normal(mean, cov).logpdf(x)
    np.testing.assert_allclose(g.logp_batch(x), ref, rtol=1e-10)
    assert check_batch_consistency(g, x) < 1e-10
    assert g.logp(x[0]) == pytest.approx(ref[0], rel=1e-10)


def test_gaussian_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    g = GaussianLogDensity(rng.standard_normal(5), random_cov(5, rng))
    for _ in range(3):
        assert check_gradient(g, rng.standard_normal(5) * 2) < 1e-6


def test_gaussian_samples_have_the_right_moments():
    rng = np.random.default_rng(3)
    cov = random_cov(3, rng)
    g = GaussianLogDensity(np.array([1.0, -2.0, 0.5]), cov)
    s = g.sample(200_000, rng=4)
    np.testing.assert_allclose(s.mean(0), g.mean, atol=5 * np.sqrt(np.diag(cov).max() / 200_000))
    np.testing.assert_allclose(np.cov(s.T), cov, atol=0.03 * np.abs(cov).max())


@pytest.mark.parametrize("mean,cov", [
    (np.zeros(2), np.eye(3)),
    (np.zeros((2, 2)), np.eye(2)),
    (np.zeros(2), np.array([[1.0, 2.0], [0.0, 1.0]])),
    (np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]])),
])
def test_gaussian_rejects_bad_parameters(mean, cov):
    with pytest.raises(InputError):
        GaussianLogDensity(mean, cov)


def test_gaussian_rejects_bad_shapes():
    g = GaussianLogDensity(np.zeros(3), np.eye(3))
    with pytest.raises(InputError):
        g.logp(np.zeros(2))
    with pytest.raises(InputError):
        g.logp_batch(np.zeros(3))


# ---------------------------------------------------------------- check_gradient is honest

class _WrongGradient(GaussianLogDensity):
    def logp_and_grad(self, theta):
        v, g = super().logp_and_grad(theta)
        return v, g * np.array([1.0, 1.0, 1.01])


def test_check_gradient_detects_a_one_percent_error():
    g = _WrongGradient(np.zeros(3), np.eye(3))
    assert check_gradient(g, np.array([0.3, -0.2, 1.0])) > 5e-3


# ---------------------------------------------------------------- Reparametrized

def test_affine_whitening_gives_a_standard_normal_exactly():
    # θ = m + L u with L Lᵀ = Σ: logp_u(u) = log N(m + L u; m, Σ) + log|det L| = log N(u; 0, I).
    rng = np.random.default_rng(5)
    n = 4
    mean, cov = rng.standard_normal(n), random_cov(n, rng, cond=1e3)
    base = GaussianLogDensity(mean, cov)
    rep = Reparametrized.affine(base, mean, np.linalg.cholesky(cov))
    u = rng.standard_normal((10, n))
    np.testing.assert_allclose(rep.logp_batch(u), stats.multivariate_normal(np.zeros(n)).logpdf(u), rtol=1e-10)
    np.testing.assert_allclose(rep.to_u(rep.to_theta(u)), u, atol=1e-10)
    assert check_gradient(rep, u[0]) < 1e-6
    assert check_batch_consistency(rep, u) < 1e-10
    # The batched gradient: the base has none, so logp_and_grad_batch goes point by point; the map's
    # pull-back is batched. In u the gradient of log N(u; 0, I) is −u.
    assert not hasattr(base, "logp_and_grad_batch")
    np.testing.assert_allclose(logp_and_grad_batch(rep, u)[1], -u, atol=1e-8)
    np.testing.assert_allclose(logp_and_grad_batch(base, rep.to_theta(u))[1],
                               np.array([base.logp_and_grad(t)[1] for t in rep.to_theta(u)]), rtol=1e-14)
    assert check_gradient_batch(rep, u) < 1e-12


class _Exponential:
    """Exponential(rate) on θ > 0, normalised; -inf elsewhere (a density with a constrained support)."""

    def __init__(self, rate):
        self.rate = np.asarray(rate, float)
        self.dim = self.rate.size

    def logp_batch(self, th):
        th = np.asarray(th, float)
        lp = np.sum(np.log(self.rate) - self.rate * th, axis=-1)
        return np.where(np.all(th > 0, axis=-1), lp, -np.inf)

    def logp(self, th):
        return float(self.logp_batch(np.asarray(th)[None])[0])

    def logp_and_grad(self, th):
        return self.logp(th), -self.rate * np.ones_like(th)


def test_log_transform_jacobian_on_a_known_case():
    # If θ ~ Exponential(λ) then u = log θ has density λ exp(u − λ e^u): the Jacobian term is exactly +u.
    lam = np.array([0.5, 2.0])
    rep = Reparametrized.log_transform(_Exponential(lam))
    u = np.random.default_rng(6).normal(size=(7, 2))
    expected = np.sum(np.log(lam) + u - lam * np.exp(u), axis=-1)
    np.testing.assert_allclose(rep.logp_batch(u), expected, rtol=1e-12)
    assert check_gradient(rep, u[0]) < 1e-6
    assert check_gradient_batch(rep, u) < 1e-12
    # And it integrates to one in u (a missing or wrong-signed Jacobian would not).
    grid = np.linspace(-25, 5, 60_001)
    one_d = Reparametrized.log_transform(_Exponential([1.5]))
    assert np.trapezoid(np.exp(one_d.logp_batch(grid[:, None])), grid) == pytest.approx(1.0, abs=1e-6)


def test_log_transform_with_mask_leaves_other_components():
    base = GaussianLogDensity(np.zeros(2), np.eye(2))
    rep = Reparametrized.log_transform(base, mask=[False, True])
    u = np.array([[0.3, -0.4]])
    np.testing.assert_allclose(rep.to_theta(u), [[0.3, np.exp(-0.4)]])
    np.testing.assert_allclose(rep.logp_batch(u), base.logp_batch(rep.to_theta(u)) - 0.4)
    with pytest.raises(InputError, match="positive"):
        rep.to_u(np.array([1.0, -1.0]))


def test_reparametrized_without_vjp_has_no_gradient():
    base = GaussianLogDensity(np.zeros(1), np.eye(1))
    rep = Reparametrized(base, lambda u: 2 * u, lambda t: t / 2, lambda u: np.full(np.shape(u)[:-1], np.log(2)))
    assert rep.logp(np.array([0.1])) == pytest.approx(base.logp(np.array([0.2])) + np.log(2))
    with pytest.raises(NotImplementedError):
        rep.logp_and_grad(np.array([0.1]))
    with pytest.raises(NotImplementedError):
        rep.logp_and_grad_batch(np.array([[0.1]]))


def test_affine_rejects_singular_scale():
    base = GaussianLogDensity(np.zeros(2), np.eye(2))
    with pytest.raises(InputError, match="invertible"):
        Reparametrized.affine(base, np.zeros(2), np.zeros((2, 2)))
