"""MCMC pose tracking (sgprob.inference.pose_mcmc): exact fast density, change of variables, moves,
simulation-based calibration on a small prior, and the tracker end to end (result file, diagnose, n_jobs)."""

from __future__ import annotations

from dataclasses import replace

import emcee
import numpy as np
import pytest
from scipy.stats import binom

from sgprob.densities import (
    FramePosterior,
    PosePrior,
)
from sgprob.errors import InputError
from sgprob.inference import convergence, mcmc
from sgprob.inference import map as map_backend
from sgprob.inference import pose_mcmc as pm
from sgprob.inference.coordinates import DeltaCoordinates
from sgprob.logdensity import (
    GaussianLogDensity,
    ParameterLayout,
    Reparametrized,
    check_gradient,
    check_gradient_batch,
    logp_and_grad_batch,
)
from sgprob.mocap import read_bvh
from sgprob.mocap.keypoints import KeypointKinematics
from sgprob.observations import PAPER_KEYPOINTS, simulate
from sgprob.resources_path import resource_path
from sgprob.training import train_prior

KEYPOINTS = ["LeftLeg", "RightLeg", "LeftFoot", "RightFoot", "Head_end", "LeftHand", "RightHand"]
FAST = pm.McmcConfig(min_steps=100, check_every=50, max_steps=400, n_store=50, n_summary=500)


@pytest.fixture(scope="module")
def motion():
    return read_bvh(resource_path("synthetic_golf.bvh"))


@pytest.fixture(scope="module")
def bundle(motion):
    return train_prior(motion, 0, None, 20, kind="sgplvm", latent_dim=2, rng=0)


@pytest.fixture(scope="module")
def observed(motion, bundle):
    return simulate(motion, KEYPOINTS, start=2, stop=2 + 4 * 4, step=4, layout=bundle.layout, rng=3)


@pytest.fixture(scope="module")
def frame(bundle, observed):
    """(model, posterior, MAP θ) of frame 2, after the MAP pass over frames 0-2."""
    return _frame(bundle, observed)


def _frame(bundle, observed, t=2):
    obs, _ = observed
    state = map_backend.init(bundle, obs)
    history = ()
    for i in range(t + 1):
        history = state.history
        state = map_backend.step(state, obs.uv[i], obs.confidence[i])
    posterior = map_backend.frame_posterior(state.model, obs.uv[t], obs.confidence[t], history, variance_weight=1.0)
    return state.model, posterior, state.estimate.theta


def test_fast_kinematics_with_pre_rotations_and_translations(motion):
    # A skeleton with non-identity pre-rotations (as ASF has) and a translation channel below the root.
    sk = motion.skeleton
    rng = np.random.default_rng(1)
    pre = np.linalg.qr(rng.standard_normal((len(sk.names), 3, 3)))[0]
    pre *= np.sign(np.linalg.det(pre))[:, None, None]
    arrays = dict(sk.to_arrays())
    key = next(k for k in arrays if "pre" in k)
    arrays[key] = pre
    skel = type(sk).from_arrays(arrays)
    idx = [skel.index(k) for k in KEYPOINTS]
    ch = motion.channels[:30] + 0.1 * rng.standard_normal(motion.channels[:30].shape)
    kin = KeypointKinematics(skel, idx, np.arange(skel.n_channels))
    np.testing.assert_allclose(kin.positions(ch), skel.forward(ch)[:, idx], atol=1e-12)
    positions, jac = kin.jacobian(ch)
    ref_positions, ref_jac = skel.jacobian(ch)
    np.testing.assert_allclose(positions, ref_positions[:, idx], atol=1e-12)
    np.testing.assert_allclose(jac, ref_jac[:, idx], atol=1e-12)


