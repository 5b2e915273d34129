"""Particle filter: agreement with the Kalman filter on a linear-Gaussian model, resampling, RNG hygiene."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from sgprob.errors import InputError
from sgprob.inference import particle as pf

# --------------------------------------------------------------------------- a linear-Gaussian model
# 2-D constant velocity, state [px, vx, py, vy], noisy position observations.
DT, Q_ACC, R_STD = 1.0, 0.05, 0.5
_F1 = np.array([[1.0, DT], [0.0, 1.0]])
_Q1 = Q_ACC * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])
F = np.kron(np.eye(2), _F1)
Q = np.kron(np.eye(2), _Q1)
H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
R = R_STD**2 * np.eye(2)
M0 = np.array([0.0, 1.0, 0.0, 0.5])
P0 = np.diag([1.0, 0.25, 1.0, 0.25])
T = 20
_LQ = np.linalg.cholesky(Q)


def simulate(seed):
    rng = np.random.default_rng(seed)
    x = M0 + np.linalg.cholesky(P0) @ rng.standard_normal(4)
    zs = []
    for _ in range(T):
        x = F @ x + _LQ @ rng.standard_normal(4)
        zs.append(H @ x + R_STD * rng.standard_normal(2))
    return np.array(zs)


def kalman(zs):
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = M0.copy(), P0.copy(), F, Q, H, R
    means, variances, loglik = [], [], 0.0
    for z in zs:
        kf.predict()
        kf.update(z)
        means.append(kf.x.copy())
        variances.append(np.diag(kf.P).copy())
        loglik += kf.log_likelihood
    return np.array(means), np.array(variances), loglik


def propose(current, previous, rng):
    return current @ F.T + rng.standard_normal(current.shape) @ _LQ.T


def frame_weights(zs):
    def make(z):
        return lambda x: -0.5 * np.sum((x @ H.T - z) ** 2, axis=1) / R_STD**2 - np.log(2 * np.pi * R_STD**2)
    return [make(z) for z in zs]


def run_pf(zs, n_particles, seed, **kw):
    rng = np.random.default_rng(seed)
    state = pf.init(lambda n, r: M0 + r.standard_normal((n, 4)) @ np.linalg.cholesky(P0).T, n_particles, rng)
    res = pf.run(state, propose, frame_weights(zs), rng, summarize=lambda x: np.concatenate([x, x**2], axis=1),
                 **kw)
    mean = res.mean[:, :4]
    var = res.mean[:, 4:] - mean**2
    return mean, var, res


ZS = simulate(0)
KF_MEAN, KF_VAR, KF_LOGLIK = kalman(ZS)


def test_pf_matches_kalman_within_monte_carlo_error():
    # R independent filters: their average must agree with the Kalman filter to within a few standard errors
    # of that average (estimated from the spread between runs). The PF's O(1/N) bias is far below that.
    n_runs, n_part = 16, 2000
    runs = [run_pf(ZS, n_part, seed) for seed in range(n_runs)]
    means = np.array([r[0] for r in runs])  # (R, T, 4)
    variances = np.array([r[1] for r in runs])
    se_mean = means.std(axis=0, ddof=1) / np.sqrt(n_runs)
    se_var = variances.std(axis=0, ddof=1) / np.sqrt(n_runs)
    z_mean = (means.mean(axis=0) - KF_MEAN) / se_mean
    z_var = (variances.mean(axis=0) - KF_VAR) / se_var
    # 80 comparisons each; |t_15| > 5 has probability ~2e-4.
    assert np.abs(z_mean).max() < 5.0, np.abs(z_mean).max()
    assert np.abs(z_var).max() < 5.0, np.abs(z_var).max()
    # The run-to-run spread is that of a healthy filter: a small multiple of the ideal sqrt(P / N) of N
    # independent posterior draws (measured median 2.6); a filter that never resamples degenerates to ~40.
    inflation = means.std(axis=0, ddof=1) / np.sqrt(KF_VAR / n_part)
    assert np.median(inflation) < 5.0, np.median(inflation)
    # Log marginal likelihood: the PF estimate of Z is unbiased, so log Ẑ is low by about var(log Ẑ) / 2.
    logz = np.array([r[2].log_evidence.sum() for r in runs])
    bias_corrected = logz.mean() + logz.var(ddof=1) / 2
    assert abs(bias_corrected - KF_LOGLIK) < 5 * logz.std(ddof=1) / np.sqrt(n_runs) + 0.01


def _run_resample_move(zs, n_particles, seed, n_moves):
    """The filter with a resample-move step: random-walk Metropolis on p(x_t | x_{t-1}) p(z_t | x_t)."""
    rng = np.random.default_rng(seed)
    state = pf.init(lambda n, r: M0 + r.standard_normal((n, 4)) @ np.linalg.cholesky(P0).T, n_particles, rng)
    inv_lq = np.linalg.inv(_LQ)
    means, variances, accept = [], [], []
    for lw_fn in frame_weights(zs):
        parents = state.particles

        def move(particles, previous, ancestors, rng, lw_fn=lw_fn, parents=parents):
            assert np.array_equal(previous, parents[ancestors])
            target = lambda x: lw_fn(x) - 0.5 * np.sum(((x - previous @ F.T) @ inv_lq.T) ** 2, axis=1)
            moved, rate = pf.metropolis(particles, target, 0.8 * np.sqrt(np.diag(Q)), n_moves, rng)
            accept.append(rate)
            return moved

        state, summary = pf.step(state, propose, lw_fn, rng, move=move,
                                 summarize=lambda x: np.concatenate([x, x**2], axis=1), quantiles=None)
        means.append(summary.mean[:4])
        variances.append(summary.mean[4:] - summary.mean[:4] ** 2)
    return np.array(means), np.array(variances), float(np.mean(accept))


def test_resample_move_matches_kalman_and_reduces_the_spread():
    """With a move the filter still agrees with the Kalman filter, and its run-to-run spread shrinks
    (the move restores the particle diversity that resampling removes)."""
    n_runs, n_part = 12, 2000
    runs = [_run_resample_move(ZS, n_part, 200 + s, 5) for s in range(n_runs)]
    means = np.array([r[0] for r in runs])
    variances = np.array([r[1] for r in runs])
    assert 0.2 < np.mean([r[2] for r in runs]) < 0.9
    z_mean = (means.mean(0) - KF_MEAN) / (means.std(0, ddof=1) / np.sqrt(n_runs))
    z_var = (variances.mean(0) - KF_VAR) / (variances.std(0, ddof=1) / np.sqrt(n_runs))
    assert np.abs(z_mean).max() < 5.0 and np.abs(z_var).max() < 5.0, (np.abs(z_mean).max(), np.abs(z_var).max())
    plain = np.array([run_pf(ZS, n_part, 200 + s)[0] for s in range(n_runs)])
    assert np.median(means.std(0, ddof=1)) < 0.9 * np.median(plain.std(0, ddof=1))


def test_metropolis_samples_each_particles_own_target():
    centres = np.array([[0.0, 0.0], [5.0, -3.0], [-2.0, 8.0]])
    start = np.repeat(centres, 2000, axis=0) + 3.0
    target = lambda x: -0.5 * np.sum((x - np.repeat(centres, 2000, axis=0)) ** 2 / 0.25, axis=1)
    x, rate = pf.metropolis(start, target, 0.5, 200, rng=0)
    assert 0.2 < rate < 0.8
    for k, c in enumerate(centres):
        block = x[k * 2000:(k + 1) * 2000]
        np.testing.assert_allclose(block.mean(0), c, atol=0.05)
        np.testing.assert_allclose(block.std(0), 0.5, rtol=0.08)
    with pytest.raises(InputError):
        pf.metropolis(start, target, -1.0, 5)


def test_more_particles_means_smaller_error():
    errors = []
    for n_part in (100, 400, 1600):
        errs = [np.sqrt(np.mean((run_pf(ZS, n_part, 100 + s)[0] - KF_MEAN) ** 2 / KF_VAR)) for s in range(6)]
        errors.append(np.mean(errs))
    # Monte Carlo error scales like 1/sqrt(N): each 4x should roughly halve it.
    assert errors[0] > errors[1] > errors[2], errors
    assert errors[0] / errors[2] > 2.5, errors


def test_quantiles_bracket_the_kalman_posterior():
    _, _, res = run_pf(ZS, 4000, 7)
    lo, hi = res.quantiles[:, 0, :4], res.quantiles[:, 1, :4]
    sd = np.sqrt(KF_VAR)
    # Gaussian posterior: 5 % / 95 % quantiles are mean ∓ 1.645 sd; 4000 particles pin them to ~0.1 sd.
    np.testing.assert_allclose(lo, KF_MEAN - 1.645 * sd, atol=0.35 * sd.max())
    np.testing.assert_allclose(hi, KF_MEAN + 1.645 * sd, atol=0.35 * sd.max())
    assert np.all(res.ess > 0) and np.all(res.ess <= 4000 + 1e-6)
    assert res.resampled.any()


# --------------------------------------------------------------------------- RNG hygiene

def test_runs_are_reproducible_and_leave_the_global_rng_alone():
    np.random.seed(12345)
    before = np.random.get_state()
    a = run_pf(ZS, 300, 42)
    after = np.random.get_state()
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:]
    b = run_pf(ZS, 300, 42)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[2].state.particles, b[2].state.particles)
    c = run_pf(ZS, 300, 43)
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize("method", sorted(pf.RESAMPLERS))
def test_resamplers_are_unbiased_and_seeded(method):
    w = np.array([0.05, 0.3, 0.0, 0.15, 0.4, 0.1])
    rng = np.random.default_rng(0)
    counts = np.array([np.bincount(pf.resample(w, method, rng), minlength=6) for _ in range(1000)])
    expected = len(w) * w
    se = counts.std(axis=0, ddof=1) / np.sqrt(len(counts)) + 1e-12
    assert np.all(np.abs(counts.mean(axis=0) - expected) < 5 * se + 1e-9)
    assert np.all(counts[:, 2] == 0)
    if method == "residual":  # the deterministic part: at least floor(N·w_i) copies every time
        assert np.all(counts >= np.floor(expected))
    np.testing.assert_array_equal(pf.resample(w, method, 5), pf.resample(w, method, 5))


def test_systematic_resample_survives_weights_that_sum_below_one():
    # Cumulative sums that round to just under 1 made filterpy's loop index past the end.
    w = np.full(1000, 0.1)  # 0.1 is not exact in binary
    for seed in range(50):
        idx = pf.resample(w, "systematic", seed)
        assert idx.shape == (1000,) and idx.max() < 1000


def test_resample_rejects_bad_input():
    with pytest.raises(InputError, match="unknown resampling"):
        pf.resample([0.5, 0.5], "bogus")
    with pytest.raises(InputError):
        pf.resample([0.5, -0.1])
    with pytest.raises(InputError):
        pf.resample([0.0, 0.0])


# --------------------------------------------------------------------------- histories, triggers, errors

def test_resampling_keeps_previous_aligned_for_second_order_models():
    n = 50
    state = pf.init(np.arange(n, dtype=float)[:, None], previous=np.arange(n, dtype=float)[:, None] - 0.5)
    seen = []

    def propose(cur, prev, rng):
        seen.append(np.allclose(cur - prev, 0.5 if len(seen) == 0 else 1000.0))
        return cur + 1000.0

    weights_rng = np.random.default_rng(1)
    for _ in range(3):
        lw = weights_rng.standard_normal(n) * 3
        state, s = pf.step(state, propose, lambda x, lw=lw: lw, rng=2, resample_threshold=1.0)
        assert s.resampled
        np.testing.assert_array_equal(state.particles - state.previous, 1000.0)
    assert all(seen)


def test_no_resampling_while_ess_is_high():
    state = pf.init(np.zeros((100, 2)))
    state, s = pf.step(state, lambda c, p, r: c + 1, lambda x: np.zeros(len(x)), rng=0)
    assert not s.resampled and s.ess == pytest.approx(100)
    np.testing.assert_allclose(s.mean, [1.0, 1.0])
    state, s = pf.step(state, lambda c, p, r: c, lambda x: np.zeros(len(x)), rng=0, resample_threshold=1.0)
    assert not s.resampled  # ESS == N is not below 1.0 · N


def test_log_correction_from_the_proposal_is_added():
    state = pf.init(np.zeros((4, 1)))
    corr = np.log([1.0, 1.0, 2.0, 4.0])
    state, _ = pf.step(state, lambda c, p, r: (c, corr), lambda x: np.zeros(4), rng=0, resample_threshold=0.0)
    np.testing.assert_allclose(state.weights, [1 / 8, 1 / 8, 2 / 8, 4 / 8])


def test_step_reports_bad_callables():
    state = pf.init(np.zeros((10, 2)))
    with pytest.raises(InputError, match="shape"):
        pf.step(state, lambda c, p, r: c[:, :1], lambda x: np.zeros(10))
    with pytest.raises(InputError, match="log_weight"):
        pf.step(state, lambda c, p, r: c, lambda x: np.zeros(9))
    with pytest.raises(InputError, match="NaN"):
        pf.step(state, lambda c, p, r: c, lambda x: np.full(10, np.nan))
    with pytest.raises(InputError, match="zero"):
        pf.step(state, lambda c, p, r: c, lambda x: np.full(10, -np.inf))
    with pytest.raises(InputError):
        pf.init(np.zeros(5))


# --------------------------------------------------------------------------- weighted quantiles

def test_weighted_quantile_equals_numpy_for_equal_weights():
    x = np.random.default_rng(3).standard_normal((101, 3, 2))
    q = np.array([0.0, 0.05, 0.5, 0.95, 1.0])
    np.testing.assert_array_equal(pf.weighted_quantile(x, np.ones(101), q),
                                  np.quantile(x, q, axis=0, method="inverted_cdf"))


def test_weighted_quantile_equals_repeated_data_for_integer_weights():
    rng = np.random.default_rng(4)
    x = rng.standard_normal((30, 4))
    w = rng.integers(0, 5, 30).astype(float)
    w[0] = 1
    rep = np.repeat(x, w.astype(int), axis=0)
    q = np.array([0.05, 0.3, 0.95])
    np.testing.assert_array_equal(pf.weighted_quantile(x, w, q), np.quantile(rep, q, axis=0, method="inverted_cdf"))
    assert pf.weighted_quantile(x[:, 0], w, 0.5).shape == ()
