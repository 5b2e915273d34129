"""The MAP tracker: first frames, missing frames, errors, and accuracy on a short
held-out walk segment (observed from simulated keypoints)."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from sgprob.densities import PhasedRootDrift
from sgprob.errors import InputError
from sgprob.inference import map as map_backend
from sgprob.mocap import PoseLayout, read_amc, read_asf
from sgprob.models import SGPLVM
from sgprob.observations import Observations, simulate
from sgprob.results import evaluate

KEYPOINTS = ["lfemur", "rfemur", "ltibia", "rtibia", "head", "lwrist", "rwrist"]
# Fewer starts and iterations than the defaults keep the suite fast; the benchmark uses the defaults.
FAST = map_backend.MapConfig(n_starts=1, maxiter=40)


@pytest.fixture(scope="module")
def walk(cmu_dir):
    """A walk prior (SGPLVM, q=2) trained on one cycle of 35_01 and a bundle-like object."""
    skeleton = read_asf(cmu_dir / "35" / "35.asf")
    motion = read_amc(cmu_dir / "35" / "35_01.amc", skeleton)
    train = motion.frames(0, 140)
    layout = PoseLayout.from_motion(train)
    poses = layout.split(train.channels[np.round(np.linspace(0, 139, 30)).astype(int)])[1]
    prior = SGPLVM().fit(poses, latent_dim=2)
    bundle = SimpleNamespace(prior=prior, skeleton=skeleton, layout=layout, training_poses=poses)
    return bundle, motion


@pytest.fixture(scope="module")
def walk_obs(walk):
    bundle, motion = walk
    # 10 frames at 30 fps of the next walk cycle, seen from the side.
    return simulate(motion, KEYPOINTS, camera="side", noise=3.0, rng=1, start=142, stop=182, step=4,
                    layout=bundle.layout)


def test_track_shapes_and_accuracy(walk, walk_obs):
    bundle, _ = walk
    obs, truth = walk_obs
    result = map_backend.track(bundle, obs, config=FAST)
    T, J = truth.joints3d.shape[:2]
    assert result.joints3d.shape == (T, J, 3)
    assert result.latent.shape == (T, 2) and result.pose.shape == (T, bundle.training_poses.shape[1])
    assert result.root.shape == (T, 6) and result.backend == "map" and result.prior == "sgplvm"
    assert np.all(np.isfinite(result.log_posterior)) and np.all(result.runtime_s > 0)
    assert result.extras["missing_frames"].size == 0
    metrics = evaluate(truth, result)
    # The next cycle of the exemplar walk, 3 px noise: measured 32 mm (no prior: 125 mm).
    assert metrics["mpjpe_mm"] < 50.0, metrics
    no_prior = map_backend.track(bundle, obs, use_prior=False, config=FAST)
    assert no_prior.prior == "none" and no_prior.latent is None
    assert evaluate(truth, no_prior)["root_relative_mpjpe_mm"] > 2 * metrics["root_relative_mpjpe_mm"]


def test_missing_frames_are_predicted_and_flagged(walk, walk_obs):
    bundle, _ = walk
    obs, truth = walk_obs
    uv = obs.uv.copy()
    conf = obs.confidence.copy()
    uv[[0, 6]] = np.nan
    conf[[0, 6]] = 0.0
    uv[7, :5] = np.nan  # partially observed frame: tracked normally
    holes = Observations(fps=obs.fps, image_size=obs.image_size, camera=obs.camera, keypoints=obs.keypoints,
                         uv=uv, confidence=conf, init=obs.init)
    result = map_backend.track(bundle, holes, config=FAST)
    np.testing.assert_array_equal(result.extras["missing_frames"], [0, 6])
    assert np.all(np.isfinite(result.joints3d))
    # A single missing frame mid-walk is bridged by the dynamics, not lost.
    err = np.linalg.norm(result.joints3d - truth.joints3d, axis=-1).mean(axis=1) * 1000
    assert err[6] < 150.0, err


def test_step_is_functional_and_validates(walk, walk_obs):
    bundle, _ = walk
    obs, _ = walk_obs
    state = map_backend.init(bundle, obs, config=FAST)
    first = map_backend.step(state, obs.uv[0], obs.confidence[0])
    again = map_backend.step(state, obs.uv[0], obs.confidence[0])
    assert state.t == 0 and state.estimate is None and first.t == 1
    np.testing.assert_array_equal(first.estimate.theta, again.estimate.theta)
    with pytest.raises(InputError):
        map_backend.step(first, obs.uv[1][:-1], obs.confidence[1])


def test_bad_observations_raise_input_error(walk, walk_obs):
    bundle, _ = walk
    obs, _ = walk_obs
    unknown = Observations(fps=obs.fps, image_size=obs.image_size, camera=obs.camera,
                           keypoints=["lfemur", "no_such_joint"] + obs.keypoints[2:], uv=obs.uv,
                           confidence=obs.confidence, init=obs.init)
    with pytest.raises(InputError, match="no_such_joint"):
        map_backend.track(bundle, unknown)
    few = obs.confidence.copy()
    few[:, 3:] = 0.0
    unplaceable = Observations(fps=obs.fps, image_size=obs.image_size, camera=obs.camera, keypoints=obs.keypoints,
                               uv=obs.uv, confidence=few, init=None)
    with pytest.raises(InputError, match="init.*4 visible keypoints"):
        map_backend.init(bundle, unplaceable)


def test_the_exemplar_drift_comes_from_the_bundle_meta(walk, walk_obs, cmu_dir):
    """A bundle from sgprob.training carries its exemplar's root: the dynamics then damp the root velocity
    toward the walker's (~1.25 m/s forward); a hand-built bundle without it, or the config, damps to zero."""
    from sgprob.training import train_prior

    bundle, motion = walk
    obs, _ = walk_obs
    assert map_backend.init(bundle, obs, config=FAST).model.drift is None       # no meta
    trained = train_prior(motion, 0, 140, 30, kind="pca", latent_dim=2)
    drift = map_backend.init(trained, obs, config=FAST).model.drift
    assert 1.1 < np.linalg.norm(drift.velocity) < 1.4
    assert map_backend.init(trained, obs, config=replace(FAST, exemplar_drift=False)).model.drift is None
    # Frame 2's prediction moves the root on by (1 − κ) of the drift.
    state = map_backend.init(trained, obs, config=FAST)
    for t in range(2):
        state = map_backend.step(state, obs.uv[t], obs.confidence[t])
    model = state.model
    with_drift = map_backend.frame_posterior(model, obs.uv[2], obs.confidence[2], state.history).components[-1]
    without = map_backend.frame_posterior(replace(model, drift=None), obs.uv[2], obs.confidence[2],
                                          state.history).components[-1]
    G1 = state.history[-1][model.params.slices["G"]]
    np.testing.assert_allclose(with_drift.mean[:6] - without.mean[:6],
                               (1 - model.damping_G) * drift.per_frame(G1, 1 / obs.fps), atol=1e-12)
    # The Gaussian history (MCMC default, history="laplace") predicts with the same drift at its mean root.
    from sgprob.inference.history import GaussianHistory

    n = model.params.slices["y"].stop
    z = np.r_[state.history[-1][:n], state.history[-2][:n]]
    gaussian = GaussianHistory(z, 1e-4 * np.eye(2 * n), n)
    prediction, _, _, offset = map_backend.gaussian_dynamics(model, gaussian, state.history[-1])
    np.testing.assert_allclose(offset[:6], (1 - model.damping_G) * drift.per_frame(G1, 1 / obs.fps), atol=1e-12)
    np.testing.assert_allclose(prediction.mean_theta[:n], with_drift.mean_theta[:n], atol=1e-9)
    # exemplar_drift="phase": the same two predictions, now with the drift at the phase of the last two poses.
    phased = replace(model, drift=map_backend.exemplar_drift(trained, phased=True))
    y = model.params.slices["y"]
    step = phased.drift.per_frame(G1, 1 / obs.fps, state.history[-1][y], state.history[-2][y])
    dynamics = map_backend.frame_posterior(phased, obs.uv[2], obs.confidence[2], state.history).components[-1]
    np.testing.assert_allclose(dynamics.mean[:6] - without.mean[:6], (1 - model.damping_G) * step, atol=1e-12)
    offset = map_backend.gaussian_dynamics(phased, gaussian, state.history[-1])[3]
    np.testing.assert_allclose(offset[:6], (1 - model.damping_G) * step, atol=1e-12)
    assert isinstance(map_backend.init(trained, obs, config=replace(FAST, exemplar_drift="phase")).model.drift,
                      PhasedRootDrift)
    with pytest.raises(InputError, match="exemplar_drift"):
        replace(FAST, exemplar_drift="fast")


