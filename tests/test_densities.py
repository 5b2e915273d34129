"""Frame log-density components: values against hand computations, analytic gradients against
finite differences, batch vs. single evaluation - on the real CMU skeletons (35.asf, golf BVH)."""

from __future__ import annotations

import numpy as np
import pytest

from sgprob.camera import Camera
from sgprob.densities import (
    FramePosterior,
    PhasedRootDrift,
    PosePrior,
    ReprojectionLikelihood,
    RootDrift,
    SecondOrderDynamics,
    dynamics_sigmas,
    frame_layout,
)
from sgprob.errors import InputError
from sgprob.image_term import reprojection
from sgprob.logdensity import (
    check_batch_consistency,
    check_gradient,
    check_gradient_batch,
)
from sgprob.mocap import PoseLayout, read_amc, read_asf, read_bvh
from sgprob.mocap.keypoints import KeypointKinematics
from sgprob.models import PPCA, SGPLVM
from sgprob.observations import PAPER_KEYPOINTS

WALK_KEYPOINTS = PAPER_KEYPOINTS["walk"]
# The lwrist keypoint lies on the axis of its own ry channel: that gradient component is zero, and its central
# difference is round-off of logp over the step (measured: 7.5e-9 with the compiled kinematics, whose positions
# move by a few ulps as the channel turns), which the default atol (1e-6) would count as a 1e-2 relative error.
# With 1e-3 a near-zero component may be off by 1e-8 absolute under the 1e-5 bound; that the component is zero
# is checked exactly by the Jacobian tests against the skeleton's kinematics (1e-12).
IMAGE_GRAD_ATOL = 1e-3


@pytest.fixture(scope="module", params=["walk", "golf"])
def scene(request, cmu_dir):
    """(skeleton, pose layout, camera, keypoint indices, channels (T, C)) of a real motion."""
    if request.param == "walk":
        skeleton = read_asf(cmu_dir / "35" / "35.asf")
        motion = read_amc(cmu_dir / "35" / "35_01.amc", skeleton).frames(0, 120, 4)
        names = WALK_KEYPOINTS
    else:
        motion = read_bvh(cmu_dir / "golf" / "cmuGolf.bvh").frames(80, 400, 8)
        skeleton = motion.skeleton
        names = PAPER_KEYPOINTS["golf"]
    layout = PoseLayout.from_motion(motion)
    camera = Camera.preset("face", motion.positions(), skeleton)
    return skeleton, layout, camera, skeleton.indices(names), motion.channels


def _theta(layout, channels, t, latent=()):
    G, y = layout.split(channels[t:t + 1])
    return np.r_[G[0], y[0], np.asarray(latent, dtype=float)]


def _observe(skeleton, camera, kidx, channels, t):
    return camera.project(skeleton.forward(channels[t])[kidx])


