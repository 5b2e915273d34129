"""Rank-normalised split R̂ and bulk / tail ESS: agreement with ArviZ, and what they detect."""

import arviz as az
import numpy as np
import pytest

from sgprob.errors import InputError
from sgprob.inference import convergence


def ar1_chains(M, N, n, rho, rng, offsets=None):
    """M independent AR(1) chains per dimension with stationary N(0, 1) marginals (+ per-chain offsets)."""
    x = np.empty((M, N, n))
    x[:, 0] = rng.standard_normal((M, n))
    innovations = np.sqrt(1 - rho ** 2) * rng.standard_normal((M, N, n))
    for t in range(1, N):
        x[:, t] = rho * x[:, t - 1] + innovations[:, t]
    return x if offsets is None else x + offsets[:, None, None]


def arviz_values(chains, method):
    data = az.convert_to_dataset(chains)   # (chain, draw, dim)
    if method == "rhat":
        return az.rhat(data)["x"].values
    return az.ess(data, method=method)["x"].values


@pytest.mark.filterwarnings("ignore:More chains")
@pytest.mark.parametrize("M, N, rho", [(16, 300, 0.0), (16, 301, 0.9), (4, 1000, 0.99), (1, 500, 0.5), (8, 5, 0.3),
                                       (16, 200, -0.6)])
def test_agrees_with_arviz(M, N, rho):
    rng = np.random.default_rng(int(100 * abs(rho)) + N)
    chains = ar1_chains(M, N, 5, rho, rng)
    chains[:, :, 4] = np.round(chains[:, :, 4])          # ties in the ranks
    for name, method in [("ess_bulk", "bulk"), ("ess_tail", "tail"), ("split_rhat", "rhat")][: 3 if M > 1 else 2]:
        # (ArviZ gives no R̂ for one chain; ours compares its two halves, below.)
        ours = getattr(convergence, name)(chains)
        np.testing.assert_allclose(ours, arviz_values(chains, method), rtol=1e-9, err_msg=name)


def test_walkers_that_disagree_lower_the_ess_and_raise_rhat():
    """Each chain mixes well around its own centre: their average autocorrelation alone looks fine, the
    comparison between chains does not."""
    rng = np.random.default_rng(3)
    agree = ar1_chains(16, 400, 3, 0.5, rng)
    apart = ar1_chains(16, 400, 3, 0.5, rng, offsets=np.repeat([-1.5, 1.5], 8))
    assert np.all(convergence.split_rhat(agree) < 1.02)
    assert np.all(convergence.split_rhat(apart) > 1.5)
    assert np.all(convergence.ess_bulk(agree) > 1500)       # 6400 draws, τ = 3
    assert np.all(convergence.ess_bulk(apart) < 200)
    assert np.all(convergence.ess_tail(apart) < 0.5 * convergence.ess_tail(agree))


def test_one_chain_compares_its_halves():
    rng = np.random.default_rng(4)
    stationary = ar1_chains(1, 2000, 2, 0.5, rng)
    drifting = stationary + np.linspace(0, 3, 2000)[None, :, None]
    assert np.all(convergence.split_rhat(stationary) < 1.02)
    assert np.all(convergence.split_rhat(drifting) > 1.3)


def test_independent_draws_give_about_the_draw_count():
    chains = np.random.default_rng(5).standard_normal((16, 500, 4))
    assert np.all(np.abs(convergence.ess_bulk(chains) / 8000 - 1) < 0.15)


def test_constant_dimension_counts_every_draw():
    chains = np.random.default_rng(6).standard_normal((4, 50, 2))
    chains[:, :, 1] = 2.0
    assert convergence.ess_bulk(chains)[1] == 200
    assert np.isnan(convergence.split_rhat(chains)[1])


@pytest.mark.parametrize("shape", [(10, 3), (2, 3, 4, 5), (4, 3, 2), (0, 10, 2)])
def test_bad_shapes_are_refused(shape):
    with pytest.raises(InputError, match="chains must have shape"):
        convergence.ess_bulk(np.zeros(shape))


def test_ranks_average_ties_and_summary_is_the_three():
    from scipy.stats import rankdata

    v = np.random.default_rng(8).integers(0, 5, (3, 200)).astype(float)   # many ties
    np.testing.assert_array_equal(convergence._ranks(v), rankdata(v, axis=1))
    chains = ar1_chains(8, 120, 3, 0.7, np.random.default_rng(9))
    both = convergence.summary(chains)
    np.testing.assert_array_equal(both["rhat"], convergence.split_rhat(chains))
    np.testing.assert_array_equal(both["ess_bulk"], convergence.ess_bulk(chains))
    np.testing.assert_array_equal(both["ess_tail"], convergence.ess_tail(chains))


def test_unmixed_flags_frames_above_the_threshold():
    per_frame = np.array([1.01, 1.3, np.nan, 1.1])
    np.testing.assert_array_equal(convergence.unmixed(per_frame), [False, True, False, False])
    per_dimension = np.array([[1.0, 1.02], [1.0, 1.2], [np.nan, np.nan]])
    np.testing.assert_array_equal(convergence.unmixed(per_dimension), [False, True, False])