def test_without_init_the_root_is_placed_from_the_image(walk, walk_obs):
    """No ``init`` in the observations (the spec makes it optional): frame 0's root comes from the PnP
    placement of the training poses, and the track is as good as with the file's init."""
    bundle, _ = walk
    obs, truth = walk_obs
    # Frame 0 without its keypoints: the placement uses the first frame that has them.
    uv, conf = obs.uv.copy(), obs.confidence.copy()
    uv[0], conf[0] = np.nan, 0.0
    no_init = Observations(fps=obs.fps, image_size=obs.image_size, camera=obs.camera, keypoints=obs.keypoints,
                           uv=uv, confidence=conf, init=None)
    model = map_backend.init(bundle, no_init, config=FAST).model
    position, _ = bundle.skeleton.root_pose_from_channels(model.root_init)
    # A walker moves ~4 cm between frames 0 and 1; the placement is measured within a few cm of the truth.
    assert np.linalg.norm(position - truth.root[0, :3]) < 0.15
    with_init = Observations(fps=obs.fps, image_size=obs.image_size, camera=obs.camera, keypoints=obs.keypoints,
                             uv=uv, confidence=conf, init=obs.init)
    placed = evaluate(truth, map_backend.track(bundle, no_init, config=FAST))["mpjpe_mm"]
    given = evaluate(truth, map_backend.track(bundle, with_init, config=FAST))["mpjpe_mm"]
    assert placed < given + 10.0, (placed, given)


