"""SGPLVM on the real CMU data: generalisation and no degenerate length scale."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from sgprob.mocap import Motion, PoseLayout, read_amc, read_asf, read_bvh, read_gpmat_mat
from sgprob.models import PPCA, SGPLVM

pytestmark = pytest.mark.data


def rms_deg(a, b):
    return float(np.rad2deg(np.sqrt(np.mean((a - b) ** 2))))


@pytest.fixture(scope="module")
def golf(cmu_dir):
    """Training poses (35 of frames 80-400), all frames' poses, training frame indices."""
    motion = read_bvh(cmu_dir / "golf" / "cmuGolf.bvh")
    idx = np.round(np.linspace(80, 400, 35)).astype(int)
    layout = PoseLayout.from_motion(Motion(motion.skeleton, motion.channels[idx], motion.fps))
    full = layout.split(motion.channels)[1]
    return full[idx], full, idx


@pytest.fixture(scope="module")
def walk(cmu_dir):
    """One cycle of 35_01 (139 poses, 120 fps) and every 4th frame of the walks 35_02..35_16."""
    skeleton = read_asf(cmu_dir / "35" / "35.asf")
    train = read_amc(cmu_dir / "35" / "35_01.amc", skeleton).frames(0, 139)
    layout = PoseLayout.from_motion(train)
    mat = cmu_dir / "35" / "cmu35WalkJog.mat"
    test = np.vstack([read_gpmat_mat(mat, skeleton, trial=f"35_{k:02d}").channels[::4]
                      for k in range(2, 17)])
    return layout.split(train.channels)[1], layout.split(test)[1]


def fit(cls, Y, q):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return cls().fit(Y, latent_dim=q)


@pytest.fixture(scope="module")
def golf_models(golf):
    return {q: fit(SGPLVM, golf[0], q) for q in (2, 3)}


def segment_errors(model, full, idx):
    """Per pair of consecutive training poses: RMS degrees between f(latent midpoint) and the
    held-out frame halfway between them."""
    mid = (idx[:-1] + idx[1:]) // 2
    f = model.predict(0.5 * (model.X[:-1] + model.X[1:]))[0]
    return np.rad2deg(np.sqrt(((f - full[mid]) ** 2).mean(1)))


def test_golf_interpolation_q3(golf, golf_models):
    """No degenerate length scale: every latent midpoint reconstructs its in-between frame."""
    _, full, idx = golf
    err = segment_errors(golf_models[3], full, idx)
    linear = np.rad2deg(np.sqrt(((0.5 * (full[idx[:-1]] + full[idx[1:]])
                                  - full[(idx[:-1] + idx[1:]) // 2]) ** 2).mean(1)))
    assert np.sqrt((err ** 2).mean()) < 1.5  # measured 0.65; linear pose interpolation 0.60
    assert err.max() < 3.0
    assert np.median(err) < 1.5 * np.median(linear) + 0.2
    # and it is not just returning the mean pose
    mean_err = rms_deg(golf_models[3].mean, full[(idx[:-1] + idx[1:]) // 2])
    assert np.sqrt((err ** 2).mean()) < 0.1 * mean_err


def test_golf_interpolation_q2(golf, golf_models):
    """In 2-D the swing's latent curve has one fold (measured: 1 of 34 segments off by 15
    degrees); every other midpoint interpolates."""
    _, full, idx = golf
    err = segment_errors(golf_models[2], full, idx)
    assert np.median(err) < 1.0
    assert (err > 3.0).sum() <= 1


@pytest.mark.parametrize("q", [2, 3])
def test_golf_heldout_beats_pca(golf, golf_models, q):
    train, full, idx = golf
    test = full[np.setdiff1d(np.arange(80, 401), idx)]
    sg = golf_models[q]
    pca = fit(PPCA, train, q)
    err_sg = rms_deg(sg.predict(sg.infer_latent(test))[0], test)
    err_pca = rms_deg(pca.predict(pca.infer_latent(test))[0], test)
    assert err_sg < 0.5 * err_pca  # measured 0.63 vs 4.2 (q=2), 0.54 vs 3.1 (q=3)
    assert 1 / np.sqrt(sg.gamma) > np.median(np.linalg.norm(np.diff(sg.X, axis=0), axis=1))


@pytest.mark.parametrize("q", [2, 3])
def test_walk_other_trials_beat_pca(walk, q):
    train, test = walk
    sg = fit(SGPLVM, train, q)
    pca = fit(PPCA, train, q)
    err_sg = rms_deg(sg.predict(sg.infer_latent(test))[0], test)
    err_pca = rms_deg(pca.predict(pca.infer_latent(test))[0], test)
    assert err_sg < err_pca
