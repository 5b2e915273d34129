"""Tests of sgprob.camera: projection against OpenCV, analytic Jacobian, presets, serialisation."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from sgprob.camera import Camera
from sgprob.errors import FormatError, InputError

DISTORTIONS = {
    "none": np.zeros(5),
    "four": np.array([0.08, -0.03, 0.004, -0.002]),
    "five": np.array([0.1, -0.05, 0.01, 0.002, 0.03]),
    "rational": np.array([0.1, -0.05, 0.01, 0.002, 0.03, 0.01, 0.02, 0.005]),
}


def _camera(dist) -> Camera:
    K = np.array([[820.0, 0.0, 315.0], [0.0, 790.0, 247.0], [0.0, 0.0, 1.0]])
    return Camera(K=K, rvec=np.array([0.2, -0.4, 0.1]), tvec=np.array([0.1, -0.2, 4.0]), dist=dist)


def _points(rng, shape) -> np.ndarray:
    # World points that land a few metres in front of _camera (within ~0.5 normalised units off-axis).
    return rng.normal(0.0, 0.8, size=shape + (3,))


@pytest.mark.parametrize("shape", [(7, 5), (30, 5)])
@pytest.mark.parametrize("dist_name", list(DISTORTIONS))
def test_compiled_projection_equals_cv2(dist_name, shape):
    rng = np.random.default_rng(0)
    cam = _camera(DISTORTIONS[dist_name])
    pts = _points(rng, shape)
    uv = cam.project(pts)
    assert uv.shape == shape + (2,)
    ref, _ = cv2.projectPoints(pts.reshape(-1, 3), cam.rvec, cam.tvec, cam.K, DISTORTIONS[dist_name])
    np.testing.assert_allclose(uv.reshape(-1, 2), ref.reshape(-1, 2), rtol=0, atol=1e-9)
    uv_np, _ = cam.project_jacobian(pts)
    np.testing.assert_allclose(uv_np, uv, rtol=0, atol=1e-8)


@pytest.mark.parametrize("dist_name", ["none", "five"])
def test_projection_at_and_behind_the_camera_plane_equals_cv2(dist_name):
    """Points with camera depth 0 (OpenCV divides by 1) and behind the camera project as cv2 does."""
    # No rotation, so that the camera depth of the first two points is exactly 0.
    cam = Camera(K=_camera(None).K, rvec=np.zeros(3), tvec=np.array([0.1, -0.2, 4.0]), dist=DISTORTIONS[dist_name])
    in_camera = np.array([[0.3, 0.2, 0.0], [-0.1, 0.4, 0.0], [0.2, -0.3, -2.0], [0.05, 0.1, 3.0]])
    pts = in_camera - cam.tvec
    ref, _ = cv2.projectPoints(pts, cam.rvec, cam.tvec, cam.K, DISTORTIONS[dist_name])
    np.testing.assert_allclose(cam.project(pts), ref.reshape(-1, 2), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(cam.project_jacobian(pts)[0], ref.reshape(-1, 2), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("dist_name", ["none", "five"])
def test_body_pose_recovers_a_rigid_placement(dist_name):
    """A body of 7 points placed by a known (rotation, position) is placed back by PnP from its pixels."""
    rng = np.random.default_rng(3)
    cam = _camera(DISTORTIONS[dist_name])
    body = rng.normal(0.0, 0.4, size=(7, 3))
    rvec, position = np.array([0.3, -1.2, 0.2]), np.array([0.2, 0.1, -0.3])
    R, _ = cv2.Rodrigues(rvec)
    uv = cam.project(body @ R.T + position)
    got_rvec, got_position, rms = cam.body_pose(body, uv)
    np.testing.assert_allclose(cv2.Rodrigues(got_rvec)[0], R, atol=1e-6)
    np.testing.assert_allclose(got_position, position, atol=1e-6)
    assert rms < 1e-6
    # With 3 px of noise the placement is still close, and the error reports the noise.
    noisy = cam.body_pose(body, uv + rng.normal(0.0, 3.0, uv.shape))
    assert np.linalg.norm(noisy[1] - position) < 0.1 and 1.0 < noisy[2] < 6.0
    with pytest.raises(InputError, match="4 points"):
        cam.body_pose(body[:3], uv[:3])
    # From a start 0.2 rad and 0.3 m off, the local refinement reaches the same placement.
    got_rvec, got_position, rms = cam.body_pose(body, uv, start=(rvec + 0.2, position + 0.3))
    np.testing.assert_allclose(cv2.Rodrigues(got_rvec)[0], R, atol=1e-6)
    np.testing.assert_allclose(got_position, position, atol=1e-6)
    assert rms < 1e-4   # OpenCV's iterative solver stops at ~1e-6 px


@pytest.mark.parametrize("dist_name", list(DISTORTIONS))
def test_jacobian_matches_finite_differences(dist_name):
    rng = np.random.default_rng(1)
    cam = _camera(DISTORTIONS[dist_name])
    pts = _points(rng, (4, 3))
    _, J = cam.project_jacobian(pts)
    assert J.shape == (4, 3, 2, 3)
    eps = 1e-6
    fd = np.empty_like(J)
    for k in range(3):
        step = np.zeros(3)
        step[k] = eps
        plus, _ = cam.project_jacobian(pts + step)
        minus, _ = cam.project_jacobian(pts - step)
        fd[..., k] = (plus - minus) / (2 * eps)
    # Pixels per metre are O(100-1000); central differences are good to ~1e-5 of that.
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-4)


def test_projection_single_point_and_empty():
    cam = _camera(np.zeros(5))
    uv = cam.project([0.0, 0.0, 0.0])
    assert uv.shape == (2,)
    # The world origin is at camera coordinates tvec.
    x, y, z = cam.tvec
    np.testing.assert_allclose(uv, [820 * x / z + 315, 790 * y / z + 247])
    assert cam.project(np.zeros((0, 3))).shape == (0, 2)
    uv, J = cam.project_jacobian(np.zeros((2, 0, 3)))
    assert uv.shape == (2, 0, 2) and J.shape == (2, 0, 2, 3)
    with pytest.raises(InputError):
        cam.project(np.zeros((4, 2)))


def test_four_coefficients_are_padded():
    cam = Camera(K=np.eye(3), rvec=np.zeros(3), tvec=np.zeros(3), dist=[0.1, 0.2, 0.0, 0.0])
    assert cam.dist.shape == (5,) and cam.dist[4] == 0.0
    with pytest.raises(InputError, match="dist"):
        Camera(K=np.eye(3), rvec=np.zeros(3), tvec=np.zeros(3), dist=[0.1, 0.2, 0.0])


def test_look_at_conventions():
    # Camera 5 m in front of the origin on +z, looking back along -z, y up in the world.
    cam = Camera.look_at(eye=[0, 1, 5], target=[0, 1, 0], focal=800, image_size=(640, 480))
    np.testing.assert_allclose(cam.center, [0, 1, 5], atol=1e-12)
    np.testing.assert_allclose(cam.project([0, 1, 0]), [320, 240], atol=1e-9)
    # World +x is image right for a camera looking along -z; world up is image up (smaller v).
    u_right, _v_right = cam.project([1, 1, 0])
    _u_up, v_up = cam.project([0, 2, 0])
    assert u_right == pytest.approx(320 + 800 / 5)
    assert v_up == pytest.approx(240 - 800 / 5)
    np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12)
    with pytest.raises(InputError):
        Camera.look_at(eye=[0, 5, 0], target=[0, 0, 0])  # looking straight down along 'up'


def _walker(T=60, forward=(0.0, 0.0, 1.0)):
    """Synthetic walking-like cloud: 5 joints (root, left hip, right hip, head, left foot), y up.

    The subject faces and walks along ``forward`` (horizontal), 1.4 m in total, with a swinging foot.
    """
    fwd = np.asarray(forward, dtype=float)
    fwd /= np.linalg.norm(fwd)
    up = np.array([0.0, 1.0, 0.0])
    left = np.cross(up, fwd)  # the subject's left
    s = np.linspace(0.0, 1.4, T)[:, None]
    root = np.array([0.3, 0.95, -0.2]) + s * fwd
    phase = np.linspace(0, 4 * np.pi, T)[:, None]
    joints = [
        root,
        root + 0.1 * left,
        root - 0.1 * left,
        root + 0.75 * up,
        root + 0.1 * left - 0.93 * up + 0.3 * np.sin(phase) * fwd,
    ]
    return np.stack(joints, axis=1)


@pytest.mark.parametrize("forward", [(0, 0, 1), (1, 0, 0.3), (-0.6, 0, -1)])
@pytest.mark.parametrize("name", ["face", "side"])
def test_presets_frame_the_subject(name, forward):
    P = _walker(forward=forward)
    margin = 0.1
    cam = Camera.preset(name, P, left_hip=1, right_hip=2, image_size=(640, 480), margin=margin)
    uv = cam.project(P)
    w, h = cam.image_size
    tol = 1e-6
    assert np.all(uv[..., 0] >= margin * w - tol) and np.all(uv[..., 0] <= (1 - margin) * w + tol)
    assert np.all(uv[..., 1] >= margin * h - tol) and np.all(uv[..., 1] <= (1 - margin) * h + tol)
    # The distance is the smallest that fits: some point touches the margin.
    touches = np.minimum.reduce(
        [uv[..., 0] - margin * w, (1 - margin) * w - uv[..., 0], uv[..., 1] - margin * h, (1 - margin) * h - uv[..., 1]]
    )
    assert touches.min() < 1e-6 * w
    # Optical axis horizontal, camera at the mean root height.
    z_axis = cam.R[2]
    assert abs(z_axis[1]) < 1e-12
    assert cam.center[1] == pytest.approx(P[:, 0, 1].mean())
    fwd = np.asarray(forward, float)
    fwd /= np.linalg.norm(fwd)
    if name == "face":
        # In front of the subject: the camera looks against the facing direction.
        assert z_axis @ fwd == pytest.approx(-1.0)
        # The subject's left hip appears on the image's right (we see them face on).
        assert np.all(uv[:, 1, 0] > uv[:, 2, 0])
    else:
        assert abs(z_axis @ fwd) < 1e-12
        # Seen from the side the walker crosses the image horizontally.
        assert abs(uv[-1, 0, 0] - uv[0, 0, 0]) > 0.3 * w


def test_face_preset_ignores_travel_direction_when_hips_say_otherwise():
    # Walking backwards: the camera still stands where the pelvis faces.
    P = _walker(forward=(0, 0, 1))[::-1]
    cam = Camera.preset("face", P, left_hip=1, right_hip=2)
    assert cam.R[2] @ np.array([0, 0, 1.0]) == pytest.approx(-1.0)


def test_side_preset_in_place_uses_hips():
    P = _walker()
    P = P - (P[:, :1] - P[:1, :1])  # root stays put
    cam = Camera.preset("side", P, left_hip=1, right_hip=2)
    # Camera on the subject's left (+x for a subject facing +z), looking along -x.
    np.testing.assert_allclose(cam.R[2], [-1, 0, 0], atol=1e-12)
    with pytest.raises(InputError, match="hip"):
        Camera.preset("side", P)


def test_preset_errors_and_focal():
    P = _walker()
    with pytest.raises(InputError, match="unknown camera preset"):
        Camera.preset("top", P, left_hip=1, right_hip=2)
    with pytest.raises(InputError, match="hip"):
        Camera.preset("face", P)
    with pytest.raises(InputError, match="skeleton"):
        Camera.preset("face", P, left_hip="lhipjoint", right_hip="rhipjoint")
    with pytest.raises(InputError, match="shape"):
        Camera.preset("face", P[..., :2], left_hip=1, right_hip=2)
    near = Camera.preset("face", P, left_hip=1, right_hip=2, focal=400)
    far = Camera.preset("face", P, left_hip=1, right_hip=2, focal=1600)
    assert np.linalg.norm(far.center - near.center) > 1.0
    assert far.K[0, 0] == 1600


def test_preset_with_skeleton_names():
    class FakeSkeleton:
        names = ("root", "lhipjoint", "rhipjoint", "head", "lfoot")

    P = _walker()
    by_names = Camera.preset("face", P, FakeSkeleton())
    by_index = Camera.preset("face", P, left_hip=1, right_hip=2)
    assert by_names == by_index


def test_dict_round_trip_through_json():
    cam = _camera(DISTORTIONS["rational"])
    d = json.loads(json.dumps(cam.to_dict()))
    back = Camera.from_dict(d)
    assert back == cam
    np.testing.assert_array_equal(back.project([0.1, 0.2, 0.3]), cam.project([0.1, 0.2, 0.3]))


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.update(K=[[800, 0, 320], [0, 0, 240], [0, 0, 1]]), "camera.K"),
        (lambda d: d.update(K=[[0, 0, 0], [0, 0, 0], [0, 0, 1]]), "camera.K"),
        (lambda d: d.update(K=[[800, 0, 320], [0, 800, 240]]), "camera.K"),
        (lambda d: d.update(K=[[800, 0, 320], [0, 800, 240], [0, 0, "1"]]), "camera.K[2][2]"),
        (lambda d: d.update(rvec=[0, 0]), "camera.rvec"),
        (lambda d: d.update(tvec=[0, 0, float("inf")]), "camera.tvec"),
        (lambda d: d.update(tvec=[0, True, 1]), "camera.tvec[1]"),
        (lambda d: d.update(dist=[0, 0, 0, 0, 0, 0]), "camera.dist"),
        (lambda d: d.pop("K"), "camera.K"),
        (lambda d: d.update(image_size=[640.5, 480]), "camera.image_size"),
        (lambda d: d.update(image_size=[0, 480]), "camera.image_size"),
    ],
)
def test_from_dict_rejects(mutate, field):
    d = _camera(np.zeros(5)).to_dict()
    mutate(d)
    with pytest.raises(FormatError) as info:
        Camera.from_dict(d, path="obs.json")
    assert info.value.field == field
    assert "obs.json" in str(info.value)


def test_constructor_rejects_bad_k():
    with pytest.raises(InputError, match="camera.K"):
        Camera(K=np.diag([800.0, 0.0, 1.0]), rvec=np.zeros(3), tvec=np.zeros(3))
    with pytest.raises(InputError, match="skew"):
        Camera(K=[[800, 3, 320], [0, 800, 240], [0, 0, 1]], rvec=np.zeros(3), tvec=np.zeros(3))


@pytest.mark.data
@pytest.mark.parametrize("source", ["35_01", "golf"])
@pytest.mark.parametrize("name", ["face", "side"])
def test_presets_on_real_motion(cmu_dir, source, name):
    from sgprob.mocap.motion import load_motion

    if source == "golf":
        motion = load_motion(bvh=cmu_dir / "golf" / "cmuGolf.bvh")
    else:
        motion = load_motion(asf=cmu_dir / "35" / "35.asf", amc=cmu_dir / "35" / "35_01.amc")
    P = motion.positions()
    cam = Camera.preset(name, P, motion.skeleton, margin=0.05)
    uv = cam.project(P)
    w, h = cam.image_size
    assert np.all((uv >= [0.05 * w - 1e-6, 0.05 * h - 1e-6]) & (uv <= [0.95 * w + 1e-6, 0.95 * h + 1e-6]))
    # Every point is in front of the camera, at a sensible distance for a full-body shot.
    depth = (P @ cam.R.T + cam.tvec)[..., 2]
    assert depth.min() > 1.0 and depth.max() < 20.0
    if source == "35_01" and name == "face":
        # The subject walks towards the camera: the root's depth decreases over the trial.
        assert depth[-1, 0] < depth[0, 0] - 3.0


def test_azimuth_rotates_the_viewpoint():
    P = _walker(forward=(0, 0, 1))
    face = Camera.preset("face", P, left_hip=1, right_hip=2)
    left = Camera.preset("face", P, left_hip=1, right_hip=2, azimuth_deg=90)
    # From the subject's left (+x) the camera looks along -x; the root height is kept.
    np.testing.assert_allclose(left.R[2], [-1, 0, 0], atol=1e-12)
    assert left.center[1] == pytest.approx(face.center[1])
    back = Camera.preset("face", P, left_hip=1, right_hip=2, azimuth_deg=180)
    np.testing.assert_allclose(back.R[2], [0, 0, 1], atol=1e-12)
    uv = left.project(P)
    assert np.all((uv >= [64 - 1e-6, 48 - 1e-6]) & (uv <= [576 + 1e-6, 432 + 1e-6]))