def _frame_3_search(bundle, obs):
    """The tracker's state after frames 0-2 of ``obs``, frame 3's posterior and a start for a search on it: the
    dynamics' prediction with the latent of frame 2 -> ``(state, posterior, start)``."""
    state = map_backend.init(bundle, obs, config=FAST)
    for t in range(3):
        state = map_backend.step(state, obs.uv[t], obs.confidence[t])
    posterior = map_backend.frame_posterior(state.model, obs.uv[3], obs.confidence[3], state.history)
    start = posterior.components[-1].mean_theta.copy()
    start[state.model.params.slices["x"]] = state.history[-1][state.model.params.slices["x"]]
    return state, posterior, start


def test_local_search_reaches_the_lbfgs_mode_and_the_doubt_test_widens(walk, walk_obs):
    bundle, _ = walk
    obs, _ = walk_obs
    state, posterior, start = _frame_3_search(bundle, obs)
    model = state.model
    theta, value, evals = map_backend._local_search(model, posterior, start)
    assert value == pytest.approx(posterior.logp(theta)) and value > posterior.logp(start)
    # Levenberg-Marquardt stops at a stationary point: the gradient is small against the curvature.
    _, grad, curv = posterior.logp_grad_and_curvature(theta)
    assert grad @ np.linalg.solve(curv, grad) < 2 * model.config.local_tol
    long_lbfgs = replace(model, config=replace(FAST, maxiter=200))
    _, lbfgs_value, lbfgs_evals = map_backend._lbfgs_search(long_lbfgs, posterior, start)
    assert lbfgs_value == pytest.approx(value, abs=0.05) and evals < lbfgs_evals
    # The wide search runs only when the local search ends doubt_margin below the reference.
    never = replace(state, model=replace(model, config=replace(FAST, doubt_margin=np.inf)))
    always = replace(state, model=replace(model, config=replace(FAST, doubt_margin=-np.inf, n_starts=3)))
    quick = map_backend.step(never, obs.uv[3], obs.confidence[3])
    wide = map_backend.step(always, obs.uv[3], obs.confidence[3])
    assert wide.n_evaluations - state.n_evaluations > quick.n_evaluations - state.n_evaluations
    assert wide.estimate.log_posterior >= quick.estimate.log_posterior - 1e-9
    assert quick.reference_logp is not None
    # The wide search keeps the best end point of the local searches from the n_starts best-ranked starts,
    # the first of which the local search has already run (each to its end: no search joins another's mode).
    wide_model = replace(model, config=replace(FAST, n_starts=3, join_nats=0.0))
    ranked = np.array([start, state.history[-1], state.history[-2], start])
    ends = [map_backend._local_search(wide_model, posterior, r) for r in ranked[:3]]
    best, best_value, n = map_backend._best_of(wide_model, posterior, ranked[1:3], best=ends[0][:2])
    assert best_value == max(e[1] for e in ends) and best_value == pytest.approx(posterior.logp(best))
    assert n == ends[1][2] + ends[2][2]


