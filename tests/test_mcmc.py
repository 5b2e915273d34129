"""Ensemble MCMC backend: correctness on targets with known answers, calibration (SBC), RNG hygiene."""

from functools import partial

import emcee
import numpy as np
import pytest
from scipy import stats

from sgprob.errors import InputError
from sgprob.inference import mcmc
from sgprob.logdensity import (
    GaussianLogDensity,
    ParameterLayout,
    Reparametrized,
    check_gradient_batch,
)


def correlated_gaussian(n, seed, cond=1e3):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    cov = q @ np.diag(np.logspace(-1, np.log10(cond) - 1, n)) @ q.T
    return GaussianLogDensity(rng.standard_normal(n) * 3, cov)


@pytest.fixture(scope="module")
def gauss6_result():
    target = correlated_gaussian(6, seed=11)
    state = mcmc.init(target, target.mean, scale=1e-3, rng=1)
    return target, mcmc.run(state, target, min_steps=300, max_steps=20_000)


def test_gaussian_mean_within_monte_carlo_error(gauss6_result):
    target, res = gauss6_result
    assert res.converged
    assert res.n_steps >= 50 * res.tau.max()
    z = (res.mean() - target.mean) / res.mcse()
    assert np.abs(z).max() < 4.0, z


def test_gaussian_covariance_within_monte_carlo_error(gauss6_result):
    target, res = gauss6_result
    c = target.cov
    sample_cov = np.cov(res.samples.T)
    # Standard error of a covariance estimate from ESS independent draws of a Gaussian:
    # sqrt((C_ii C_jj + C_ij²) / ESS); second moments mix more slowly than means, hence ESS / 2.
    ess = res.ess.min() / 2
    se = np.sqrt((np.outer(np.diag(c), np.diag(c)) + c**2) / ess)
    assert np.abs((sample_cov - c) / se).max() < 5.0


def test_result_bookkeeping(gauss6_result):
    _, res = gauss6_result
    w = res.state.n_walkers
    assert w == 32 and res.chain.shape[0] == w
    assert res.samples.shape == (w * res.chain.shape[1], 6)
    assert res.log_prob.shape == (res.samples.shape[0],)
    assert res.burn_in >= 2 * res.tau.max() - 1
    assert res.thin >= 1 and res.chain.shape[1] == len(range(res.burn_in + res.thin - 1, res.n_steps, res.thin))
    np.testing.assert_allclose(res.ess, w * (res.n_steps - res.burn_in) / res.tau)
    assert np.all((res.acceptance_fraction > 0.05) & (res.acceptance_fraction < 0.9))
    q = res.quantiles()
    assert q.shape == (2, 6) and np.all(q[0] < q[1])


@pytest.mark.parametrize("largest_tau_then, stops_at", [(1.52, 150), (1.9, 200)])
def test_run_length_asks_the_largest_tau_to_be_stable(monkeypatch, largest_tau_then, stops_at):
    """The rule: longer than tau_factor·τ_i for every i, and the largest τ changed by < tau_rtol since the last
    check. A small τ that jumps by 30 % does not hold the run; the largest moving by 20 % does."""
    estimates = {100: np.array([1.0, 1.5]), 150: np.array([1.3, largest_tau_then])}
    monkeypatch.setattr(mcmc, "thinned_time", lambda chain, previous: estimates.get(len(chain), estimates[150]))
    target = correlated_gaussian(2, seed=3)
    res = mcmc.run(mcmc.init(target, target.mean, rng=0), target, min_steps=100, max_steps=400, check_every=50,
                   tau_factor=50.0, tau_rtol=0.1)
    assert res.converged and res.n_steps == stops_at


