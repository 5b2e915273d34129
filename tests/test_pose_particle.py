"""The particle-filter tracking backend (sgprob.inference.pose_particle) on the shipped synthetic golf swing:
coordinates and potentials, the importance weights of the mixture proposals, outputs, reproducibility,
the global RNG, missing frames, more particles vs fewer, and the CLI end to end."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sgprob.cli import main
from sgprob.densities import PosePrior
from sgprob.errors import InputError
from sgprob.inference import map as map_backend
from sgprob.inference import particle
from sgprob.inference import pose_particle as pp
from sgprob.inference.coordinates import DeltaCoordinates
from sgprob.mocap import read_bvh
from sgprob.observations import simulate
from sgprob.resources_path import resource_path
from sgprob.results import evaluate, load_result
from sgprob.training import train_prior

KEYPOINTS = ["LeftLeg", "RightLeg", "LeftFoot", "RightFoot", "Head_end", "LeftHand", "RightHand"]
# A cheaper guiding MAP tracker for frames 0-1 keeps the suite fast; the benchmark uses the defaults.
FAST_MAP = map_backend.MapConfig(n_starts=1, maxiter=20, init_candidates=1)


def config(**kwargs) -> pp.PFConfig:
    return pp.PFConfig(map_config=FAST_MAP, **kwargs)


@pytest.fixture(scope="module")
def golf():
    motion = read_bvh(resource_path("synthetic_golf.bvh"))
    bundle = train_prior(motion, 0, 400, 25, rng=0)
    # 10 frames at 30 fps of the backswing, between training poses.
    obs, truth = simulate(motion, KEYPOINTS, camera="face", noise=3.0, rng=0, start=82, stop=122, step=4)
    return bundle, obs, truth


@pytest.fixture(scope="module")
def golf_result(golf):
    bundle, obs, _ = golf
    return pp.track(bundle, obs, rng=5, n_particles=300, config=config())


def test_to_theta_and_potential_match_the_densities(golf):
    bundle, obs, _ = golf
    state = pp.init(bundle, obs, config=config(latent_prior="gaussian"))
    model = state.model
    rng = np.random.default_rng(0)
    n = 50
    phi = np.zeros((n, model.params.size))
    sl = model.params.slices
    phi[:, sl["G"]] = model.root_init + 0.01 * rng.standard_normal((n, 6))
    phi[:, sl["y"]] = rng.standard_normal((n, model.params.sizes[1]))
    phi[:, sl["x"]] = bundle.prior.X[rng.integers(0, len(bundle.prior.X), n)] + 0.1 * rng.standard_normal((n, 2))
    theta = pp.to_theta(model, phi)
    coords = DeltaCoordinates(bundle.prior, model.params)
    np.testing.assert_allclose(theta, coords.to_theta(phi), atol=1e-12)
    np.testing.assert_allclose(pp._to_phi(model, theta[7]), phi[7], atol=1e-9)
    # With the Gaussian latent prior the potential is eq. 5 in (δ, x), i.e. PosePrior(variance_weight=0) at θ.
    reference = PosePrior(bundle.prior, model.params, 0.0).logp_batch(theta)
    potential = pp._prior_potential(model, phi)
    np.testing.assert_allclose(potential - potential[0], reference - reference[0], atol=1e-8)


def test_kde_latent_density_is_normalised(golf):
    bundle, obs, _ = golf
    model = pp.init(bundle, obs, config=config()).model
    sample, log_density = model.latent_kde
    lo, hi = bundle.prior.X.min(0) - 1.0, bundle.prior.X.max(0) + 1.0
    g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 400), np.linspace(lo[1], hi[1], 400)), -1).reshape(-1, 2)
    cell = np.prod((hi - lo) / 399)
    assert np.exp(log_density(g)).sum() * cell == pytest.approx(1.0, abs=0.01)
    draws = sample(20000, np.random.default_rng(1))
    np.testing.assert_allclose(draws.mean(0), bundle.prior.X.mean(0), atol=0.03)


def test_mixture_proposal_weights_are_correct_importance_weights(golf):
    """E_q[exp(correction) h] = E_dyn[h]: the MAP-guided mixture (with the latent jumps) reweights to the
    dynamics for every ancestor, whichever component a particle came from."""
    bundle, obs, _ = golf
    model = pp.init(bundle, obs, config=config(latent_jump=0.2)).model
    n = 100_000
    sl = model.params.slices
    ancestor = np.zeros(model.params.size)
    ancestor[sl["G"]] = model.root_init
    ancestor[sl["x"]] = bundle.prior.X[3]
    previous = ancestor.copy()
    previous[sl["x"]] -= 0.05
    guide = ancestor.copy()
    guide[sl["G"]] += 1.5 * model.sigma[sl["G"]]
    guide[sl["x"]] += 0.1
    particles = np.broadcast_to(ancestor, (n, ancestor.size)).copy()
    prev = np.broadcast_to(previous, (n, ancestor.size)).copy()
    dyn = pp._dynamics_proposal(model, False, None, 0.0)[0](particles, prev, np.random.default_rng(2))
    mixed, correction = pp._dynamics_proposal(model, False, guide, 0.3)[0](particles, prev, np.random.default_rng(3))
    w = np.exp(correction)
    assert w.mean() == pytest.approx(1.0, abs=0.02)
    gx = np.r_[np.arange(6), np.arange(model.params.size)[sl["x"]]]
    for col in gx:
        scale = dyn[:, col].std()
        assert np.average(mixed[:, col], weights=w) == pytest.approx(dyn[:, col].mean(), abs=0.03 * scale)
        assert np.sqrt(np.cov(mixed[:, col], aweights=w)) == pytest.approx(scale, rel=0.05)
    # Without the correction the guided particles bias the proposal towards the guide.
    assert abs(mixed[:, 0].mean() - dyn[:, 0].mean()) > 0.2 * dyn[:, 0].std()


@pytest.mark.parametrize("drift", [True, "phase"])
def test_log_transition_is_the_dynamics_density(golf, drift):
    """The resample-move target's dynamics term, recomputed from the model's sigmas, damping and the
    latent-jump mixture, for particles of two different ancestors (rows permuted by ``ancestors``); with the
    phase drift, each particle's drift from its own last two poses, one particle at a time."""
    bundle, obs, _ = golf
    model = pp.init(bundle, obs, config=pp.PFConfig(map_config=dataclasses.replace(FAST_MAP, exemplar_drift=drift),
                                                    latent_jump=0.2)).model
    sl = model.params.slices
    rng = np.random.default_rng(7)
    n, dim = 6, model.params.size
    particles = rng.standard_normal((n, dim)) * 0.1
    particles[:, sl["G"]] += model.root_init
    prev = particles + 0.01 * rng.standard_normal((n, dim))
    propose, log_transition = pp._dynamics_proposal(model, False, None, 0.0)
    new = propose(particles, prev, rng)
    ancestors = rng.permutation(n)
    mean = particles + model.damping * (particles - prev)
    # The root's velocity decays toward the exemplar's (the golf bundle carries its training root).
    assert model.drift is not None
    if drift == "phase":
        y, dt = sl["y"], model.frame_time
        pose, before = pp.to_theta(model, particles)[:, y], pp.to_theta(model, prev)[:, y]
        step = np.array([model.drift.per_frame(particles[i, sl["G"]], dt, pose[i], before[i]) for i in range(n)])
        assert np.abs(step - model.drift.per_frame(particles[:, sl["G"]], dt)).max() > 1e-6   # not the mean drift
    else:
        step = model.drift.per_frame(particles[:, sl["G"]], model.frame_time)
    mean[:, sl["G"]] += (1 - model.damping[sl["G"]]) * step
    mean = mean[ancestors]
    z = (new - mean) / model.sigma
    log_n = lambda cols: -0.5 * np.sum(z[:, cols] ** 2, 1) - np.sum(np.log(model.sigma[cols])) \
        - 0.5 * len(cols) * np.log(2 * np.pi)
    cols_x = np.arange(dim)[sl["x"]]
    log_x = np.logaddexp(np.log(0.8) + log_n(cols_x), np.log(0.2) + model.latent_kde[1](new[:, cols_x]))
    expected = log_n(np.r_[np.arange(6), np.arange(dim)[sl["y"]]]) + log_x
    np.testing.assert_allclose(log_transition(new, ancestors), expected, rtol=1e-10)