def test_a_search_that_joins_a_known_mode_stops_there(walk, walk_obs):
    """A search given an end point it is heading for stops early, below it; one that is not near it, or above
    it, runs to its own end. In a track, the searches of frames 0 and 1 then cost fewer evaluations and end
    where they did (the end points a joined search would have reached are within the local tolerance)."""
    bundle, _ = walk
    obs, _ = walk_obs
    state, posterior, start = _frame_3_search(bundle, obs)
    model = state.model
    known_theta, known_value, _ = map_backend._local_search(model, posterior, start)
    other = start + 0.02 * np.random.default_rng(0).standard_normal(start.shape)
    full = map_backend._local_search(model, posterior, other)
    assert abs(full[1] - known_value) < 0.1           # the same mode
    joined = map_backend._local_search(model, posterior, other, (known_theta, known_value))
    assert joined[2] < full[2] and joined[1] < known_value
    for known in ((known_theta + 1.0, known_value + 100.0),      # far away
                  (known_theta, posterior.logp(other) - 1.0)):  # below every point of the search
        not_joined = map_backend._local_search(model, posterior, other, known)
        np.testing.assert_array_equal(not_joined[0], full[0])
    never = replace(FAST, join_nats=0.0)
    exhaustive, joining = (map_backend.track(bundle, obs, config=c) for c in (never, FAST))
    assert joining.extras["n_evaluations"] < exhaustive.extras["n_evaluations"]
    np.testing.assert_allclose(joining.joints3d, exhaustive.joints3d, atol=0.01)
    with pytest.raises(InputError, match="join_nats"):
        replace(FAST, join_nats=-1.0)


def test_local_search_takes_no_step_where_the_damped_curvature_is_not_positive_definite(walk, walk_obs):
    """The Cholesky solve of the damped Gauss-Newton system fails on an indefinite curvature (which a
    Gauss-Newton curvature never is, but round-off could make it): more damping, and no step, not a crash."""
    bundle, _ = walk
    obs, _ = walk_obs
    model = map_backend.init(bundle, obs, config=FAST).model
    evaluated = []

    class Indefinite:
        def logp_grad_and_curvature(self, theta):
            evaluated.append(theta)
            return 0.0, np.ones(len(theta)), -np.eye(len(theta))

    start = np.zeros(model.params.size)
    theta, value, evals = map_backend._local_search(model, Indefinite(), start)
    np.testing.assert_array_equal(theta, start)
    assert value == 0.0 and evals == 1 and len(evaluated) == 1


def test_root_fits_place_every_training_pose_at_its_best_root(walk, walk_obs):
    """Frame 0's root-only fits (PnP from the init root): each training pose ends at a stationary point of
    the image term in G - the Gauss-Newton decrement is ~0 - and most gain over the start; y and x are kept."""
    bundle, _ = walk
    obs, _ = walk_obs
    model = map_backend.init(bundle, obs, config=FAST).model
    likelihood = map_backend.frame_posterior(model, obs.uv[0], obs.confidence[0]).components[0]
    fitted = map_backend._fit_roots(model, likelihood, model.root_init)
    start = map_backend._pack(model, np.broadcast_to(model.root_init, (len(fitted), 6)), model.train_y,
                              model.train_x)
    np.testing.assert_array_equal(fitted[:, 6:], start[:, 6:])
    gain = likelihood.logp_batch(fitted) - likelihood.logp_batch(start)
    assert np.all(gain >= 0) and np.median(gain) > 1.0
    sl = model.params.slices["G"]
    decrement = []
    for theta in fitted:
        _, grad, curv = likelihood.logp_grad_and_curvature(theta)
        decrement.append(grad[sl] @ np.linalg.solve(curv[sl, sl], grad[sl]))
    # From the walk's init root a couple of poses end where OpenCV's iterations stopped (far from the image's
    # answer, e.g. turned half round); the best-fitting poses, which the tracker keeps, are converged.
    assert np.mean(np.array(decrement) < 1e-3) > 0.9
    best = np.argsort(-likelihood.logp_batch(fitted))[: model.config.init_candidates]
    assert np.all(np.array(decrement)[best] < 1e-3)
    # With fewer than 4 visible keypoints PnP is not defined: every pose keeps the start.
    blind = likelihood.with_observations(obs.uv[0], np.r_[np.ones(3), np.zeros(len(obs.confidence[0]) - 3)])
    kept = map_backend._fit_roots(model, blind, model.root_init)
    np.testing.assert_array_equal(kept, start)


