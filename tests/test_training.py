"""Priors learned for tracking (sgprob.training.train_prior)."""

import numpy as np
import pytest

from sgprob.errors import InputError
from sgprob.mocap import read_bvh
from sgprob.models.sgplvm import DEFAULT_SEPARATION, default_active_size
from sgprob.resources_path import resource_path
from sgprob.training import TRACKING_ACTIVE_MAX, tracking_active_size, train_prior


@pytest.fixture(scope="module")
def swing():
    return read_bvh(resource_path("synthetic_golf.bvh"))


def test_tracking_prior_keeps_every_training_pose_active(swing):
    bundle = train_prior(swing, 0, 400, 25, rng=0)
    prior, Y = bundle.prior, bundle.training_poses
    assert len(Y) == 25 and len(prior.active) > default_active_size(25)
    # The fit leaves out repeated poses (within DEFAULT_SEPARATION RMS of a kept one); every other pose is active.
    for i in np.setdiff1d(np.arange(25), prior.active):
        rms = np.sqrt(((Y[prior.active] - Y[i]) ** 2).mean(axis=1))
        assert rms.min() <= DEFAULT_SEPARATION


def test_tracking_prior_active_set_is_settable_and_capped(swing):
    assert len(train_prior(swing, 0, 400, 25, active_set=10, rng=0).prior.active) == 10
    assert tracking_active_size(TRACKING_ACTIVE_MAX + 60) == TRACKING_ACTIVE_MAX
    assert tracking_active_size(7) == 7
    with pytest.raises(InputError, match="exceeds"):
        train_prior(swing, 0, 400, 25, active_set=26, rng=0)


def test_pca_tracking_prior_is_unaffected(swing):
    a = train_prior(swing, 0, 400, 25, kind="pca", rng=0).prior
    b = train_prior(swing, 0, 400, 25, kind="pca", active_set=5, rng=0).prior
    assert np.array_equal(a.W, b.W)