def test_integrated_time_equals_emcees_estimator():
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.standard_normal((700, 8, 3)), axis=0) * 0.1 + rng.standard_normal((700, 8, 3))
    # Single-precision transforms (mcmc.integrated_time's docstring): ~1e-7 relative.
    np.testing.assert_allclose(mcmc.integrated_time(x), emcee.autocorr.integrated_time(x, tol=0), rtol=1e-6)
    stuck = x.copy()
    stuck[:, 3, 1] = 0.5
    tau = mcmc.integrated_time(stuck)
    assert np.isnan(tau[1]) and np.all(np.isfinite(tau[[0, 2]]))
    # An AR(1) chain with coefficient a has τ = (1 + a) / (1 − a) = 9 for a = 0.8.
    a, y = 0.8, np.zeros((20_000, 16, 1))
    eps = rng.standard_normal(y.shape)
    for t in range(1, len(y)):
        y[t] = a * y[t - 1] + eps[t]
    assert mcmc.integrated_time(y)[0] == pytest.approx(9.0, rel=0.1)


def test_thinned_time_agrees_with_the_whole_chain():
    """Per-dimension thinning by the power of two at most τ/5 (τ = 9 < 20: none; τ = 99: 16) keeps the estimate
    within a few per cent of the unthinned one, far inside the estimator's own spread at this length."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(3)
    a = np.array([0.8, 0.98])                                    # τ = (1 + a) / (1 − a) = 9 and 99
    eps = rng.standard_normal((20_000, 16, 2)) * np.sqrt(1 - a ** 2)
    y = np.stack([lfilter([1.0], [1.0, -a[i]], eps[..., i], axis=0) for i in range(2)], axis=-1)
    full = mcmc.integrated_time(y)
    # The fixture has the intended τ (a windowed estimate at 200 τ per walker runs ~5-10 % low for τ = 99).
    np.testing.assert_allclose(full, (1 + a) / (1 - a), rtol=0.2)
    thinned = mcmc.thinned_time(y, full)
    assert thinned[0] == full[0]                                 # τ < 20: not thinned
    assert thinned[1] != full[1] and abs(thinned[1] / full[1] - 1) < 0.05
    np.testing.assert_array_equal(mcmc.thinned_time(y, None), full)
    np.testing.assert_array_equal(mcmc.thinned_time(y, [np.nan, np.nan]), full)
    # A short chain is not thinned below 4 k steps.
    np.testing.assert_array_equal(mcmc.thinned_time(y[:60], full), mcmc.integrated_time(y[:60]))


def test_runs_are_reproducible_and_leave_the_global_rng_alone():
    target = correlated_gaussian(3, seed=2)
    np.random.seed(7)
    before = np.random.get_state()
    a = mcmc.sample(target, target.mean, rng=5, min_steps=200, max_steps=400)
    after = np.random.get_state()
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:]
    b = mcmc.sample(target, target.mean, rng=5, min_steps=200, max_steps=400)
    np.testing.assert_array_equal(a.samples, b.samples)
    c = mcmc.sample(target, target.mean, rng=6, min_steps=200, max_steps=400)
    assert not np.array_equal(a.samples, c.samples)
    # Re-seeding at run() overrides the state's RNG, reproducibly.
    st = mcmc.init(target, target.mean, rng=0)
    r1 = mcmc.run(st, target, min_steps=100, max_steps=100, rng=9)
    r2 = mcmc.run(st, target, min_steps=100, max_steps=100, rng=9)
    np.testing.assert_array_equal(r1.samples, r2.samples)


def test_the_rng_state_carries_over_between_steps_and_chunks():
    # emcee's per-step copy of the RNG state is skipped (mcmc._Sampler): the state a run ends with, and
    # the RNG across run()'s chunks, must still continue the random stream exactly.
    target = correlated_gaussian(3, seed=2)
    st = mcmc.init(target, target.mean, rng=0)
    whole, chain, _ = mcmc.step(st, target, 30)
    first, head, _ = mcmc.step(st, target, 10)
    second, tail, _ = mcmc.step(first, target, 20)
    np.testing.assert_array_equal(np.concatenate([head, tail]), chain)
    np.testing.assert_array_equal(second.coords, whole.coords)
    # run() samples in chunks between its τ checks (here at steps 50 and 100).
    chunked = mcmc.run(st, target, min_steps=50, max_steps=100, check_every=50)
    np.testing.assert_array_equal(chunked.state.coords, mcmc.step(st, target, 100)[0].coords)


def test_a_run_short_of_min_ess_at_max_steps_goes_on_until_it_has_it():
    target = GaussianLogDensity(np.zeros(2), np.eye(2))
    slow = emcee.moves.GaussianMove(0.02)     # τ of hundreds of steps: 1000 steps give ESS < 200
    st = mcmc.init(target, np.zeros(2), scale=1.0, n_walkers=8, rng=1)
    plain = mcmc.run(st, target, min_steps=1000, max_steps=1000, moves=slow)
    assert plain.n_steps == 1000 and plain.ess.min() < 200
    extended = mcmc.run(st, target, min_steps=1000, max_steps=1000, moves=slow, min_ess=200, max_extra_steps=20_000)
    assert 1000 < extended.n_steps <= 21_000 and not extended.converged
    assert extended.ess.min() >= 200 and extended.ess_bulk.min() >= 200
    capped = mcmc.run(st, target, min_steps=1000, max_steps=1000, moves=slow, min_ess=200, max_extra_steps=300)
    assert capped.n_steps == 1300 and capped.ess.min() < 200
    with pytest.raises(InputError):
        mcmc.run(st, target, min_steps=10, max_steps=20, min_ess=-1)


def test_a_run_whose_tau_exceeds_restart_tau_stops_at_that_check():
    target = GaussianLogDensity(np.zeros(2), np.eye(2))
    slow = emcee.moves.GaussianMove(0.02)     # τ of hundreds of steps
    st = mcmc.init(target, np.zeros(2), scale=1.0, n_walkers=8, rng=1)
    stopped = mcmc.run(st, target, min_steps=200, max_steps=5000, check_every=100, moves=slow, restart_tau=20.0)
    assert stopped.restarted and not stopped.converged and stopped.n_steps == 200
    whole = mcmc.run(st, target, min_steps=200, max_steps=5000, check_every=100, moves=slow)
    assert not whole.restarted and whole.n_steps > 200
    fast = mcmc.run(st, target, min_steps=200, max_steps=5000, check_every=100, restart_tau=20.0)
    assert not fast.restarted and fast.converged


class _SerialPool:
    map = staticmethod(lambda f, xs: list(map(f, xs)))


def test_pool_path_gives_the_same_chain_as_the_vectorised_one():
    target = correlated_gaussian(2, seed=3)
    st = mcmc.init(target, target.mean, rng=4)
    a = mcmc.run(st, target, min_steps=150, max_steps=150)
    b = mcmc.run(st, target, min_steps=150, max_steps=150, pool=_SerialPool())
    np.testing.assert_allclose(a.samples, b.samples, rtol=1e-12)
    assert not a.converged and a.burn_in <= 75


def test_step_continues_the_chain_and_custom_moves_work():
    target = correlated_gaussian(2, seed=4)
    st = mcmc.init(target, target.mean, rng=1)
    st2, chain, lp = mcmc.step(st, target, n_steps=30, moves=emcee.moves.StretchMove())
    assert chain.shape == (30, st.n_walkers, 2) and lp.shape == (30, st.n_walkers)
    np.testing.assert_array_equal(st2.coords, chain[-1])
    np.testing.assert_allclose(st2.log_prob, target.logp_batch(st2.coords))
    _, chain2, _ = mcmc.step(st2, target, n_steps=5)
    assert not np.array_equal(chain2[0], chain[-1])


class _HalfLine:
    """N(0, 1) restricted to θ_0 > 0: -inf on half of a ball around 0."""

    dim = 2

    def logp_batch(self, th):
        th = np.asarray(th, float)
        return np.where(th[:, 0] > 0, -0.5 * np.sum(th**2, axis=1), -np.inf)

    def logp(self, th):
        return float(self.logp_batch(np.asarray(th)[None])[0])


def test_init_redraws_walkers_outside_the_support_and_validates():
    st = mcmc.init(_HalfLine(), np.zeros(2), scale=0.1, rng=0)
    assert np.all(np.isfinite(st.log_prob)) and np.all(st.coords[:, 0] > 0)
    with pytest.raises(InputError, match="support"):
        mcmc.init(_HalfLine(), np.array([-5.0, 0.0]), scale=0.1, rng=0, max_tries=3)
    target = correlated_gaussian(3, seed=0)
    with pytest.raises(InputError, match="n_walkers"):
        mcmc.init(target, target.mean, n_walkers=4)
    with pytest.raises(InputError, match="center"):
        mcmc.init(target, np.zeros(2))
    with pytest.raises(InputError, match="scale"):
        mcmc.init(target, target.mean, scale=-1.0)
    assert mcmc.init(target, target.mean, n_walkers=7).n_walkers == 8
    st = mcmc.init(target, target.mean, rng=0)
    with pytest.raises(InputError, match="min_steps"):
        mcmc.run(st, target, min_steps=10, max_steps=5)
    with pytest.raises(InputError, match="dimension"):
        mcmc.run(st, correlated_gaussian(2, seed=0))


def test_init_at_starts_walkers_where_given_and_validates():
    coords = np.array([[0.5, 0.0], [1.0, 2.0], [0.1, -1.0]])
    st = mcmc.init_at(_HalfLine(), coords, rng=0)
    np.testing.assert_array_equal(st.coords, coords)
    np.testing.assert_allclose(st.log_prob, _HalfLine().logp_batch(coords))
    with pytest.raises(InputError, match="not finite at 1 of the 3"):
        mcmc.init_at(_HalfLine(), coords * [[1, 1], [-1, 1], [1, 1]])
    with pytest.raises(InputError, match="shape"):
        mcmc.init_at(_HalfLine(), coords[:, :1])
    with pytest.raises(InputError, match="shape"):
        mcmc.init_at(_HalfLine(), coords[:1])


def test_to_inference_data(gauss6_result):
    az = pytest.importorskip("arviz")
    _, res = gauss6_result
    idata = mcmc.to_inference_data(res, ParameterLayout([("G", 4), ("x", 2)]))
    assert isinstance(idata, az.InferenceData)
    post = idata.posterior
    assert post["G"].shape == (res.chain.shape[0], res.chain.shape[1], 4)
    np.testing.assert_array_equal(post["x"].values, res.chain[..., 4:])
    idata = mcmc.to_inference_data(res, [f"p{i}" for i in range(6)])
    np.testing.assert_array_equal(idata.posterior["p3"].values, res.chain[..., 3])
    np.testing.assert_array_equal(idata.sample_stats["lp"].values, res.chain_log_prob)
    with pytest.raises(InputError):
        mcmc.to_inference_data(res, ["a", "b"])


def _noisy_square(item, rng):
    return item**2 + rng.standard_normal()


def test_map_frames_is_deterministic_whatever_the_number_of_jobs():
    serial = mcmc.map_frames(_noisy_square, range(5), n_jobs=1, seed=3)
    parallel = mcmc.map_frames(_noisy_square, range(5), n_jobs=2, seed=3)
    assert serial == parallel
    assert serial != mcmc.map_frames(_noisy_square, range(5), n_jobs=1, seed=4)


# --------------------------------------------------------------------------- simulation-based calibration
# θ ~ N(μ0, Σ0) in 2-D, y_1..m | θ ~ N(θ, Σ). The backend samples the unnormalised posterior
# prior × likelihood, started at its MAP point as the tracker would; truths must look like posterior draws.
SBC_MU0 = np.array([0.5, -1.0])
SBC_S0 = np.array([[1.0, 0.6], [0.6, 2.0]])
SBC_S = np.array([[1.5, -0.4], [-0.4, 1.0]])
SBC_M = 3
SBC_DRAWS = 19  # posterior draws per replication for the rank statistic (ranks 0..19)


class ConjugatePosterior:
    def __init__(self, ys):
        self.dim = 2
        self.prior = GaussianLogDensity(SBC_MU0, SBC_S0)
        self.lik_prec = np.linalg.inv(SBC_S)
        self.ys = ys
        prec = np.linalg.inv(SBC_S0) + len(ys) * self.lik_prec
        self.map_point = np.linalg.solve(prec, np.linalg.inv(SBC_S0) @ SBC_MU0 + self.lik_prec @ ys.sum(0))

    def logp_batch(self, th):
        d = self.ys[None, :, :] - th[:, None, :]
        return self.prior.logp_batch(th) - 0.5 * np.einsum("bmi,ij,bmj->b", d, self.lik_prec, d)

    def logp(self, th):
        return float(self.logp_batch(np.asarray(th, float)[None])[0])

    def logp_and_grad_batch(self, th):
        d = self.ys[None, :, :] - th[:, None, :]
        grad = -(th - SBC_MU0) @ np.linalg.inv(SBC_S0) + d.sum(axis=1) @ self.lik_prec
        return self.logp_batch(th), grad


def sbc_replication(_, rng, tau_factor=20.0, tau_rtol=0.2, min_steps=100, max_steps=5000, hamiltonian=False):
    """One SBC replication: returns (inside the 90 % interval (2,) bool, rank of the truth (2,) int).

    A looser stopping rule than the default (20 τ, τ stable to 20 %) keeps 200 replications within CI time
    (~125 steps each instead of ~1500); benchmarks/bench_samplers.py runs the default rule. ``hamiltonian``:
    :class:`mcmc.HamiltonianMove` (on the posterior whitened by its exact covariance, 8 walkers) instead of
    the default DEMove.
    """
    truth = rng.multivariate_normal(SBC_MU0, SBC_S0)
    ys = rng.multivariate_normal(truth, SBC_S, size=SBC_M)
    post = ConjugatePosterior(ys)
    run = {"min_steps": min_steps, "max_steps": max_steps, "tau_factor": tau_factor, "tau_rtol": tau_rtol,
           "check_every": 25}
    if hamiltonian:
        cov = np.linalg.inv(np.linalg.inv(SBC_S0) + SBC_M * post.lik_prec)
        white = Reparametrized.affine(post, post.map_point, np.linalg.cholesky(cov))
        state = mcmc.init(white, np.zeros(2), scale=1e-3, n_walkers=8, rng=rng)
        samples = white.to_theta(mcmc.run(state, white, moves=mcmc.HamiltonianMove(white, 0.5, 3), **run).samples)
    else:
        samples = mcmc.sample(post, post.map_point, scale=1e-3, rng=rng, **run).samples
    lo, hi = np.quantile(samples, [0.05, 0.95], axis=0)
    draws = samples[rng.choice(len(samples), SBC_DRAWS, replace=False)]
    return (lo < truth) & (truth < hi), (draws < truth).sum(axis=0)


def sbc_check(n_reps, seed, n_jobs=2, **kw):
    out = mcmc.map_frames(partial(sbc_replication, **kw), range(n_reps), n_jobs=n_jobs, seed=seed)
    inside = np.array([o[0] for o in out])
    ranks = np.array([o[1] for o in out])
    coverage = inside.mean()
    # Ranks 0..19 in 10 bins of two; one chi-square test per dimension.
    pvals = [stats.chisquare(np.bincount(ranks[:, d] // 2, minlength=10)).pvalue for d in range(2)]
    return coverage, pvals


def test_sbc_calibration_on_a_conjugate_gaussian_model():
    coverage, pvals = sbc_check(200, seed=2024)
    assert 0.85 <= coverage <= 0.95, coverage
    assert min(pvals) > 0.01, pvals


def test_sbc_calibration_of_the_hamiltonian_move():
    coverage, pvals = sbc_check(200, seed=2025, hamiltonian=True)
    assert 0.85 <= coverage <= 0.95, coverage
    assert min(pvals) > 0.01, pvals


def test_sbc_detects_a_miscalibrated_sampler():
    # The same check on a sampler that is stopped right after leaving its tiny starting ball (under-dispersed
    # samples) must fail: the test has teeth.
    coverage, pvals = sbc_check(60, seed=7, min_steps=15, max_steps=15)
    assert coverage < 0.85 or min(pvals) < 0.01


class _Gamma:
    """Gamma(shape k, rate 1) on θ > 0: mean k, variance k."""

    dim = 1
    k = 3.0

    def logp_batch(self, th):
        th = np.asarray(th, float)[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(th > 0, (self.k - 1) * np.log(th) - th, -np.inf)

    def logp(self, th):
        return float(self.logp_batch(np.asarray(th, float)[None])[0])


def test_sampling_in_reparametrized_coordinates_recovers_the_target():
    # Sample u = log θ (unconstrained) and map back; without the Jacobian term the mean would be k − 1.
    from sgprob.logdensity import Reparametrized

    rep = Reparametrized.log_transform(_Gamma())
    res = mcmc.sample(rep, rep.to_u(np.array([2.0])), scale=1e-2, rng=3, min_steps=300, max_steps=10_000)
    theta = rep.to_theta(res.samples)[:, 0]
    ess = res.ess[0]
    assert abs(theta.mean() - 3.0) < 4 * np.sqrt(3.0 / ess)
    # Sample variance of Gamma(3) (excess kurtosis 2): s.e. 2σ²/sqrt(n); second moments mix slower, n = ESS / 2.
    assert abs(theta.var() - 3.0) < 5 * 2 * 3.0 / np.sqrt(ess / 2)


class _TwoModes:
    """Equal mixture of N(−m, I) and N(m, I) with m = (6, 0, 0): modes no local move crosses."""

    dim = 3

    def logp_batch(self, th):
        th = np.asarray(th, float)
        m = np.array([6.0, 0.0, 0.0])
        return np.logaddexp(-0.5 * np.sum((th - m) ** 2, axis=1), -0.5 * np.sum((th + m) ** 2, axis=1))

    def logp(self, th):
        return float(self.logp_batch(np.asarray(th)[None])[0])


def test_rhat_and_bulk_ess_report_walkers_stuck_in_different_modes(gauss6_result):
    """Walkers split between two modes: each mixes within its own, so the τ-based ESS looks healthy; the
    comparison between walkers (R̂, bulk ESS) does not."""
    _, good = gauss6_result
    assert good.converged and np.all(good.rhat < 1.05) and np.all(good.ess_bulk > 100)
    assert good.rhat.shape == good.ess_bulk.shape == good.ess_tail.shape == (6,)
    target = _TwoModes()
    coords = np.random.default_rng(2).standard_normal((16, 3)) + np.repeat([[-6.0, 0, 0], [6.0, 0, 0]], 8, axis=0)
    res = mcmc.run(mcmc.init_at(target, coords, rng=3), target, min_steps=500, max_steps=2000,
                   moves=emcee.moves.GaussianMove(0.5))
    assert np.all(np.sign(res.chain[:, :, 0]) == np.sign(coords[:, :1]))   # no walker changed mode
    assert res.ess[0] > 200                                # τ within a mode is short
    assert res.rhat[0] > 1.5 and res.ess_bulk[0] < 50
    assert np.all(res.rhat[1:] < 1.1)                     # the other coordinates agree
    # The τ rule is met, the bulk ESS is not: min_ess runs the chain on to its limit (and cannot fix it).
    assert res.converged and res.n_steps < 2000
    more = mcmc.run(mcmc.init_at(target, coords, rng=3), target, min_steps=500, max_steps=2000,
                    moves=emcee.moves.GaussianMove(0.5), min_ess=200, max_extra_steps=1000)
    assert more.n_steps == 3000 and more.converged and more.ess_bulk[0] < 200


def test_too_short_a_retained_chain_gives_nan_diagnostics():
    target = correlated_gaussian(2, seed=4)
    res = mcmc.run(mcmc.init(target, target.mean, rng=1), target, min_steps=2, max_steps=2)
    assert res.chain.shape[1] < 4 and np.all(np.isnan(res.rhat)) and np.all(np.isnan(res.ess_bulk))


def test_doubling_backend_stores_what_emcee_stores():
    """The backend that doubles its storage (instead of emcee's growth by each call's length) holds the same
    chain, log densities and acceptances after many short calls, and at most about twice the steps run."""
    density = correlated_gaussian(3, seed=4)
    start = np.random.default_rng(0).standard_normal((8, 3))
    samplers = []
    for backend in (None, mcmc._DoublingBackend()):
        sampler = mcmc._Sampler(8, 3, density.logp_batch, vectorize=True, backend=backend)
        sampler.random_state = np.random.RandomState(7).get_state()
        state = start
        for chunk in (5, 1, 30, 7, 100, 3):
            state = sampler.run_mcmc(state, chunk, skip_initial_state_check=True)
        samplers.append(sampler)
    emcee_default, doubling = samplers
    np.testing.assert_array_equal(doubling.get_chain(), emcee_default.get_chain())
    np.testing.assert_array_equal(doubling.get_log_prob(), emcee_default.get_log_prob())
    np.testing.assert_array_equal(doubling.acceptance_fraction, emcee_default.acceptance_fraction)
    assert doubling.iteration == 146 and len(doubling.backend.chain) <= 2 * 146 + 100


class _GammaWithGradient(_Gamma):
    def logp_and_grad_batch(self, th):
        th = np.asarray(th, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.logp_batch(th), np.where(th > 0, (self.k - 1) / th - 1.0, np.nan)


@pytest.mark.parametrize("mixed", [False, True])
def test_hamiltonian_move_samples_a_correlated_gaussian(mixed):
    """Alone, and mixed with a random walk (which moves walkers behind the move's back, so its kept gradients
    must be refreshed), the move leaves a correlated 6-D Gaussian invariant: the mean within 5 Monte Carlo
    standard errors and the covariance to 10 %. Sampled in coordinates whitened by a wrong covariance
    (twice as wide in one direction, rotated), as the pose sampler's are by the Laplace fit."""
    target = correlated_gaussian(6, seed=5, cond=1e2)
    rng = np.random.default_rng(0)
    rotation, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    wrong = np.linalg.cholesky(target.cov) @ rotation @ np.diag([2.0, 1, 1, 1, 1, 0.7])
    white = Reparametrized.affine(target, target.mean + 0.5, wrong)
    assert check_gradient_batch(white, rng.standard_normal((5, 6))) < 1e-10
    move = mcmc.HamiltonianMove(white, 0.4, 6)
    moves = [(move, 0.5), (emcee.moves.GaussianMove(0.1), 0.5)] if mixed else move
    start = 0.5 * rng.standard_normal((8, 6))
    res = mcmc.run(mcmc.init_at(white, start, rng=1), white, min_steps=300, max_steps=5000, tau_rtol=0.1, moves=moves)
    assert res.converged and res.rhat.max() < 1.05
    draws = white.to_theta(res.samples)
    se = np.sqrt(np.diag(target.cov) / res.ess)
    assert np.all(np.abs(draws.mean(0) - target.mean) < 5 * se)
    np.testing.assert_allclose(np.cov(draws.T), target.cov, atol=0.1 * np.abs(target.cov).max())
    # The same seed, the same chain.
    again = mcmc.run(mcmc.init_at(white, start, rng=1), white, min_steps=300, tau_rtol=0.1,
                     max_steps=5000, moves=[(mcmc.HamiltonianMove(white, 0.4, 6), 0.5),
                                              (emcee.moves.GaussianMove(0.1), 0.5)] if mixed
                     else mcmc.HamiltonianMove(white, 0.4, 6))
    np.testing.assert_array_equal(again.chain, res.chain)