def test_root_damping_per_translation_and_rotation(walk, walk_obs):
    bundle, _ = walk
    obs, _ = walk_obs
    model = map_backend.init(bundle, obs, config=replace(FAST, damping_G=(0.5, 1.0))).model
    np.testing.assert_array_equal(model.damping_G, [0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
    rng = np.random.default_rng(0)
    prev2, prev1 = rng.standard_normal((2, model.params.size))
    dynamics = map_backend.frame_posterior(model, obs.uv[2], obs.confidence[2], history=(prev2, prev1)).components[-1]
    np.testing.assert_allclose(dynamics.mean[:6], prev1[:6] + model.damping_G * (prev1[:6] - prev2[:6]))
    np.testing.assert_array_equal(map_backend.init(bundle, obs, config=FAST).model.damping_G, np.full(6, FAST.damping_G))
    with pytest.raises(InputError, match="damping_G"):
        map_backend.init(bundle, obs, config=replace(FAST, damping_G=(0.5, 1.0, 1.0)))


def test_heavy_tailed_rotation_reaches_the_frame_posterior(walk, walk_obs):
    bundle, _ = walk
    obs, _ = walk_obs
    model = map_backend.init(bundle, obs, config=replace(FAST, rotation_df=4.0)).model
    rng = np.random.default_rng(0)
    prev2, prev1 = rng.standard_normal((2, model.params.size))
    dynamics = map_backend.frame_posterior(model, obs.uv[2], obs.confidence[2], history=(prev2, prev1)).components[-1]
    assert dynamics.rotation_df == 4.0
    result = map_backend.track(bundle, obs.first_frames(6), config=replace(FAST, rotation_df=4.0))
    assert np.all(np.isfinite(result.joints3d))
    with pytest.raises(InputError, match="rotation_df"):
        replace(FAST, rotation_df=0.0)


def test_laplace_history(walk, walk_obs):
    """history="laplace": frame 0 (no dynamics) is the same as with the MAP history, later frames are
    conditioned on the propagated Gaussian (a different track, still far better than no prior; which
    history is more accurate is the benchmark's question: on this short segment the MAP history's, 32
    against 51 mm), missing frames included; the state carries a two-frame Gaussian whose covariance is
    positive definite."""
    bundle, _ = walk
    obs, truth = walk_obs
    laplace = replace(FAST, history="laplace")
    by_map = map_backend.track(bundle, obs, config=FAST)
    result = map_backend.track(bundle, obs, config=laplace)
    np.testing.assert_allclose(result.joints3d[0], by_map.joints3d[0])
    assert not np.allclose(result.joints3d[2:], by_map.joints3d[2:])
    no_prior = map_backend.track(bundle, obs, use_prior=False, config=laplace)
    assert 2 * evaluate(truth, result)["root_relative_mpjpe_mm"] < evaluate(truth, no_prior)["root_relative_mpjpe_mm"]
    state = map_backend.init(bundle, obs, config=laplace)
    for t in range(3):
        state = map_backend.step(state, obs.uv[t], obs.confidence[t])
    assert state.gaussian.frames == 2 and np.all(np.linalg.eigvalsh(state.gaussian.cov) > 0)
    uv, conf = obs.uv.copy(), obs.confidence.copy()
    uv[[0, 6]], conf[[0, 6]] = np.nan, 0.0
    holes = Observations(fps=obs.fps, image_size=obs.image_size, camera=obs.camera, keypoints=obs.keypoints,
                         uv=uv, confidence=conf, init=obs.init)
    bridged = map_backend.track(bundle, holes, config=laplace)
    np.testing.assert_array_equal(bridged.extras["missing_frames"], [0, 6])
    assert np.all(np.isfinite(bridged.joints3d))
    with pytest.raises(InputError):
        map_backend.MapConfig(history="smoothed")