def test_delta_density_jacobian_and_gradient(frame):
    model, posterior, theta = frame
    dens = pm.delta_density(posterior, model.prior, model.params)
    phi = dens.to_u(theta) + 0.05 * np.random.default_rng(2).standard_normal(posterior.dim)
    # log|det dθ/dφ| against a finite-difference Jacobian of the map.
    h = 1e-6
    jac = np.stack([(dens.to_theta(phi + h * e) - dens.to_theta(phi - h * e)) / (2 * h) for e in np.eye(len(phi))],
                   axis=1)
    assert np.linalg.slogdet(jac)[1] == pytest.approx(float(dens.log_abs_det_jac(phi)), abs=1e-6)
    np.testing.assert_allclose(dens.to_u(dens.to_theta(phi)), phi, atol=1e-10)
    assert check_gradient(dens, phi) < 1e-5
    # The closed-form batched gradient (the Hamiltonian move's) equals the generic one row by row, and the
    # coordinates' batched pull-back their single-point one.
    phis = phi + 0.3 * np.random.default_rng(4).standard_normal((6, len(phi)))
    assert check_gradient_batch(dens, phis) < 1e-10
    g = np.random.default_rng(5).standard_normal(phis.shape)
    coords = DeltaCoordinates(model.prior, model.params)
    # (The prior's batched prediction differs from its single-point one at round-off, ~1e-11.)
    np.testing.assert_allclose(coords.vjp(phis, g), [coords.vjp(p, gi) for p, gi in zip(phis, g)], rtol=1e-9,
                               atol=1e-10)
    # In φ the eq.-5 prior is exactly -|δ|²/2 - |x|²/2 (up to a constant).
    pp = PosePrior(model.prior, model.params, 1.0)
    prior_phi = pm.delta_density(FramePosterior([pp]), model.prior, model.params)
    sl = model.params.slices
    rng = np.random.default_rng(3)
    phis = phi + rng.standard_normal((5, len(phi)))
    want = -0.5 * (np.sum(phis[:, sl["y"]] ** 2, 1) + np.sum(phis[:, sl["x"]] ** 2, 1))
    got = prior_phi.logp_batch(phis)
    np.testing.assert_allclose(got - got[0], want - want[0], atol=1e-9)
    # The closed-form batched value equals the generic change of variables (θ(φ) through every component),
    # for the sampled posterior and with other variance and prior weights.
    for v, w in ((1.0, 1.0), (0.5, 1.0), (0.3, 0.4), (1.0, 0.0)):
        components = [PosePrior(model.prior, model.params, v) if isinstance(c, PosePrior) else c
                      for c in posterior.components]
        frame_v = FramePosterior(components, prior_weight=w)
        closed = pm.delta_density(frame_v, model.prior, model.params)
        generic = Reparametrized(frame_v, closed.forward, closed.inverse, closed.log_abs_det_jac)
        assert type(closed) is not Reparametrized
        np.testing.assert_allclose(closed.logp_batch(phis), generic.logp_batch(phis), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(closed.logp_batch(phis[:1])[0], closed.logp(phis[0]), rtol=1e-12, atol=1e-9)
        assert check_gradient_batch(closed, phis) < 1e-9
    # An empty batch gives empty values and gradients, not an error.
    value, grad = logp_and_grad_batch(closed, phis[:0])
    assert value.shape == (0,) and grad.shape == (0, len(phi)) and closed.logp_batch(phis[:0]).shape == (0,)


@pytest.mark.parametrize("local_move", ["random_walk", "hamiltonian"])
def test_sample_frame_recovers_a_gaussian(local_move):
    rng = np.random.default_rng(4)
    A = rng.standard_normal((6, 6))
    target = GaussianLogDensity(np.arange(6.0), A @ A.T + 0.1 * np.eye(6))
    config = pm.McmcConfig(n_walkers=32, local_move=local_move,
                           independence_weight=0.5 if local_move == "hamiltonian" else 0.9)
    fs = pm.sample_frame(target, np.arange(6.0) + 0.3, config=config, rng=5)
    assert fs.converged and fs.n_steps >= 50 * fs.tau.max()
    se = np.sqrt(np.diag(target.cov) / fs.ess)
    assert np.all(np.abs(fs.theta.mean(0) - target.mean) < 5 * se)
    np.testing.assert_allclose(np.cov(fs.theta.T), target.cov, atol=0.1 * np.abs(target.cov).max())


class _StudentT:
    """Multivariate t (ν = 8) in 6-D: its covariance ν/(ν−2) Σ is (ν+6)/(ν−2) = 2.3 times the Laplace fit's at the
    mode, ν/(ν+6) Σ - the sampler's first whitening is too narrow, as on the hard CMU golf frames."""

    dim, df = 6, 8.0

    def __init__(self):
        A = np.random.default_rng(7).standard_normal((6, 6))
        self.mean, self.shape = np.linspace(-1, 1, 6), A @ A.T / 6 + 0.2 * np.eye(6)
        self.cov = self.df / (self.df - 2) * self.shape
        self._precision = np.linalg.inv(self.shape)

    def logp_and_grad_batch(self, thetas):
        d = np.atleast_2d(thetas) - self.mean
        pd = d @ self._precision
        q = np.sum(pd * d, axis=1)
        return -0.5 * (self.df + self.dim) * np.log1p(q / self.df), -(self.df + self.dim) / (self.df + q)[:, None] * pd

    def logp_batch(self, thetas):
        return self.logp_and_grad_batch(thetas)[0]

    def logp(self, theta):
        return float(self.logp_batch(theta)[0])

    def logp_and_grad(self, theta):
        value, grad = self.logp_and_grad_batch(theta)
        return float(value[0]), grad[0]


@pytest.mark.parametrize("metric_steps", [0, 50])
def test_sample_frame_recovers_a_target_wider_than_its_laplace_fit(metric_steps):
    """With and without the warm-up's metric the Hamiltonian sampler recovers the t's mean and covariance;
    with it, the coordinates the run samples in are the warm-up draws' (not the Laplace fit's), so its draws
    there are near-standard where the Laplace whitening's are 2.3 times too wide."""
    target = _StudentT()
    assert check_gradient(target, target.mean + 0.4) < 1e-6
    config = pm.McmcConfig(hmc_metric_steps=metric_steps)
    fs = pm.sample_frame(target, target.mean + 0.3, config=config, rng=2, keep_result=True)
    assert fs.converged
    se = np.sqrt(np.diag(target.cov) / fs.ess)
    assert np.all(np.abs(fs.theta.mean(0) - target.mean) < 5 * se)
    np.testing.assert_allclose(np.cov(fs.theta.T), target.cov, atol=0.15 * np.abs(target.cov).max())
    np.testing.assert_allclose(fs.mode, target.mean, atol=1e-4)
    spread = np.linalg.eigvalsh(np.cov(fs.result.samples.T)).mean()
    assert (0.6 < spread < 1.5) if metric_steps else (1.8 < spread < 2.9), spread


def test_sample_frame_rewarms_a_slow_run_and_keeps_the_target():
    """A run whose τ at a check exceeds ``rewarm_tau`` restarts in coordinates its own draws whiten (here every
    run does: the limit is below any τ); the steps it spent count against ``max_steps``, and the restarted run
    still recovers the target."""
    target = _StudentT()
    config = pm.McmcConfig(rewarm_tau=0.5, rewarm_rounds=1, max_steps=3000)
    fs = pm.sample_frame(target, target.mean + 0.3, config=config, rng=2)
    assert fs.rewarmed == 1 and fs.converged and fs.n_steps <= 3000 - config.min_steps
    se = np.sqrt(np.diag(target.cov) / fs.ess)
    assert np.all(np.abs(fs.theta.mean(0) - target.mean) < 5 * se)
    np.testing.assert_allclose(np.cov(fs.theta.T), target.cov, atol=0.15 * np.abs(target.cov).max())
    plain = pm.sample_frame(target, target.mean + 0.3, config=replace(config, rewarm_rounds=0), rng=2)
    assert plain.rewarmed == 0
    # Without a warm-up metric (random-walk local moves) there is nothing to re-warm.
    assert pm.sample_frame(target, target.mean + 0.3, rng=2, config=replace(
        config, local_move="random_walk", max_steps=400)).rewarmed == 0


def test_sample_frame_extends_a_run_short_of_min_ess():
    target = GaussianLogDensity(np.zeros(3), np.eye(3))
    config = pm.McmcConfig(n_walkers=8, min_steps=100, max_steps=100, check_every=50, min_ess=2000, ess_extension=3)
    fs = pm.sample_frame(target, np.full(3, 0.1), config=config, rng=0)
    assert 100 < fs.n_steps <= 400 and not fs.converged
    assert pm.sample_frame(target, np.full(3, 0.1), config=replace(config, min_ess=0), rng=0).n_steps == 100
    with pytest.raises(InputError):
        pm.McmcConfig(min_ess=-1)


def test_independence_move_density_and_block_evaluation():
    move = pm.StudentIndependenceMove(df=5.0, scale=2.0, block_steps=7)
    u = np.random.default_rng(0).standard_normal((4, 3))
    # ln q(u) up to a constant for the t density, computed independently.
    np.testing.assert_allclose(move.log_q(u), -0.5 * (5 + 3) * np.log(1 + np.sum(u * u, -1) / (5 * 4.0)))
    calls = []
    target = GaussianLogDensity(np.zeros(3), np.eye(3))

    def log_prob(batch):
        calls.append(len(batch))
        return target.logp_batch(batch)

    sampler = emcee.EnsembleSampler(8, 3, log_prob, moves=[move], vectorize=True)
    sampler.run_mcmc(np.random.default_rng(1).standard_normal((8, 3)), 20)
    # One call for the start, then one batch of 7 steps x 8 walkers per 7 steps.
    assert calls == [8] + [56] * 3
    with pytest.raises(InputError):
        pm.StudentIndependenceMove(df=0)
    with pytest.raises(InputError):
        pm.StudentIndependenceMove(block_steps=0)


def test_independence_move_mixed_with_a_local_move_keeps_the_target():
    # The move caches ln q at the walkers and recomputes it only where another move has moved them: with
    # an off-centre proposal, a stale ln q after the random-walk steps would bias the chain.
    target = GaussianLogDensity(np.zeros(3), np.eye(3))
    move = pm.StudentIndependenceMove(df=5.0, scale=1.5, components=[(np.array([1.5, 0.0, 0.0]), np.eye(3), 0.0)])
    state = mcmc.init(target, np.zeros(3), scale=1.0, n_walkers=16, rng=2)
    result = mcmc.run(state, target, min_steps=4000, max_steps=4000, moves=[(move, 0.5),
                      (emcee.moves.GaussianMove(0.6), 0.5)])
    se = 1.0 / np.sqrt(result.ess)
    assert np.all(np.abs(result.samples.mean(0)) < 4 * se)
    np.testing.assert_allclose(result.samples.var(0), 1.0, atol=0.08)


def test_mixture_proposal_density_and_draws():
    """ln q of a two-component t mixture equals scipy's mixture density up to one constant, and the
    draws have the mixture's mean and covariance."""
    from scipy.special import logsumexp
    from scipy.stats import multivariate_t

    rng = np.random.default_rng(7)
    df, scale = 6.0, 1.3
    B2 = np.array([[0.5, 0.2, 0.0], [0.0, 0.8, 0.1], [0.0, 0.0, 0.4]])
    components = [(np.zeros(3), np.eye(3), 0.0), (np.array([3.0, -1.0, 2.0]), B2, np.log(3.0))]
    move = pm.StudentIndependenceMove(df, scale, components=components)
    pis = np.array([0.25, 0.75])
    u = rng.standard_normal((50, 3)) * 2
    want = logsumexp([np.log(pi) + multivariate_t(a, scale ** 2 * b @ b.T, df=df).logpdf(u)
                      for pi, (a, b, _) in zip(pis, components)], axis=0)
    diff = move.log_q(u) - want
    np.testing.assert_allclose(diff, diff[0], atol=1e-10)
    draws = move.draw(rng, 200_000, 3)
    means = np.array([a for a, _, _ in components])
    covs = [df / (df - 2) * scale ** 2 * b @ b.T for _, b, _ in components]
    mean = pis @ means
    cov = sum(pi * (c + np.outer(m, m)) for pi, c, m in zip(pis, covs, means)) - np.outer(mean, mean)
    np.testing.assert_allclose(draws.mean(0), mean, atol=0.02)
    np.testing.assert_allclose(np.cov(draws.T), cov, atol=0.05)
    with pytest.raises(InputError):
        pm.StudentIndependenceMove(components=[(np.zeros(3), np.zeros((3, 3)), 0.0)])
    with pytest.raises(InputError):
        pm.StudentIndependenceMove(components=[])
    with pytest.raises(InputError):
        move.log_q(np.zeros((2, 4)))


class _TwoModes:
    """A mixture of two Gaussians in 4-D, weights 0.3 / 0.7, modes 4-6 standard deviations apart: a
    t proposal on the minor mode puts a few per cent of its draws in the major mode's basin."""

    dim = 4
    weights = np.array([0.3, 0.7])
    means = np.array([[0.0, 0.0, 0.0, 0.0], [3.6, 0.5, -1.0, 0.0]])
    sds = np.array([[1.0, 0.5, 0.7, 1.2], [0.6, 0.6, 1.0, 0.8]])

    def logp_batch(self, thetas):
        t = np.atleast_2d(thetas)
        z = (t[:, None, :] - self.means) / self.sds
        from scipy.special import logsumexp
        return logsumexp(np.log(self.weights) - np.log(self.sds).sum(1) - 0.5 * np.sum(z * z, axis=-1), axis=1)

    def logp(self, theta):
        return float(self.logp_batch(theta)[0])

    def logp_and_grad_batch(self, thetas):
        from scipy.special import logsumexp
        t = np.atleast_2d(thetas)
        z = (t[:, None, :] - self.means) / self.sds
        log_terms = np.log(self.weights) - np.log(self.sds).sum(1) - 0.5 * np.sum(z * z, axis=-1)
        value = logsumexp(log_terms, axis=1)
        responsibility = np.exp(log_terms - value[:, None])
        return value, -np.einsum("bk,bkn->bn", responsibility, z / self.sds)

    def logp_and_grad(self, theta):
        value, grad = self.logp_and_grad_batch(theta)
        return float(value[0]), grad[0]


def test_mixture_proposal_finds_the_second_mode_and_samples_both():
    """Started at the minor mode, :func:`mixture_proposal` adds a component at the other one, with the
    Laplace-evidence weight, and sampling with it recovers the mode weights (0.3 / 0.7) and the major
    mode's mean."""
    target = _TwoModes()
    assert check_gradient(target, target.means[1] + 0.3) < 1e-6
    fs = pm.sample_frame(target, target.means[0] + 0.2, config=pm.McmcConfig(n_walkers=16), rng=3)
    in_major = np.mean(fs.theta[:, 0] > 1.8)
    se = np.sqrt(0.21 / np.min(fs.ess))
    assert abs(in_major - 0.7) < 5 * se
    np.testing.assert_allclose(fs.theta[fs.theta[:, 0] > 1.8].mean(0), target.means[1], atol=0.15)

    from sgprob.logdensity import Reparametrized

    center = target.means[0]
    _, scale = pm.laplace(target, center)
    white = Reparametrized.affine(target, center, scale)

    def refine(phi):
        from scipy.optimize import minimize
        return minimize(lambda t: -target.logp(t), phi, method="BFGS").x

    components, u, log_w = pm.mixture_proposal(target, white, scale, pm.McmcConfig(), np.random.default_rng(0),
                                               refine)
    assert len(components) == 2 and np.all(np.isfinite(log_w)) and u.shape == (1024, 4)
    np.testing.assert_allclose(white.to_theta(components[1][0]), target.means[1], atol=1e-3)
    # Laplace evidence of each mode ≈ its weight (the modes are Gaussian and barely overlap).
    np.testing.assert_allclose(components[1][2] - components[0][2], np.log(0.7 / 0.3), atol=0.02)


class _FarModes(_TwoModes):
    """The same mixture with the major mode 40 standard deviations away: no draw of a t proposal on the
    minor mode comes near it."""

    means = np.array([[0.0, 0.0, 0.0, 0.0], [24.0, 0.5, -1.0, 0.0]])


def test_mixture_proposal_searches_from_candidates_for_modes_its_rounds_cannot_reach():
    from scipy.optimize import minimize

    from sgprob.logdensity import Reparametrized

    target = _FarModes()
    center = target.means[0]
    _, scale = pm.laplace(target, center)
    white = Reparametrized.affine(target, center, scale)

    def refine(phi):
        return minimize(lambda t: -target.logp(t), phi, method="BFGS").x

    alone, _, _ = pm.mixture_proposal(target, white, scale, pm.McmcConfig(), np.random.default_rng(0), refine)
    assert len(alone) == 1
    # Candidates: one in the minor mode's basin (its mode is there already), one near the major mode, one far off.
    candidates = np.array([[0.5, 0.0, 0.0, 0.0], [22.0, 0.0, 0.0, 0.0], [-60.0, 0.0, 0.0, 0.0]])
    config = pm.McmcConfig(latent_modes=1)
    components, _, log_w = pm.mixture_proposal(target, white, scale, config, np.random.default_rng(0), refine,
                                               candidates)
    assert len(components) == 2 and np.all(np.isfinite(log_w))
    np.testing.assert_allclose(white.to_theta(components[1][0]), target.means[1], atol=1e-3)
    np.testing.assert_allclose(components[1][2] - components[0][2], np.log(0.7 / 0.3), atol=0.02)
    # Off by default: the same candidates are not searched.
    default, _, _ = pm.mixture_proposal(target, white, scale, pm.McmcConfig(), np.random.default_rng(0), refine,
                                        candidates)
    assert len(default) == 1
    with pytest.raises(InputError, match="latent_modes"):
        pm.McmcConfig(latent_modes=-1)


def test_latent_candidates(frame):
    model = frame[0]
    phi = np.arange(model.params.size, dtype=float)
    out = pm.latent_candidates(phi, model.prior, model.params, np.random.default_rng(0), n_draws=5)
    sl = model.params.slices
    assert out.shape == (len(model.prior.X) + 5, model.params.size)
    np.testing.assert_array_equal(out[: len(model.prior.X), sl["x"]], model.prior.X)
    assert np.all(out[:, sl["y"]] == 0) and np.all(out[:, sl["G"]] == phi[sl["G"]])


@pytest.mark.parametrize("moves", ["independence", "mixture"])
def test_independence_move_samples_a_gaussian(moves):
    """The move alone (proposal twice as wide as the target, heavy-tailed) and mixed with the
    random-walk move leave a Gaussian invariant: mean and covariance within Monte Carlo error."""
    rng = np.random.default_rng(2)
    A = rng.standard_normal((3, 3))
    target = GaussianLogDensity(np.array([0.5, -0.3, 0.2]), 0.25 * (A @ A.T / 3 + np.eye(3)))
    config = pm.McmcConfig(local_move="random_walk", latent_weight=0.0,
                           independence_weight=1.0 if moves == "independence" else 0.7,
                           proposal_df=5.0, proposal_scale=2.0)
    state = mcmc.init(target, np.zeros(3), scale=0.5, n_walkers=8, rng=3)
    res = mcmc.run(state, target, min_steps=500, max_steps=20000, moves=pm._moves(config, target, 8))
    assert res.converged
    se = np.sqrt(np.diag(target.cov) / res.ess)
    assert np.all(np.abs(res.samples.mean(0) - target.mean) < 5 * se)
    np.testing.assert_allclose(np.cov(res.samples.T), target.cov, atol=0.1 * np.abs(target.cov).max())


class _CurvedTarget:
    """``N(x; 0, 1) · N(y; f(x), σ²(x)/W²) · N(y; 0.5, 0.3²)`` over θ = (y, x) (the last factor an
    "image" term on y), f and σ² both changing with x, and its moments by quadrature; ``phi_density()``
    is the same in φ = [δ, x], y = f(x) + σ(x)/W δ, as :func:`pose_mcmc.delta_density` builds it."""

    dim = 2
    W = 2.0

    @staticmethod
    def predict(x):
        return np.sin(2 * x), 0.05 + x ** 2

    def logp_batch(self, thetas):
        y, x = np.atleast_2d(thetas).T
        f, v = self.predict(x)
        return -0.5 * x ** 2 - 0.5 * self.W ** 2 * (y - f) ** 2 / v - 0.5 * np.log(v) - 0.5 * ((y - 0.5) / 0.3) ** 2

    def logp(self, theta):
        return float(self.logp_batch(theta)[0])

    def phi_density(self):
        from sgprob.logdensity import Reparametrized

        def forward(phi):
            f, v = self.predict(phi[..., 1])
            return np.stack([f + np.sqrt(v) / self.W * phi[..., 0], phi[..., 1]], axis=-1)

        def inverse(theta):
            f, v = self.predict(theta[..., 1])
            return np.stack([self.W * (theta[..., 0] - f) / np.sqrt(v), theta[..., 1]], axis=-1)

        return Reparametrized(self, forward, inverse, lambda phi: np.log(np.sqrt(self.predict(phi[..., 1])[1]) / self.W))

    def moments(self):
        y, x = np.meshgrid(np.linspace(-3, 3, 1201), np.linspace(-5, 5, 2001), indexing="ij")
        pts = np.stack([y.ravel(), x.ravel()], axis=1)
        log = self.logp_batch(pts)
        w = np.exp(log - log.max())
        mean = w @ pts / w.sum()
        return mean, ((pts - mean).T * w) @ (pts - mean) / w.sum()


def test_latent_prior_moves_ratio_and_invariance():
    """Where x is N(0, I) and independent of the rest, redrawing it from N(0, I) with δ kept is always
    accepted (the proposal factor cancels the prior exactly). On a curved 1-D pose model both variants
    (δ kept, y kept - the latter with the Jacobian of σ(x)), each with a random walk, in whitened
    coordinates as the sampler uses them, recover the quadrature moments of θ = (y, x)."""
    from sgprob.logdensity import Reparametrized

    independent = GaussianLogDensity(np.zeros(4), np.diag([0.3, 2.0, 1.0, 1.0]))
    identity = Reparametrized.affine(independent, np.zeros(4), np.ones(4))
    state = mcmc.init(identity, np.zeros(4), scale=1.0, n_walkers=8, rng=0)
    _, chain, _ = mcmc.step(state, identity, 50, moves=[pm.LatentPriorMove(identity, slice(2, 4))])
    assert np.all(np.diff(chain[:, :, 2:], axis=0) != 0) and np.all(np.diff(chain[:, :, :2], axis=0) == 0)

    target = _CurvedTarget()
    mean, cov = target.moments()
    phi_density = target.phi_density()
    white = Reparametrized.affine(phi_density, np.array([0.1, 0.2]), np.array([[0.9, 0.1], [0.0, 1.2]]))
    for keep_pose in (False, True):
        move = pm.LatentPriorMove(white, slice(1, 2), phi_density if keep_pose else None)
        state = mcmc.init(white, np.zeros(2), scale=0.5, n_walkers=8, rng=3)
        res = mcmc.run(state, white, min_steps=2000, max_steps=40000,
                       moves=[(move, 0.5), (emcee.moves.GaussianMove(0.5), 0.5)])
        assert res.converged
        draws = phi_density.to_theta(white.to_theta(res.samples))
        se = np.sqrt(np.diag(cov) / res.ess.min())
        assert np.all(np.abs(draws.mean(0) - mean) < 5 * se), (keep_pose, draws.mean(0), mean)
        np.testing.assert_allclose(np.cov(draws.T), cov, atol=0.1 * np.abs(cov).max())
    with pytest.raises(InputError):
        pm.McmcConfig(independence_weight=0.8, latent_weight=0.3)
    with pytest.raises(InputError, match="local_move"):
        pm.McmcConfig(local_move="leapfrog")
    for bad in ({"hmc_step_size": 0.0}, {"hmc_leapfrog": 0}, {"hmc_warmup": -1}, {"hmc_target_accept": 1.0},
                {"hmc_metric_steps": -1}, {"hmc_metric_shrinkage": 0.0}, {"hmc_metric_shrinkage": 1.5}, {"rewarm_tau": 0.0},
                {"rewarm_rounds": -1}):
        with pytest.raises(InputError, match="hmc_|rewarm_"):
            pm.McmcConfig(local_move="hamiltonian", **bad)


def test_training_latent_prior_gradient_and_exact_sampler():
    params = ParameterLayout([("G", 6), ("y", 3), ("x", 2)])
    centers = np.array([[0.5, -1.0], [1.5, 0.3], [-0.8, 0.8]])
    kde = pm.TrainingLatentPrior(params, centers, 0.4)
    assert check_gradient(kde, np.random.default_rng(0).standard_normal(11)) < 1e-6
    assert check_gradient_batch(kde, np.random.default_rng(2).standard_normal((5, 11))) < 1e-10
    # Draws of N(0, I) · kernel density against its moments by quadrature on a grid.
    draws = kde.sample(40000, np.random.default_rng(1))
    g = np.linspace(-4, 4, 401)
    grid = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    thetas = np.zeros((len(grid), 11))
    thetas[:, 9:] = grid
    w = np.exp(kde.logp_batch(thetas) - 0.5 * np.sum(grid ** 2, 1))
    mean = w @ grid / w.sum()
    cov = ((grid - mean).T * w) @ (grid - mean) / w.sum()
    np.testing.assert_allclose(draws.mean(0), mean, atol=4 * np.sqrt(cov.diagonal().max() / len(draws)))
    np.testing.assert_allclose(np.cov(draws.T), cov, atol=0.02)
    with pytest.raises(InputError):
        pm.TrainingLatentPrior(params, np.zeros((3, 3)), 0.4)
    with pytest.raises(InputError):
        pm.TrainingLatentPrior(params, centers, 0.0)


def test_gaussian_block_prior_gradient():
    params = ParameterLayout([("G", 6), ("y", 3), ("x", 2)])
    gp = pm.GaussianBlockPrior(params, "G", np.arange(6.0), 0.5)
    assert check_gradient(gp, np.random.default_rng(0).standard_normal(11)) < 1e-6
    assert check_gradient_batch(gp, np.random.default_rng(2).standard_normal((5, 11))) < 1e-10
    with pytest.raises(InputError):
        pm.GaussianBlockPrior(params, "z", 0.0, 1.0)
    with pytest.raises(InputError):
        pm.GaussianBlockPrior(params, "G", 0.0, -1.0)


@pytest.fixture(scope="module")
def pca_bundle(motion):
    return train_prior(motion, 0, None, 20, kind="pca", latent_dim=2, rng=0)


@pytest.mark.parametrize("case", ["pca", "sgplvm-training"])
def test_simulation_based_calibration(case, pca_bundle, bundle):
    """Coverage of nominal 90 % intervals and uniform ranks, on the exact generative model.

    On the PPCA prior, whose latent posterior is unimodal, the test is about the sampler, the
    likelihood, the prior and the change of variables. On the SGPLVM with the latent density restricted
    to the training latents (``latent="training"``, the regime of tracking), it is also about the
    latent moves between modes. (The SGPLVM with eq. 5's N(0, I) latent, whose draws are mostly wild
    poses far from the training data, is miscalibrated in x with the default sampler and close to calibrated
    with the opt-in latent mode search: benchmark and docs/uncertainty.md.)

    N draws: the number of covered draws of one quantity is Binomial(N, 0.9) when the sampler is
    right; the band is its central 99.8 % interval (Bonferroni over the quantities checked gives a
    family-wise false alarm rate of a few per cent), i.e. 0.73-1.0 for N = 30 - wide, but a sampler
    that ignores the prior or the noise (coverage ~0.3-0.6 here) fails it. The full >= 200-draw
    version is benchmarks/bench_mcmc_tracking.py.
    """
    n = 30
    # max_steps = 600 (instead of 5000) keeps the test short; 32 walkers (instead of 16) keep the τ-based
    # ESS of such a truncated run above 200 (the default run lasts 50 τ steps: ESS ≈ 16 · 50 ≈ 800) - on all
    # but about one draw in 70: with the PPCA, runs 11-15 had 0-1 draws each whose walkers had not left the
    # start in 600 steps (acceptance 2-11 %, τ undefined), whichever draws a round-off change of the code
    # moved there. What is held is that R̂ reports them. The bulk ESS, comparing the walkers, is lower on
    # some draws (PPCA: ~100 on a few): only its median is held.
    cal = pm.calibrate(pca_bundle if case == "pca" else bundle, KEYPOINTS, n, rng=11, n_jobs=2,
                       joints=["Head_end", "LeftHand"], latent="isotropic" if case == "pca" else "training",
                       config=pm.McmcConfig(min_steps=100, check_every=50, max_steps=600, n_walkers=32))
    lo, hi = binom.ppf(0.001, n, 0.9) / n, binom.ppf(0.999, n, 0.9) / n
    cov = cal.coverage()
    assert np.all((cov >= lo) & (cov <= hi)), dict(zip(cal.names, cov))
    # Pooled over quantities the coverage is much tighter than per quantity.
    assert 0.80 <= cal.inside.mean() <= 0.98
    p = cal.rank_pvalues(bins=5)
    assert np.all(p > 0.01 / len(p)), dict(zip(cal.names, p))
    unmixed = ~(cal.ess > 200)
    assert unmixed.sum() <= 1 and np.all(cal.rhat[unmixed] > convergence.UNMIXED_RHAT), (cal.ess, cal.rhat)
    assert cal.ess_bulk.shape == cal.rhat.shape == (n,) and np.median(cal.ess_bulk) > 200


@pytest.mark.parametrize("latent", ["isotropic", "training"])
def test_calibration_problem_draws_from_its_own_posterior(bundle, latent, monkeypatch):
    """Without a sampler: the truths of ``calibration_problem`` come from the model its posterior is, by the
    score and information identities at the truth, ``E[∇ log p] = 0`` and ``E[(∂_i log p)² + ∂²_i log p] = 0``
    over draws (the second catches a wrong noise scale, which the first does not). A pose noise 1.5x too wide in
    the generator fails the same criterion."""
    setup = pm.calibration_setup(bundle, KEYPOINTS, latent=latent)

    def identities(n_draws=300, h=1e-5):
        rng = np.random.default_rng(5)
        score, info = [], []
        for _ in range(n_draws):
            truth, posterior = pm.calibration_problem(setup, rng)
            dim = truth.size
            _, grad = posterior.logp_and_grad_batch(np.vstack([truth, truth + h * np.eye(dim), truth - h * np.eye(dim)]))
            score.append(grad[0])
            terms = grad[0] ** 2 + (grad[1:dim + 1].diagonal() - grad[dim + 1:].diagonal()) / (2 * h)
            info.append(np.append(terms, terms.sum()))        # per coordinate, and their sum (the trace)
        z = [np.mean(a, axis=0) / (np.std(a, axis=0) / np.sqrt(n_draws)) for a in (np.array(score), np.array(info))]
        # 2 dim + 1 statistics, each ~N(0, 1) when the identities hold: 4.5 sd is a false alarm rate < 1e-3 for all.
        return max(np.abs(z[0]).max(), np.abs(z[1]).max())

    assert identities() < 4.5
    sample_pose = type(setup.prior).sample_pose
    monkeypatch.setattr(type(setup.prior), "sample_pose",
                        lambda self, x, rng=None: self.predict(x)[0] + 1.5 * (sample_pose(self, x, rng) - self.predict(x)[0]))
    assert identities() > 4.5


def test_track_end_to_end(bundle, observed, tmp_path):
    from sgprob.diagnostics import diagnose
    from sgprob.results import evaluate, load_result
    from sgprob.tracking import track

    obs, truth = observed
    result = track(bundle, obs, backend="mcmc", rng=0)
    T, J = obs.uv.shape[0], len(bundle.skeleton.names)
    assert result.backend == "mcmc" and result.joints3d.shape == (T, J, 3)
    assert np.all(result.joints3d_q05 <= result.joints3d) and np.all(result.joints3d <= result.joints3d_q95)
    ex = result.extras
    assert ex["samples3d"].shape == (T, 200, J, 3) and ex["samples_latent"].shape == (T, 200, 2)
    for key in ("ess", "ess_bulk", "ess_tail", "rhat", "acceptance", "autocorr_time"):
        assert ex[key].shape == (T,) and np.all(np.isfinite(ex[key]))
    # Every frame's walkers agree (R̂, bulk ESS) and its τ-based ESS is >= 200. Frame 0 (no dynamics) is far from
    # Gaussian: its τ (~66 steps with the default moves of 2026-12-24, ~190 with the random walk before) makes its
    # run ~3000 steps long, and its final τ estimate can say it stopped short; frames 1-3 converge in a few
    # hundred steps. A frame's chain stops once it is 50 τ long, or at max_steps, flagged as not converged (as
    # is a run whose final τ estimate says it stopped short): the result says when the τ rule was not met.
    assert np.all(ex["ess"] >= 200) and np.all(ex["ess_bulk"] >= 200) and np.all(ex["rhat"] < 1.1), \
        (ex["ess"], ex["ess_bulk"], ex["rhat"])
    conv, steps, tau = ex["converged"], ex["n_steps"], ex["autocorr_time"]
    assert np.all(conv[1:]) and np.all(steps[conv] >= 50 * tau[conv]) and steps[0] > steps[1:].max()
    assert np.all((steps[~conv] == pm.McmcConfig().max_steps) | (steps[~conv] <= 50 * tau[~conv]))
    path = result.save(tmp_path / "r.npz")
    again = load_result(path)
    np.testing.assert_array_equal(again.extras["samples3d"], ex["samples3d"])
    metrics = evaluate(truth, again)
    assert metrics["mpjpe_mm"] < 150 and 0.0 <= metrics["coverage_90"] <= 1.0
    summary = diagnose(path, tmp_path / "diag", truth=truth)
    assert "ess.png" in summary["files"] and "corner_latent.png" in summary["files"]


def test_default_moves_mix_a_golf_frame_the_random_walk_does_not(cmu_dir):
    """CMU golf frame 14 of benchmarks/bench_mcmc_tracking.py's sequence (the SGPLVM of 35 swing poses, the
    paper's 7 golf keypoints, MAP history), with that benchmark's generator for the frame: the random-walk local
    move with the independence move (the default before 2026-12-24) leaves the walkers apart after their 5000
    steps (R̂ above 1.1 - 1.44 with the compiled image term of 2026-12-24 -, bulk ESS under 100, not converged:
    the posterior is curved far from the Laplace fit); the default moves (Hamiltonian, with the warm-up's
    metric) mix them (R̂ < 1.1, bulk ESS >= 200), converged, and so does the Hamiltonian move without the
    metric. On the synthetic swing's frames 0 and 2 the Hamiltonian move without the metric did not do better
    (docs/uncertainty.md): this is one measured case."""
    motion = read_bvh(cmu_dir / "golf" / "cmuGolf.bvh")
    golf = train_prior(motion, 80, 400, 35, kind="sgplvm", latent_dim=2, rng=0)
    obs, _ = simulate(motion, PAPER_KEYPOINTS["golf"], start=82, stop=402, step=4, layout=golf.layout, rng=1)
    t = 14
    model, posterior, theta = _frame(golf, (obs, None), t=t)
    configs = {"random_walk": pm.McmcConfig(local_move="random_walk", independence_weight=0.9, min_steps=200),
               "hamiltonian": pm.McmcConfig(hmc_metric_steps=0), "default": pm.McmcConfig()}
    runs = {}
    for name, config in configs.items():
        rng = mcmc.spawn_generators(np.random.default_rng(0), 80)[t]
        runs[name] = pm.sample_frame(posterior, theta, model.prior, model.params, config, rng)
    walk = runs["random_walk"]
    assert walk.rhat.max() > convergence.UNMIXED_RHAT and walk.ess_bulk.min() < 100 and not walk.converged, \
        (walk.rhat.max(), walk.ess_bulk.min())
    for name in ("hamiltonian", "default"):
        fs = runs[name]
        assert fs.rhat.max() < 1.1 and fs.ess_bulk.min() >= 200 and fs.converged, (name, fs.rhat.max(),
                                                                                  fs.ess_bulk.min())


def test_n_jobs_does_not_change_the_result(bundle, observed):
    obs, _ = observed
    short = type(obs)(obs.fps, obs.image_size, obs.camera, obs.keypoints, obs.uv[1:3], obs.confidence[1:3],
                      obs.init)
    by_map = replace(FAST, history="map")           # the history whose frames are independent, hence parallel
    one = pm.track(bundle, short, rng=7, n_jobs=1, config=by_map)
    two = pm.track(bundle, short, rng=7, n_jobs=2, config=by_map)
    np.testing.assert_array_equal(one.joints3d, two.joints3d)
    np.testing.assert_array_equal(one.extras["samples3d"], two.extras["samples3d"])


def test_gaussian_history_track(bundle, observed):
    """Frame 0 (no dynamics) is the same in both modes; later frames, conditioned on a Gaussian history
    instead of the MAP estimates, carry the history's uncertainty: wider intervals."""
    obs, truth = observed
    by_map = pm.track(bundle, obs, rng=3, config=replace(FAST, history="map"))
    gaussian = pm.track(bundle, obs, rng=3, config=FAST)
    np.testing.assert_array_equal(gaussian.joints3d[0], by_map.joints3d[0])
    assert np.all(np.isfinite(gaussian.joints3d_q05)) and np.all(gaussian.joints3d_q05 <= gaussian.joints3d_q95)
    width = {name: float(np.mean(r.joints3d_q95[1:] - r.joints3d_q05[1:])) for name, r in
             (("map", by_map), ("gaussian", gaussian))}
    assert width["gaussian"] > width["map"], width
    err = np.linalg.norm(gaussian.joints3d - truth.joints3d, axis=-1).mean() * 1000
    assert err < 150
    with pytest.raises(InputError):
        pm.McmcConfig(history="smoothed")


@pytest.mark.parametrize("history", ["gaussian", "map"])
@pytest.mark.parametrize("visible", [0, 1])
def test_a_first_frame_with_too_few_keypoints_has_its_root_around_init(bundle, observed, history, visible):
    """Frame 0 with no or one keypoint: little but the root prior around ``init`` (``init_sigma_G``) places the
    root - before, the root's posterior was improper or nearly so and the chain wandered 10^7 m (none visible;
    the Gaussian history then failed on a covariance that was not positive definite) or kilometres (one
    visible) away. With none visible the root's posterior is that Gaussian."""
    obs, truth = observed
    confidence = obs.confidence.copy()
    confidence[0, visible:] = 0.0
    blind = replace(obs, confidence=confidence)
    result = pm.track(bundle, blind, rng=1, config=replace(FAST, history=history))
    assert list(result.extras["missing_frames"]) == ([0] if visible == 0 else [])
    root_init = np.asarray(blind.init.root_position)
    sd = FAST.init_sigma_G[0]
    np.testing.assert_allclose(result.root[0, :3], root_init, atol=0.25 * sd if visible == 0 else 2 * sd)
    if visible == 0:
        width = result.joints3d_q95[0, 0] - result.joints3d_q05[0, 0]
        np.testing.assert_allclose(width, 2 * 1.645 * sd, rtol=0.25)
    err = np.linalg.norm(result.joints3d[1:] - truth.joints3d[1:], axis=-1).mean() * 1000
    assert err < 150, err
    with pytest.raises(InputError):
        pm.McmcConfig(init_sigma_G=(0.5, 0.0))


def test_fixed_lag_smoothing_track(bundle, observed):
    """With lag 2 the samplers are the same (same draws: the last frame's output is identical); earlier
    frames are moved onto the smoothed moments of the history, which uses later images: narrower root
    intervals, the state mean that of the history."""
    obs, truth = observed
    filtered = pm.track(bundle, obs, rng=3, config=FAST)
    smoothed = pm.track(bundle, obs, rng=3, config=replace(FAST, lag=2))
    np.testing.assert_array_equal(smoothed.joints3d[-1], filtered.joints3d[-1])
    np.testing.assert_array_equal(smoothed.extras["n_steps"], filtered.extras["n_steps"])
    assert not np.allclose(smoothed.joints3d[:-1], filtered.joints3d[:-1])
    assert np.all(smoothed.joints3d_q05 <= smoothed.joints3d_q95)
    root = {name: float(np.mean(r.joints3d_q95[:-1, 0] - r.joints3d_q05[:-1, 0])) for name, r in
            (("filtered", filtered), ("smoothed", smoothed))}
    assert root["smoothed"] < root["filtered"], root
    err = {name: np.linalg.norm(r.joints3d - truth.joints3d, axis=-1).mean() * 1000 for name, r in
           (("filtered", filtered), ("smoothed", smoothed))}
    assert err["smoothed"] < 150, err
    with pytest.raises(InputError):
        pm.McmcConfig(history="map", lag=1)
    with pytest.raises(InputError):
        pm.McmcConfig(lag=-1)


def test_arviz_export(frame):
    model, posterior, theta = frame
    fs = pm.sample_frame(posterior, theta, model.prior, model.params, FAST, rng=0, keep_result=True)
    idata = mcmc.to_inference_data(fs.result)
    assert idata.posterior["theta"].shape[0] == fs.result.chain.shape[0]


def test_no_prior_track_runs(bundle, observed):
    obs, _ = observed
    short = type(obs)(obs.fps, obs.image_size, obs.camera, obs.keypoints, obs.uv[:2], obs.confidence[:2], obs.init)
    result = pm.track(bundle, short, use_prior=False, rng=0, config=FAST)
    assert result.prior == "none" and result.latent is None and np.all(np.isfinite(result.joints3d))
    assert "samples_latent" not in result.extras



def test_cli_history_option(tmp_path, capsys):
    from sgprob.cli import main
    from sgprob.results import load_result

    bvh = resource_path("synthetic_golf.bvh")
    model, obs, out = (tmp_path / n for n in ("m.npz", "o.json", "r.npz"))
    assert main(["train", "--bvh", str(bvh), "--poses", "20", "--out", str(model)]) == 0
    assert main(["simulate", "--bvh", str(bvh), "--frames", "82:94", "--keypoints", ",".join(KEYPOINTS),
                 "--out", str(obs)]) == 0
    assert main(["track", "--model", str(model), "--observations", str(obs), "--backend", "mcmc",
                 "--history", "gaussian", "--quiet", "--out", str(out)]) == 0
    assert load_result(out).n_frames == 3
    assert "sampler: R̂ > 1.1 on" in capsys.readouterr().out
    assert main(["diagnose", "--result", str(out), "--out", str(tmp_path / "diag"), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "of 3 frames fit the keypoints worse than 8.5 px RMS" in printed and "R̂ > 1.1 on" in printed
    assert (tmp_path / "diag" / "image_fit.png").exists()
    assert main(["track", "--model", str(model), "--observations", str(obs), "--history", "gaussian",
                 "--out", str(out)]) == 2
    assert "does not apply to --backend map" in capsys.readouterr().err
    assert main(["track", "--model", str(model), "--observations", str(obs), "--history", "laplace",
                 "--quiet", "--out", str(out)]) == 0
    assert load_result(out).backend == "map"
    assert main(["track", "--model", str(model), "--observations", str(obs), "--lag", "2",
                 "--out", str(out)]) == 2
    assert "--lag applies to --backend mcmc only" in capsys.readouterr().err
    assert main(["track", "--model", str(model), "--observations", str(obs), "--backend", "mcmc", "--history", "map",
                 "--lag", "2", "--out", str(out)]) == 2
    assert "lag must be" in capsys.readouterr().err


def test_uniform_histogram_counts_and_rejects_a_skewed_sample():
    rng = np.random.default_rng(0)
    counts, p = pm.uniform_histogram(rng.uniform(size=2000))
    assert counts.sum() == 2000 and len(counts) == 10 and p > 1e-3
    counts, p = pm.uniform_histogram(rng.uniform(size=2000) ** 2)
    assert counts[0] > counts[-1] and p < 1e-6
    # Ranks 0..L over (0, L + 1): every bin holds L + 1 / bins of the ranks.
    counts, p = pm.uniform_histogram(np.arange(100), 10, (0, 100))
    assert np.all(counts == 10) and p == pytest.approx(1.0)