def test_hamiltonian_move_rejects_trajectories_that_leave_the_support():
    """Gamma(3, 1) on θ > 0, started near 0 with steps long enough to cross it: no draw outside the support
    (a trajectory through θ <= 0 meets a NaN gradient and is rejected), and the mean k and variance k."""
    target = _GammaWithGradient()
    state = mcmc.init(target, np.array([0.5]), scale=0.1, n_walkers=8, rng=2)
    res = mcmc.run(state, target, min_steps=500, max_steps=5000, tau_rtol=0.1, moves=mcmc.HamiltonianMove(target, 0.8, 3))
    assert res.converged and np.all(res.samples > 0)
    se = np.sqrt(target.k / res.ess[0])
    assert abs(res.samples.mean() - target.k) < 5 * se
    assert res.samples.var() == pytest.approx(target.k, rel=0.1)
    for step_size, n_leapfrog, jitter in ((0.0, 3, 0.2), (0.1, 0, 0.2), (0.1, 3, 1.0)):
        with pytest.raises(InputError):
            mcmc.HamiltonianMove(target, step_size, n_leapfrog, jitter)


def test_tune_step_size_adapts_then_fixes_the_step():
    """From a step size far too large (nothing accepted) and from one far too small, the warm-up brings the
    Hamiltonian move's acceptance near the target; after it the step size no longer changes."""
    target = correlated_gaussian(6, seed=3, cond=10)
    white = Reparametrized.affine(target, target.mean, np.linalg.cholesky(target.cov))
    start = 0.5 * np.random.default_rng(0).standard_normal((8, 6))
    for first in (5.0, 0.01):
        move = mcmc.HamiltonianMove(white, first, 4)
        state = mcmc.tune_step_size(mcmc.init_at(white, start, rng=1), white, move, 60, target_accept=0.8)
        tuned = move.step_size
        assert 0.2 < tuned < 2.0, (first, tuned)
        _, chain, _ = mcmc.step(state, white, 200, moves=[move])
        accepted = np.mean(np.any(np.diff(chain, axis=0) != 0, axis=2))
        assert 0.65 < accepted < 0.95 and move.step_size == tuned, (first, accepted)
    with pytest.raises(InputError):
        mcmc.tune_step_size(state, white, move, 10, target_accept=1.0)