def test_keypoint_kinematics_match_the_skeleton(scene):
    skeleton, _, _, kidx, channels = scene
    rng = np.random.default_rng(5)
    ch = channels[:4] + 0.2 * rng.standard_normal(channels[:4].shape)
    chan = rng.permutation(skeleton.n_channels)[: skeleton.n_channels // 2]
    kin = KeypointKinematics(skeleton, kidx, chan)
    positions, jac = kin.jacobian(ch)
    ref_positions, ref_jac = skeleton.jacobian(ch)
    np.testing.assert_allclose(positions, ref_positions[:, kidx], atol=1e-12)
    np.testing.assert_allclose(jac, ref_jac[:, kidx][..., chan], atol=1e-12)
    np.testing.assert_allclose(kin.positions(ch), positions, atol=1e-12)


def test_reprojection_is_zero_at_truth_and_matches_hand_value(scene):
    skeleton, layout, camera, kidx, channels = scene
    uv = _observe(skeleton, camera, kidx, channels, 3)
    conf = np.linspace(0.5, 1.0, len(kidx))
    lik = ReprojectionLikelihood(skeleton, layout, camera, kidx, uv, conf, sigma=3.0)
    theta = _theta(layout, channels, 3)
    assert lik.dim == 6 + len(layout.pose_names)
    assert abs(lik.logp(theta)) < 1e-12
    other = _theta(layout, channels, 6)
    projected = _observe(skeleton, camera, kidx, channels, 6)
    expected = -np.sum(conf * np.sum((uv - projected) ** 2, axis=1)) / (2 * 9.0)
    assert lik.logp(other) == pytest.approx(expected, rel=1e-10)
    assert expected < -1.0


@pytest.mark.parametrize("robust", [None, 4.0])
def test_reprojection_gradient_and_batch(scene, robust):
    skeleton, layout, camera, kidx, channels = scene
    uv = _observe(skeleton, camera, kidx, channels, 2)
    rng = np.random.default_rng(0)
    conf = rng.uniform(0.3, 1.0, len(kidx))
    params = frame_layout(len(layout.pose_names), 2)
    lik = ReprojectionLikelihood(skeleton, layout, camera, kidx, uv, conf, sigma=3.0, robust=robust,
                                 params=params)
    theta = _theta(layout, channels, 5, latent=[0.3, -0.2])
    assert check_gradient(lik, theta, atol=IMAGE_GRAD_ATOL) < 1e-5
    # The latent block does not enter the image term.
    assert np.all(lik.logp_and_grad(theta)[1][params.slices["x"]] == 0)
    thetas = np.array([_theta(layout, channels, t, latent=[0.0, 0.0]) for t in range(0, 12, 3)])
    assert check_batch_consistency(lik, thetas) < 1e-9
    # A batch of particle-filter size as well (before 2026-12-24 it took other kinematics).
    large = np.repeat(thetas, 10, axis=0) + 0.05 * rng.standard_normal((40, lik.dim))
    assert check_batch_consistency(lik, large) < 1e-9
    values, grads = lik.logp_and_grad_batch(thetas)
    for b, th in enumerate(thetas):
        v, g = lik.logp_and_grad(th)
        assert values[b] == pytest.approx(v, rel=1e-12)
        np.testing.assert_allclose(grads[b], g, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("robust", [None, 4.0])
@pytest.mark.parametrize("distorted", [False, True])
def test_compiled_image_term_equals_the_numpy_chain(scene, robust, distorted):
    """sgprob.image_term against the same term formed from the tested pieces: the kinematic Jacobian, the
    camera's projection Jacobian (checked against cv2 and finite differences) and the noise density."""
    skeleton, _, camera, kidx, channels = scene
    if distorted:
        camera = Camera(K=camera.K, rvec=camera.rvec, tvec=camera.tvec, dist=[0.1, -0.05, 0.01, 0.002, 0.03],
                        image_size=camera.image_size)
    rng = np.random.default_rng(7)
    ch = channels[:6] + 0.1 * rng.standard_normal(channels[:6].shape)
    uv = _observe(skeleton, camera, kidx, channels, 2) + rng.normal(0.0, 20.0, (len(kidx), 2))
    conf = rng.uniform(0.3, 1.0, len(kidx))
    chan = rng.permutation(skeleton.n_channels)[: 2 * skeleton.n_channels // 3]
    kin = KeypointKinematics(skeleton, kidx, chan)
    value, grad, weight, pixel_jac = reprojection(kin, camera, ch, uv, conf, 3.0, robust, want_grad=True,
                                                  want_jacobian=True)

    positions, dpos = kin.jacobian(ch)
    projected, dproj = camera.project_jacobian(positions)
    residual = uv - projected
    sq = np.sum(residual ** 2, axis=-1)
    if robust is None:
        ref_value, ref_weight = -conf * sq / 18.0, np.broadcast_to(conf / 18.0, sq.shape)
    else:
        ref_value = -conf * (robust + 2) / 2 * np.log1p(sq / (robust * 9.0))
        ref_weight = conf * (robust + 2) / (2 * (robust * 9.0 + sq))
    ref_grad = np.einsum("bka,bkac,bkcn->bn", 2 * ref_weight[..., None] * residual, dproj, dpos)
    np.testing.assert_allclose(value, ref_value.sum(axis=1), rtol=1e-12)
    np.testing.assert_allclose(weight, ref_weight, rtol=1e-12)
    np.testing.assert_allclose(grad, ref_grad, rtol=1e-9, atol=1e-9 * np.abs(ref_grad).max())
    ref_jac = np.einsum("bkac,bkcn->bkan", dproj, dpos)
    np.testing.assert_allclose(pixel_jac, ref_jac, rtol=1e-9, atol=1e-9 * np.abs(ref_jac).max())
    only_value, no_grad, _, no_jac = reprojection(kin, camera, ch, uv, conf, 3.0, robust, want_grad=False)
    np.testing.assert_array_equal(only_value, value)
    assert no_grad.shape == (len(ch), 0) and no_jac.size == 0


def test_student_t_is_robust_to_an_outlier(scene):
    skeleton, layout, camera, kidx, channels = scene
    uv = _observe(skeleton, camera, kidx, channels, 2)
    bad = uv.copy()
    bad[0] += 200.0
    conf = np.ones(len(kidx))
    theta = _theta(layout, channels, 2)
    gauss = ReprojectionLikelihood(skeleton, layout, camera, kidx, bad, conf).logp(theta)
    student = ReprojectionLikelihood(skeleton, layout, camera, kidx, bad, conf, robust=4.0).logp(theta)
    assert gauss == pytest.approx(-(200.0 ** 2 * 2) / 18.0)
    # Bivariate t: -(ν+2)/2 log(1 + r²/(νσ²)), logarithmic instead of quadratic in the outlier.
    assert student == pytest.approx(-3.0 * np.log1p(2 * 200.0 ** 2 / 36.0))


def test_missing_keypoints_are_skipped(scene):
    skeleton, layout, camera, kidx, channels = scene
    uv = _observe(skeleton, camera, kidx, channels, 2)
    conf = np.ones(len(kidx))
    uv_missing = uv.copy()
    uv_missing[1] = np.nan
    conf_missing = conf.copy()
    conf_missing[2] = 0.0
    theta = _theta(layout, channels, 7)
    full = ReprojectionLikelihood(skeleton, layout, camera, kidx[3:], uv[3:], conf[3:])
    partial = ReprojectionLikelihood(skeleton, layout, camera, np.r_[kidx[:1], kidx[3:]],
                                     np.vstack([uv[:1], uv[3:]]), np.r_[conf[:1], conf[3:]])
    lik = ReprojectionLikelihood(skeleton, layout, camera, kidx, uv_missing, conf_missing)
    assert lik.n_visible == len(kidx) - 2
    assert lik.logp(theta) == pytest.approx(partial.logp(theta), rel=1e-12)
    assert lik.logp(theta) < full.logp(theta)
    assert check_gradient(lik, theta, atol=IMAGE_GRAD_ATOL) < 1e-5
    none = ReprojectionLikelihood(skeleton, layout, camera, kidx, np.full_like(uv, np.nan), conf)
    value, grad = none.logp_and_grad(theta)
    assert value == 0.0 and not grad.any()
    assert np.all(none.logp_batch(theta[None]) == 0.0)


def test_reprojection_rejects_bad_input(scene):
    skeleton, layout, camera, kidx, channels = scene
    uv = _observe(skeleton, camera, kidx, channels, 0)
    conf = np.ones(len(kidx))
    with pytest.raises(InputError):
        ReprojectionLikelihood(skeleton, layout, camera, kidx, uv[:-1], conf)
    with pytest.raises(InputError):
        ReprojectionLikelihood(skeleton, layout, camera, kidx, uv, conf, sigma=0.0)
    with pytest.raises(InputError):
        ReprojectionLikelihood(skeleton, layout, camera, kidx, uv, conf, robust=-1.0)
    with pytest.raises(InputError):
        ReprojectionLikelihood(skeleton, layout, camera, np.r_[kidx[:-1], 10_000], uv, conf)
    lik = ReprojectionLikelihood(skeleton, layout, camera, kidx, uv, conf)
    with pytest.raises(InputError):
        lik.logp(np.zeros(3))
    with pytest.raises(InputError):
        lik.logp_batch(np.zeros(lik.dim))


@pytest.fixture(scope="module")
def walk_prior(cmu_dir):
    """A small SGPLVM and PPCA on 20 poses of 35_01 with their layout (fast to fit)."""
    skeleton = read_asf(cmu_dir / "35" / "35.asf")
    motion = read_amc(cmu_dir / "35" / "35_01.amc", skeleton).frames(0, 160, 8)
    layout = PoseLayout.from_motion(motion)
    _, Y = layout.split(motion.channels)
    sgplvm = SGPLVM().fit(Y, latent_dim=2, maxiter=50, n_outer=1)
    ppca = PPCA().fit(Y, latent_dim=3)
    return Y, sgplvm, ppca, (skeleton, layout, motion.channels)


@pytest.mark.parametrize("kind", ["sgplvm", "ppca"])
def test_pose_prior_gradient_and_value(walk_prior, kind):
    Y, sgplvm, ppca, _ = walk_prior
    prior = sgplvm if kind == "sgplvm" else ppca
    params = frame_layout(Y.shape[1], prior.latent_dim)
    density = PosePrior(prior, params)
    rng = np.random.default_rng(1)
    x = prior.X[4] + 0.1 * rng.standard_normal(prior.latent_dim)
    y = Y[5] + 0.02 * rng.standard_normal(Y.shape[1])
    theta = params.pack(G=rng.standard_normal(6), y=y, x=x)
    assert density.logp(theta) == pytest.approx(-float(prior.pose_nll(x, y)), rel=1e-12)
    # eps=1e-5: the SGPLVM's logp is O(1e3) and very curved in x, so 1e-6 steps hit round-off.
    assert check_gradient(density, theta, eps=1e-5) < 1e-5
    relaxed = PosePrior(prior, params, variance_weight=0.0)
    assert check_gradient(relaxed, theta, eps=1e-5) < 1e-5
    assert check_batch_consistency(relaxed, theta[None]) < 1e-9
    _, var = prior.predict(x)
    expected = density.logp(theta) + 0.5 * Y.shape[1] * np.log(var)
    assert relaxed.logp(theta) == pytest.approx(expected, rel=1e-10)
    _, grad = density.logp_and_grad(theta)
    assert not grad[params.slices["G"]].any()
    thetas = params.pack(G=np.zeros(6), y=Y[:6], x=prior.X[:6])
    assert check_batch_consistency(density, thetas) < 1e-9
    # A training pose at its own latent is far more probable than the same pose at another's latent.
    assert density.logp(thetas[0]) > density.logp(params.pack(G=np.zeros(6), y=Y[0], x=prior.X[10]))
    with pytest.raises(InputError):
        PosePrior(prior, frame_layout(Y.shape[1] + 1, prior.latent_dim))


def test_dynamics_value_gradient_mean():
    params = frame_layout(4, 2)
    rng = np.random.default_rng(2)
    prev2, prev1, theta = rng.standard_normal((3, params.size))
    sG = np.linspace(0.01, 0.06, 6)
    dyn = SecondOrderDynamics(prev1, prev2, sG, 0.1, params)
    gy = np.r_[0:10]
    np.testing.assert_allclose(dyn.mean, 2 * prev1[gy] - prev2[gy])
    sigma = np.r_[sG, np.full(4, 0.1)]
    expected = -0.5 * np.sum(((theta[gy] - (2 * prev1[gy] - prev2[gy])) / sigma) ** 2)
    assert dyn.logp(theta) == pytest.approx(expected, rel=1e-12)
    assert check_gradient(dyn, theta) < 1e-6
    assert not dyn.logp_and_grad(theta)[1][10:].any()
    assert check_batch_consistency(dyn, rng.standard_normal((5, params.size))) < 1e-10
    assert check_gradient_batch(dyn, rng.standard_normal((5, params.size))) < 1e-12
    damped = SecondOrderDynamics(prev1, prev2, sG, 0.1, params, damping_G=0.5, damping_y=0.0)
    np.testing.assert_allclose(damped.mean[:6], prev1[:6] + 0.5 * (prev1[:6] - prev2[:6]))
    np.testing.assert_allclose(damped.mean[6:], prev1[6:10])
    assert check_gradient(damped, theta) < 1e-6
    kappa = np.r_[0.5, 0.5, 0.5, 1.0, 1.0, 1.0]     # per root channel: translation damped, rotation not
    per_channel = SecondOrderDynamics(prev1, prev2, sG, 0.1, params, damping_G=kappa)
    np.testing.assert_allclose(per_channel.mean[:6], prev1[:6] + kappa * (prev1[:6] - prev2[:6]))
    with pytest.raises(InputError):
        SecondOrderDynamics(prev1, prev2, sG, 0.1, params, damping_G=1.5)
    with pytest.raises(InputError):
        SecondOrderDynamics(prev1, prev2, sG, 0.1, params, damping_G=np.ones(4))
    with pytest.raises(InputError):
        SecondOrderDynamics(prev1, prev2, sG, 0.1, params, damping_G=np.r_[kappa[:5], 1.2])
    with pytest.raises(InputError):
        SecondOrderDynamics(prev1, prev2, sG, -1.0, params)
    with pytest.raises(InputError):
        SecondOrderDynamics(prev1, prev2, np.ones(5), 0.1, params)


def test_heavy_tailed_root_rotation_dynamics():
    params = frame_layout(4, 2)
    rng = np.random.default_rng(5)
    prev2, prev1 = rng.standard_normal((2, params.size))
    sG = np.linspace(0.01, 0.06, 6)
    gauss = SecondOrderDynamics(prev1, prev2, sG, 0.1, params, damping_G=0.5)
    robust = SecondOrderDynamics(prev1, prev2, sG, 0.1, params, damping_G=0.5, rotation_df=4.0)
    np.testing.assert_array_equal(robust.mean, gauss.mean)
    thetas = gauss.mean_theta + 0.05 * rng.standard_normal((6, params.size))
    for theta in thetas[:3]:
        assert check_gradient(robust, theta) < 1e-6
    assert check_batch_consistency(robust, thetas) < 1e-10
    assert check_gradient_batch(robust, thetas) < 1e-12
    # At the prediction both are 0; a yaw 10 σ faster than predicted costs (ν+1)/2 · log(1 + 100/ν) = 8.1
    # nats instead of 50, and the translation, pose and latent channels are unchanged.
    jump = gauss.mean_theta.copy()
    jump[5] += 10 * sG[5]
    assert robust.logp(gauss.mean_theta) == 0.0 and gauss.logp(jump) == pytest.approx(-50.0)
    assert robust.logp(jump) == pytest.approx(-2.5 * np.log1p(100 / 4))
    other = gauss.mean_theta.copy()
    other[[0, 7]] += 0.3
    assert robust.logp(other) == pytest.approx(gauss.logp(other), rel=1e-12)
    np.testing.assert_allclose(robust.channel_logp(jump)[[3, 4, 5]], [0.0, 0.0, -2.5 * np.log1p(100 / 4)])
    assert robust.channel_logp(other).sum() == pytest.approx(robust.logp(other))
    # The curvature is the Gaussian's, reweighted by (ν+1)/(ν+z²) on the three rotation channels only: 5/4 at
    # the prediction (z = 0, channels 3 and 4), 5/104 at z = 10 (channel 5).
    _, _, curv_g = gauss.logp_grad_and_curvature(jump)
    _, _, curv_t = robust.logp_grad_and_curvature(jump)
    weight = np.ones(params.size)
    weight[3:6] = 5.0 / 4.0, 5.0 / 4.0, 5.0 / (4.0 + 100.0)
    np.testing.assert_allclose(np.diag(curv_t), np.diag(curv_g) * weight)
    # Many degrees of freedom approach the Gaussian.
    assert SecondOrderDynamics(prev1, prev2, sG, 0.1, params, damping_G=0.5, rotation_df=1e9).logp(jump) == \
        pytest.approx(-50.0, rel=1e-6)
    for bad in (0.0, -2.0, np.inf):
        with pytest.raises(InputError, match="rotation_df"):
            SecondOrderDynamics(prev1, prev2, sG, 0.1, params, rotation_df=bad)


def test_dynamics_velocity_decays_toward_the_drift():
    params = frame_layout(4, 2)
    rng = np.random.default_rng(3)
    prev2, prev1 = rng.standard_normal((2, params.size))
    drift = np.r_[0.04, -0.01, 0.02, 0.0, 0.0, 0.0]
    kappa = np.r_[0.5, 0.5, 0.5, 1.0, 1.0, 1.0]
    dyn = SecondOrderDynamics(prev1, prev2, 0.02, 0.1, params, damping_G=kappa, drift=drift)
    np.testing.assert_allclose(dyn.mean[:6], prev1[:6] + kappa * (prev1[:6] - prev2[:6]) + (1 - kappa) * drift)
    np.testing.assert_allclose(dyn.mean[6:], 2 * prev1[6:10] - prev2[6:10])     # the pose has no drift
    # Undamped (κ = 1, the paper's) the drift has no effect.
    np.testing.assert_allclose(SecondOrderDynamics(prev1, prev2, 0.02, 0.1, params, drift=drift).mean,
                               SecondOrderDynamics(prev1, prev2, 0.02, 0.1, params).mean)
    with pytest.raises(InputError, match="drift"):
        SecondOrderDynamics(prev1, prev2, 0.02, 0.1, params, damping_G=kappa, drift=np.ones(5))


def test_root_drift_from_a_walking_exemplar(walk_prior):
    """A root walking at 1.2 m/s along its own z axis, turned 40° about the vertical: the drift recovers
    the velocity in the root's frame, and one frame of drift moves the root by that velocity in its frame."""
    from scipy.spatial.transform import Rotation

    skeleton = walk_prior[3][0]
    times = np.arange(20) / 30.0
    rvec = Rotation.from_euler("y", 40, degrees=True).as_rotvec()
    R = Rotation.from_rotvec(rvec).as_matrix()
    v_local = np.array([0.0, 0.0, 1.2])
    positions = np.array([0.3, 0.9, -1.0]) + times[:, None] * (R @ v_local)
    G = skeleton.root_channels_from_pose(positions, np.broadcast_to(rvec, (20, 3)))
    drift = RootDrift.from_exemplar(skeleton, G, times)
    np.testing.assert_allclose(drift.velocity, v_local, atol=1e-9)
    step = drift.per_frame(G[3], 1 / 30.0)
    np.testing.assert_allclose(skeleton.root_frame_from_channels(G[3] + step)[0] - positions[3], R @ v_local / 30.0,
                               atol=1e-12)
    np.testing.assert_allclose(step, G[4] - G[3], atol=1e-12)      # rotation channels unchanged
    assert drift.per_frame(G[:5], 0.1).shape == (5, 6)
    with pytest.raises(InputError, match="increasing"):
        RootDrift.from_exemplar(skeleton, G, times[::-1])
    with pytest.raises(InputError):
        RootDrift.from_exemplar(skeleton, G[:1], times[:1])


def test_phased_root_drift_follows_the_phase_of_the_motion(walk_prior):
    """An exemplar whose pose goes out and back through the same values (a parabola in time) while its root
    turns at +1 rad/s and walks at 1 m/s on the way out, −1 rad/s and 2 m/s on the way back: at a pose and
    pose rate of the way out the drift turns and moves the root as the way out does, at the same pose with
    the opposite rate as the way back does; the pose alone averages both ways; no pose gives the mean drift."""
    from scipy.spatial.transform import Rotation

    skeleton = walk_prior[3][0]
    n, dt = 40, 1 / 30.0
    times = np.arange(n) * dt
    mid = times[n // 2]
    out = times < mid
    yaw = np.where(out, times - mid, mid - times)                        # +1 rad/s, then −1 rad/s
    speed = np.where(out, 1.0, 2.0)
    positions = np.zeros((n, 3))
    positions[1:, 2] = np.cumsum(speed[:-1] * dt)                        # along world z
    rvec = Rotation.from_euler("y", yaw[:, None]).as_rotvec()
    G = skeleton.root_channels_from_pose(positions, rvec)
    poses = np.stack([(times - mid) ** 2, np.zeros(n)], axis=1)
    rates = np.gradient(poses, times, axis=0)
    drift = PhasedRootDrift.from_exemplar(skeleton, G, times, poses)
    turns = skeleton.root_translation_axis < 0
    for i, twin in ((6, n - 6), (n - 6, 6)):                             # the same pose, opposite rates
        np.testing.assert_allclose(poses[i], poses[twin])
        step = drift.per_frame(G[i], dt, poses[i], poses[i] - rates[i] * dt)
        np.testing.assert_allclose(step[turns], dt * (G[i + 1] - G[i - 1])[turns] / (2 * dt), atol=1e-9)
        moved = skeleton.root_frame_from_channels(G[i] + np.where(turns, 0.0, step))[0] - positions[i]
        # The kernel averages neighbours' root-frame velocities, each turned 1/30 rad from the next: ~3e-5 m off.
        np.testing.assert_allclose(moved, [0.0, 0.0, speed[i] * dt], atol=1e-4)
    # Without the rate the two ways weigh alike: the turn cancels out.
    assert np.abs(drift.per_frame(G[6], dt, poses[6])[turns]).max() < 0.1 * dt
    np.testing.assert_allclose(drift.per_frame(G[6], dt), RootDrift.from_exemplar(skeleton, G, times).per_frame(G[6], dt))
    with pytest.raises(InputError, match="poses"):
        PhasedRootDrift.from_exemplar(skeleton, G, times, poses[:-1])


def test_dynamics_sigmas_from_second_differences():
    t = np.arange(30)[:, None]
    G = np.hstack([0.01 * t, 0.001 * t ** 2, np.zeros((30, 4))])  # constant velocity, constant acceleration
    y = 0.1 * np.sin(0.3 * t) * np.ones((1, 3))
    sG, sy = dynamics_sigmas(G, y, scale=2.0, floor_G=(1e-4, 1e-3), floor_y=1e-5)
    assert sG[0] == pytest.approx(1e-4)           # constant velocity: no residual, floor
    assert sG[1] == pytest.approx(2 * 0.002)      # second difference of 0.001 t² is 0.002
    assert sG[3] == pytest.approx(1e-3)
    rms = np.sqrt(np.mean(np.diff(y[:, 0], 2) ** 2))
    np.testing.assert_allclose(sy, 2 * rms)
    with pytest.raises(InputError):
        dynamics_sigmas(G[:2], y[:2])


def test_frame_posterior_sums_and_weights_the_prior(walk_prior):
    Y, sgplvm, _, (skeleton, layout, channels) = walk_prior
    camera = Camera.preset("side", skeleton.forward(channels), skeleton)
    kidx = skeleton.indices(WALK_KEYPOINTS)
    params = frame_layout(Y.shape[1], 2)
    uv = _observe(skeleton, camera, kidx, channels, 4)
    lik = ReprojectionLikelihood(skeleton, layout, camera, kidx, uv, np.ones(len(kidx)), params=params)
    prior = PosePrior(sgplvm, params)
    thetas = [_theta(layout, channels, t, latent=sgplvm.X[t]) for t in (1, 2, 3)]
    dyn = SecondOrderDynamics(thetas[1], thetas[0], 0.02, 0.05, params)
    post = FramePosterior([lik, prior, dyn], prior_weight=0.3)
    theta = thetas[2]
    assert post.logp(theta) == pytest.approx(lik.logp(theta) + 0.3 * prior.logp(theta) + dyn.logp(theta))
    assert check_gradient(post, theta) < 1e-5
    assert check_batch_consistency(post, np.array(thetas)) < 1e-8
    # The batched gradient: the likelihood's and dynamics' own, the prior's point by point.
    assert check_gradient_batch(post, np.array(thetas)) < 1e-10
    full = post.with_prior_weight(1.0)
    assert full.logp(theta) - post.logp(theta) == pytest.approx(0.7 * prior.logp(theta))
    with pytest.raises(InputError):
        FramePosterior([lik, SecondOrderDynamics(np.zeros(9), np.zeros(9), 1.0, 1.0, frame_layout(3, 0))])
    with pytest.raises(InputError):
        FramePosterior([])


def _fd_hessian(density, theta, eps=1e-5):
    """Central differences of the analytic gradient (itself checked against finite differences)."""
    n = len(theta)
    hess = np.empty((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps * max(1.0, abs(theta[i]))
        hess[i] = (density.logp_and_grad(theta + e)[1] - density.logp_and_grad(theta - e)[1]) / (2 * e[i])
    return 0.5 * (hess + hess.T)


def _assert_gauss_newton(density, theta, exact_hessian: bool):
    """logp_grad_and_curvature agrees with logp_and_grad; its curvature is symmetric positive
    semi-definite and, where the residuals vanish, equal to the finite-difference −∇² logp."""
    value, grad, curv = density.logp_grad_and_curvature(theta)
    ref_value, ref_grad = density.logp_and_grad(theta)
    assert value == pytest.approx(ref_value, rel=1e-10, abs=1e-10)
    np.testing.assert_allclose(grad, ref_grad, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(ref_grad).max()))
    np.testing.assert_allclose(curv, curv.T, atol=1e-9 * np.abs(curv).max())
    assert np.linalg.eigvalsh(curv).min() > -1e-8 * np.abs(curv).max()
    if exact_hessian:
        hess = -_fd_hessian(density, theta)
        np.testing.assert_allclose(curv, hess, rtol=1e-4, atol=1e-4 * np.abs(hess).max())


@pytest.mark.parametrize("robust", [None, 4.0])
def test_reprojection_gauss_newton_curvature(scene, robust):
    skeleton, layout, camera, kidx, channels = scene
    params = frame_layout(len(layout.pose_names), 2)
    theta = _theta(layout, channels, 5, latent=[0.3, -0.2])
    conf = np.linspace(0.4, 1.0, len(kidx))
    # At zero residual the Gauss-Newton (Gaussian) / IRLS (Student-t) curvature is the exact Hessian.
    exact = ReprojectionLikelihood(skeleton, layout, camera, kidx, _observe(skeleton, camera, kidx, channels, 5),
                                   conf, robust=robust, params=params)
    _assert_gauss_newton(exact, theta, exact_hessian=True)
    off = ReprojectionLikelihood(skeleton, layout, camera, kidx, _observe(skeleton, camera, kidx, channels, 2),
                                 conf, robust=robust, params=params)
    _assert_gauss_newton(off, theta, exact_hessian=False)
    # A copy for another frame shares the kinematics and equals a freshly built term.
    fresh = ReprojectionLikelihood(skeleton, layout, camera, kidx, off.uv, conf, robust=robust, params=params)
    copied = exact.with_observations(off.uv, conf)
    assert copied._kin is exact._kin and copied.logp(theta) == pytest.approx(fresh.logp(theta), rel=1e-12)
    np.testing.assert_array_equal(copied.logp_grad_and_curvature(theta)[2], fresh.logp_grad_and_curvature(theta)[2])


@pytest.mark.parametrize("kind", ["sgplvm", "ppca"])
def test_pose_prior_gauss_newton_curvature(walk_prior, kind):
    Y, sgplvm, ppca, _ = walk_prior
    prior = sgplvm if kind == "sgplvm" else ppca
    params = frame_layout(Y.shape[1], prior.latent_dim)
    rng = np.random.default_rng(2)
    x = prior.X[4] + 0.1 * rng.standard_normal(prior.latent_dim)
    y = Y[5] + 0.02 * rng.standard_normal(Y.shape[1])
    theta = params.pack(G=rng.standard_normal(6), y=y, x=x)
    _assert_gauss_newton(PosePrior(prior, params, variance_weight=0.5), theta, exact_hessian=False)
    # With v = 0 and y = f(x) the residual W(y − f)/σ vanishes: JᵀJ + I is the exact Hessian.
    on_mean = params.pack(G=theta[:6], y=prior.predict(x)[0], x=x)
    _assert_gauss_newton(PosePrior(prior, params, variance_weight=0.0), on_mean, exact_hessian=True)


def test_dynamics_and_posterior_gauss_newton_curvature(walk_prior):
    Y, sgplvm, _, (skeleton, layout, channels) = walk_prior
    camera = Camera.preset("side", skeleton.forward(channels), skeleton)
    kidx = skeleton.indices(WALK_KEYPOINTS)
    params = frame_layout(Y.shape[1], 2)
    thetas = [_theta(layout, channels, t, latent=sgplvm.X[t]) for t in (1, 2, 3)]
    dyn = SecondOrderDynamics(thetas[1], thetas[0], 0.02, 0.05, params)
    _assert_gauss_newton(dyn, thetas[2], exact_hessian=True)
    lik = ReprojectionLikelihood(skeleton, layout, camera, kidx, _observe(skeleton, camera, kidx, channels, 4),
                                 np.ones(len(kidx)), params=params)
    prior = PosePrior(sgplvm, params, 0.5)
    post = FramePosterior([lik, prior, dyn], prior_weight=0.3)
    _assert_gauss_newton(post, thetas[2], exact_hessian=False)
    parts = [c.logp_grad_and_curvature(thetas[2])[2] for c in (lik, prior, dyn)]
    np.testing.assert_allclose(post.logp_grad_and_curvature(thetas[2])[2], parts[0] + 0.3 * parts[1] + parts[2])