def test_root_damping_and_noise_per_translation_and_rotation(golf):
    bundle, obs, _ = golf
    model = pp.init(bundle, obs, config=config(damping_G=(0.5, 1.0), sigma_G=(0.02, 0.04))).model
    np.testing.assert_array_equal(model.damping[:6], [0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(model.sigma[:6], [0.02, 0.02, 0.02, 0.04, 0.04, 0.04])
    with pytest.raises(InputError, match="damping_G"):
        pp.init(bundle, obs, config=config(damping_G=(0.5, 1.0, 1.0)))


def test_resample_move_restores_particle_diversity(golf):
    """Without the move a resampled set holds copies of a few ancestors; with it most particles differ,
    and the filter is still reproducible from its seed."""
    bundle, obs, _ = golf
    distinct = {}
    for steps in (0, 3):
        state = pp.init(bundle, obs, config=config(n_particles=200, move_steps=steps))
        rng = np.random.default_rng(1)
        for t in range(4):
            state, _ = pp.step(state, obs.uv[t], obs.confidence[t], rng)
        distinct[steps] = len(np.unique(state.particles.particles, axis=0))
    assert distinct[3] > 2 * distinct[0], distinct
    again = pp.track(bundle, obs, rng=3, n_particles=100, config=config(move_steps=2))
    once = pp.track(bundle, obs, rng=3, n_particles=100, config=config(move_steps=2))
    np.testing.assert_array_equal(again.joints3d, once.joints3d)
    with pytest.raises(InputError):
        config(move_steps=-1)


def test_first_frame_weights_reweight_to_the_broad_distribution(golf):
    """Frame 0: exp(correction) · N(δ; 0, I) · KDE(x) is the weight that turns the guided mixture into
    the broad distribution p0(G) N(δ; 0, I) KDE(x)."""
    bundle, obs, _ = golf
    model = pp.init(bundle, obs, config=config()).model
    sl = model.params.slices
    n = 100_000
    guide = np.zeros(model.params.size)
    guide[sl["G"]] = model.root_init + 0.1
    guide[sl["x"]] = bundle.prior.X[5]
    phi, correction = pp._first_proposal(model, guide)(np.zeros((n, model.params.size)), None,
                                                       np.random.default_rng(4))
    D = model.params.sizes[1]
    log_w = correction - 0.5 * np.sum(phi[:, sl["y"]] ** 2, 1) - 0.5 * D * np.log(2 * np.pi) \
        + model.latent_kde[1](phi[:, sl["x"]])
    w = np.exp(log_w)
    assert w.mean() == pytest.approx(1.0, abs=0.03)
    np.testing.assert_allclose(np.average(phi[:, sl["G"]], weights=w, axis=0), model.root_init,
                               atol=0.03 * max(model.config.init_sigma_G))
    np.testing.assert_allclose(np.average(phi[:, sl["x"]], weights=w, axis=0), bundle.prior.X.mean(0), atol=0.05)


def test_outputs_follow_the_result_spec(golf, golf_result, tmp_path):
    bundle, obs, truth = golf
    r = golf_result
    T, J = obs.uv.shape[0], len(bundle.skeleton.names)
    assert r.backend == "pf" and r.prior == "sgplvm"
    assert r.joints3d.shape == r.joints3d_q05.shape == r.joints3d_q95.shape == (T, J, 3)
    assert r.latent.shape == (T, 2) and r.pose.shape == (T, bundle.training_poses.shape[1])
    assert r.root.shape == (T, 6) and r.log_posterior.shape == (T,) and np.all(np.isfinite(r.log_posterior))
    assert np.all(r.runtime_s > 0)
    assert r.extras["ess"].shape == (T,) and np.all((r.extras["ess"] >= 1 - 1e-9) & (r.extras["ess"] <= 300 + 1e-9))
    assert r.extras["resampled"].dtype == bool and r.extras["resampled"].shape == (T,)
    assert r.extras["samples3d"].shape == (T, 100, J, 3)
    assert r.extras["missing_frames"].size == 0
    assert np.all(r.joints3d_q05 <= r.joints3d_q95)
    # The mean lies within the particle cloud: inside [q05, q95] for the large majority of coordinates,
    # except where one particle carries most of the weight (ESS < 1.5; 21 of 160 frames over rng seeds
    # 5-20): there the interval collapses onto it and the mean, pulled by the others, lies just outside.
    inside = (r.joints3d >= r.joints3d_q05 - 1e-9) & (r.joints3d <= r.joints3d_q95 + 1e-9)
    spread = r.extras["ess"] >= 1.5
    assert spread.sum() >= T // 2 and inside[spread].mean() > 0.9
    # root = root_pose_from_channels of the mean G, consistent with the root joint's mean position.
    np.testing.assert_allclose(r.root[:, :3], r.joints3d[:, 0], atol=0.02)
    # Samples are draws of the same distribution: their spread brackets the interval.
    assert np.all(np.abs(r.extras["samples3d"].mean(1) - r.joints3d) < 0.05)
    path = r.save(tmp_path / "pf.npz")
    back = load_result(path)
    np.testing.assert_array_equal(back.joints3d_q95, r.joints3d_q95)
    np.testing.assert_array_equal(back.extras["resampled"], r.extras["resampled"])
    m = evaluate(truth, r)
    assert m["mpjpe_mm"] < 120 and 0 <= m["coverage_90"] <= 1


def test_reproducible_from_a_seed_and_global_rng_untouched(golf, golf_result):
    bundle, obs, _ = golf
    np.random.seed(1234)
    before = np.random.get_state()
    again = pp.track(bundle, obs, rng=5, n_particles=300, config=config())
    after = np.random.get_state()
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:]
    np.testing.assert_array_equal(again.joints3d, golf_result.joints3d)
    np.testing.assert_array_equal(again.extras["ess"], golf_result.extras["ess"])
    np.testing.assert_array_equal(again.extras["samples3d"], golf_result.extras["samples3d"])
    other = pp.track(bundle, obs, rng=6, n_particles=300, config=config())
    assert not np.allclose(other.joints3d, golf_result.joints3d)


def test_missing_frames_are_propagated_and_flagged(golf):
    bundle, obs, _ = golf
    missing = dataclasses.replace(obs, uv=obs.uv.copy(), confidence=obs.confidence.copy())
    missing.uv[[0, 5, 6]] = np.nan
    missing.confidence[[0, 5, 6]] = 0.0
    r = pp.track(bundle, missing, rng=5, n_particles=300, config=config())
    np.testing.assert_array_equal(r.extras["missing_frames"], [0, 5, 6])
    assert np.all(np.isfinite(r.joints3d)) and np.all(np.isfinite(r.joints3d_q95))
    width = (r.joints3d_q95 - r.joints3d_q05).mean(axis=(1, 2))
    # No image: the uncertainty grows through the gap and shrinks again once keypoints return.
    assert width[6] > width[4] and width[8] < width[6]
    assert width[0] > width[2]


@pytest.mark.parametrize("use_prior", [True, False])
def test_blank_first_frames_start_the_filter_on_the_first_frame_with_keypoints(golf, use_prior):
    """Frames 0 and 1 without keypoints report the frame-0 prior (flat weights: nothing to weigh them by, the
    root around init); the MAP-guided start is on frames 2 and 3, so the filter tracks from there. Before, frame
    2 was a bootstrap step from the broad prior cloud and the track stayed ~1 m off for the rest of the
    sequence (external audit); without a prior, a blank frame 0 collapsed onto one particle."""
    bundle, obs, truth = golf
    blank = dataclasses.replace(obs, uv=obs.uv.copy(), confidence=obs.confidence.copy())
    blank.uv[:2] = np.nan
    blank.confidence[:2] = 0.0
    r = pp.track(bundle, blank, use_prior=use_prior, rng=5, n_particles=300, config=config())
    np.testing.assert_array_equal(r.extras["missing_frames"], [0, 1])
    np.testing.assert_allclose(r.extras["ess"][:2], 300)
    np.testing.assert_allclose(r.root[:2, :3], np.tile(blank.init.root_position, (2, 1)), atol=0.15)
    err = np.linalg.norm(r.joints3d[2:] - truth.joints3d[2:], axis=-1).mean(axis=1) * 1000
    reference = np.linalg.norm(pp.track(bundle, obs, use_prior=use_prior, rng=5, n_particles=300,
                                        config=config()).joints3d[2:] - truth.joints3d[2:], axis=-1).mean() * 1000
    assert err.mean() < max(2 * reference, 100.0), (err, reference)


def test_more_particles_are_not_worse(golf):
    """Mean MPJPE over seeds with 1000 particles is no worse than with 100, beyond the seed noise."""
    bundle, obs, truth = golf
    errors = {n: [evaluate(truth, pp.track(bundle, obs, rng=s, n_particles=n, config=config(n_samples=0)))["mpjpe_mm"]
                  for s in range(4)] for n in (100, 1000)}
    few, many = np.array(errors[100]), np.array(errors[1000])
    noise = np.sqrt(few.var(ddof=1) / few.size + many.var(ddof=1) / many.size)
    assert many.mean() <= few.mean() + 2 * noise + 1.0, errors


def test_without_prior(golf):
    bundle, obs, _ = golf
    r = pp.track(bundle, obs, use_prior=False, rng=0, n_particles=200, config=config())
    assert r.prior == "none" and r.latent is None and r.pose.shape[1] == bundle.training_poses.shape[1]
    assert np.all(np.isfinite(r.joints3d))


def test_bad_input(golf):
    bundle, obs, _ = golf
    with pytest.raises(InputError, match="n_particles"):
        pp.PFConfig(n_particles=0)
    with pytest.raises(InputError, match="map_fraction"):
        pp.PFConfig(map_fraction=1.5)
    with pytest.raises(InputError, match="resampling method"):
        pp.PFConfig(method="bogus")
    state = pp.init(bundle, obs, config=config(n_particles=50))
    with pytest.raises(InputError, match="expected uv"):
        pp.step(state, obs.uv[0, :3], obs.confidence[0])
    # Without init the root is placed from the image, which needs a frame with 4 visible keypoints.
    unseen = np.zeros_like(obs.confidence)
    with pytest.raises(InputError, match="init.*4 visible keypoints"):
        pp.track(bundle, dataclasses.replace(obs, init=None, confidence=unseen), n_particles=50)


def test_map_guided_proposal_runs(golf):
    bundle, obs, _ = golf
    short = dataclasses.replace(obs, uv=obs.uv[:5], confidence=obs.confidence[:5])
    r = pp.track(bundle, short, rng=0, n_particles=200, config=config(map_fraction=0.2))
    assert np.all(np.isfinite(r.joints3d)) and r.extras["ess"].min() >= 1.0


def test_resampling_goes_through_the_seeded_wrapper(golf, monkeypatch):
    bundle, obs, _ = golf
    calls = []
    original = particle.resample

    def spy(weights, method="systematic", rng=None):
        calls.append(method)
        return original(weights, method, rng)

    monkeypatch.setattr(particle, "resample", spy)
    short = dataclasses.replace(obs, uv=obs.uv[:4], confidence=obs.confidence[:4])
    pp.track(bundle, short, rng=0, n_particles=100, config=config(method="stratified", n_samples=0))
    assert "stratified" in calls


def test_cli_track_pf_end_to_end(tmp_path, capsys):
    bvh = resource_path("synthetic_golf.bvh")
    model, obs, truth, out = (tmp_path / n for n in ("m.npz", "o.json", "t.npz", "r.npz"))
    assert main(["train", "--bvh", str(bvh), "--poses", "20", "--out", str(model)]) == 0
    assert main(["simulate", "--bvh", str(bvh), "--frames", "82:102", "--keypoints", ",".join(KEYPOINTS),
                 "--out", str(obs), "--truth", str(truth)]) == 0
    assert main(["track", "--model", str(model), "--observations", str(obs), "--backend", "pf",
                 "--particles", "200", "--seed", "3", "--quiet", "--out", str(out)]) == 0
    summary = capsys.readouterr().out
    r = load_result(out)
    assert r.backend == "pf" and r.joints3d_q05 is not None and r.extras["ess"].shape == (r.n_frames,)
    # The fit to the keypoints, in the file and in the summary line: a swing the prior knows fits to about the
    # noise (3 px per coordinate, 4.2 px RMS at the truth).
    rms = r.extras["reprojection_rms_px"]
    assert rms.shape == (r.n_frames,) and float(r.extras["sigma_px"]) == 3.0
    assert 1.0 < np.median(rms) < 8.0 and "keypoints fitted to" in summary and "frames above 8.5 px" in summary
    # And how many frames' weights collapsed onto a few particles (their intervals say little).
    few = int(np.sum(r.extras["ess"] < 10))
    assert f"particles: ESS < 10 on {few} of {r.n_frames} frames" in summary
    assert main(["evaluate", "--truth", str(truth), "--result", str(out)]) == 0
    assert "coverage_90" in capsys.readouterr().out
    moved = tmp_path / "moved.npz"
    assert main(["track", "--model", str(model), "--observations", str(obs), "--backend", "pf", "--particles",
                 "100", "--move-steps", "2", "--quiet", "--out", str(moved)]) == 0
    assert load_result(moved).n_frames == r.n_frames
    assert main(["track", "--model", str(model), "--observations", str(obs), "--move-steps", "2",
                 "--out", str(moved)]) == 2
    assert "--backend pf only" in capsys.readouterr().err