def test_draw_metric_is_the_shrunk_covariance_of_the_draws():
    """``factor`` is the symmetric square root of ``(1 − s) Σ̂ + s I`` for the draws' covariance Σ̂, and
    ``mean`` their mean; on draws of a Gaussian both are within Monte Carlo error of its moments."""
    target = correlated_gaussian(5, seed=1, cond=20)
    chain = np.random.default_rng(0).multivariate_normal(target.mean, target.cov, size=(400, 10))
    draws = chain.reshape(-1, 5)
    for shrinkage in (0.05, 0.5, 1.0):
        mean, factor = mcmc.draw_metric(chain, shrinkage)
        np.testing.assert_allclose(factor, factor.T, atol=1e-12)
        np.testing.assert_allclose(factor @ factor, (1 - shrinkage) * np.cov(draws.T) + shrinkage * np.eye(5),
                                   rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(mean, draws.mean(axis=0), atol=1e-12)
    mean, factor = mcmc.draw_metric(chain, 0.05)
    assert np.all(np.abs(mean - target.mean) < 5 * np.sqrt(np.diag(target.cov) / len(draws)))
    np.testing.assert_allclose(factor @ factor, 0.95 * target.cov + 0.05 * np.eye(5), atol=0.1 * target.cov.max())
    # Identical draws (a chain that never moved) still give an invertible factor: the shrinkage's.
    _, still = mcmc.draw_metric(np.ones((20, 4, 3)), 0.05)
    np.testing.assert_allclose(still @ still, 0.05 * np.eye(3), atol=1e-12)
    with pytest.raises(InputError, match="shrinkage"):
        mcmc.draw_metric(chain, 0.0)
