"""Tests of sgprob.observations: the sgprob-observations/1 reader/writer and simulate()."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from sgprob.camera import Camera
from sgprob.errors import FormatError, InputError
from sgprob.mocap.motion import Motion
from sgprob.mocap.skeleton import Skeleton
from sgprob.observations import (
    Observations,
    RootInit,
    parse_observations,
    read_observations,
    simulate,
    write_observations,
)
from sgprob.results import image_fit, image_misfit

JOINTS = ("root", "lhipjoint", "rhipjoint", "lfemur", "rfemur", "head")


def small_skeleton() -> Skeleton:
    """A 6-joint y-up skeleton facing +z (left = +x), BVH-style offsets, root with 6 channels."""
    offsets = [[0, 0, 0], [0.1, -0.05, 0], [-0.1, -0.05, 0], [0, -0.45, 0], [0, -0.45, 0], [0, 0.7, 0]]
    channels = [(0, k) for k in ("tx", "ty", "tz", "rz", "rx", "ry")]
    channels += [(3, "rx"), (4, "rx"), (5, "ry")]
    return Skeleton(
        names=JOINTS,
        parents=[-1, 0, 0, 1, 2, 0],
        offsets=offsets,
        offset_in_own_frame=[False] * 6,
        pre_rotation=np.tile(np.eye(3), (6, 1, 1)),
        channels=channels,
    )


def small_walk(T: int = 48) -> Motion:
    """Walk 1.2 m along +z at 120 fps with swinging legs and a slight yaw."""
    t = np.linspace(0.0, 1.0, T)
    ch = np.zeros((T, 9))
    ch[:, 1] = 0.95
    ch[:, 2] = 1.2 * t
    ch[:, 5] = 0.1 * np.sin(2 * np.pi * t)  # ry (yaw)
    ch[:, 6] = 0.4 * np.sin(4 * np.pi * t)
    ch[:, 7] = -0.4 * np.sin(4 * np.pi * t)
    ch[:, 8] = 0.2 * t
    return Motion(small_skeleton(), ch, fps=120.0, source="synthetic")


def valid_doc() -> dict:
    cam = Camera.look_at([0, 1, 5], [0, 1, 0], image_size=(640, 480))
    camd = cam.to_dict()
    camd.pop("image_size")
    return {
        "format": "sgprob-observations/1",
        "fps": 30.0,
        "image_size": [640, 480],
        "camera": camd,
        "keypoints": ["lfemur", "rfemur", "head"],
        "frames": [
            [[300.5, 200.0, 1.0], [340.0, 201.0, 0.5], [320.0, 90.0, 1.0]],
            [[301.5, 202.0, 0.9], [None, None, 0], [321.0, 91.0, 1.0]],
            [[302.5, 204.0, 0.0], [342.0, 205.0, 1.0], [322.0, None, 0.7]],
        ],
        "init": {"root_position": [0.0, 0.95, 0.0], "root_rvec": [0.0, 0.0, 0.0]},
    }


def write_json(tmp_path, doc, name="obs.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def test_read_valid_document(tmp_path):
    obs = read_observations(write_json(tmp_path, valid_doc()), skeleton=small_skeleton())
    assert obs.fps == 30.0 and obs.image_size == (640, 480)
    assert obs.keypoints == ["lfemur", "rfemur", "head"]
    assert obs.uv.shape == (3, 3, 2) and obs.confidence.shape == (3, 3)
    np.testing.assert_array_equal(obs.uv[0, 1], [340.0, 201.0])
    # Missing: null u/v, or c == 0 -> NaN positions, confidence 0.
    expected_missing = np.array([[0, 0, 0], [0, 1, 0], [1, 0, 1]], bool)
    np.testing.assert_array_equal(obs.missing, expected_missing)
    assert np.all(np.isnan(obs.uv[expected_missing]))
    assert obs.confidence[1, 0] == pytest.approx(0.9)
    np.testing.assert_array_equal(obs.init.root_position, [0.0, 0.95, 0.0])
    assert obs.camera.K[0, 0] == 800


def test_init_is_optional(tmp_path):
    doc = valid_doc()
    del doc["init"]
    assert read_observations(write_json(tmp_path, doc)).init is None
    doc["init"] = None
    assert read_observations(write_json(tmp_path, doc)).init is None


def test_round_trip(tmp_path):
    obs = read_observations(write_json(tmp_path, valid_doc()))
    out = write_observations(obs, tmp_path / "copy.json")
    back = read_observations(out)
    np.testing.assert_array_equal(back.uv, obs.uv)
    np.testing.assert_array_equal(back.confidence, obs.confidence)
    assert back.camera == obs.camera and back.keypoints == obs.keypoints and back.fps == obs.fps
    np.testing.assert_array_equal(back.init.root_rvec, obs.init.root_rvec)
    text = out.read_text()
    assert "[null, null, 0]" in text
    assert json.loads(text)["format"] == "sgprob-observations/1"


def _set(path, value):
    def mutate(doc):
        target = doc
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return mutate


def _delete(path):
    def mutate(doc):
        target = doc
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    return mutate


BAD_DOCUMENTS = [
    (_set(["format"], "sgprob-observations/2"), "format"),
    (_delete(["format"]), "format"),
    (_delete(["frames"]), "frames"),
    (_set(["fps"], "30"), "fps"),
    (_set(["fps"], -1), "fps"),
    (_set(["fps"], float("nan")), "fps"),
    (_set(["image_size"], [640]), "image_size"),
    (_set(["image_size"], [640, 0]), "image_size"),
    (_set(["image_size"], [640, True]), "image_size[1]"),
    (_set(["camera", "K"], [[800, 0, 320], [0, 0, 240], [0, 0, 1]]), "camera.K"),
    (_set(["camera", "K", 1, 1], "800"), "camera.K[1][1]"),
    (_set(["camera", "tvec", 2], float("inf")), "camera.tvec"),
    (_set(["camera"], []), "camera"),
    (_set(["keypoints", 1], "rknee"), "keypoints[1]"),
    (_set(["keypoints", 1], 3), "keypoints[1]"),
    (_set(["keypoints", 1], "lfemur"), "keypoints[1]"),
    (_set(["frames", 1], [[1, 2, 1], [3, 4, 1]]), "frames[1]"),
    (_set(["frames", 2, 1], [342.0, 205.0]), "frames[2][1]"),
    (_set(["frames", 2, 1, 0], float("nan")), "frames[2][1][0]"),
    (_set(["frames", 2, 1, 1], float("-inf")), "frames[2][1][1]"),
    (_set(["frames", 0, 2, 2], 1.5), "frames[0][2][2]"),
    (_set(["frames", 0, 2, 2], None), "frames[0][2][2]"),
    (_set(["frames", 0, 0, 0], "300"), "frames[0][0][0]"),
    (_set(["frames", 0, 0, 0], False), "frames[0][0][0]"),
    (_set(["frames", 0], {"u": 1}), "frames[0]"),
    (_set(["frames"], []), "frames"),
    (_set(["init"], {"root_position": [0, 1], "root_rvec": [0, 0, 0]}), "init.root_position"),
    (_set(["init"], {"root_position": [0, 1, 2]}), "init.root_rvec"),
    (_set(["init"], [0, 1, 2]), "init"),
]


@pytest.mark.parametrize("mutate, field", BAD_DOCUMENTS)
def test_rejects_with_field(tmp_path, mutate, field):
    doc = copy.deepcopy(valid_doc())
    mutate(doc)
    path = write_json(tmp_path, doc)
    with pytest.raises(FormatError) as info:
        read_observations(path, skeleton=small_skeleton())
    assert info.value.field == field, str(info.value)
    assert str(path) in str(info.value)


def test_unknown_keypoint_lists_close_matches(tmp_path):
    doc = valid_doc()
    doc["keypoints"][2] = "haed"
    with pytest.raises(FormatError, match="did you mean 'head'"):
        read_observations(write_json(tmp_path, doc), skeleton=small_skeleton())
    # Without a skeleton any names are accepted.
    assert read_observations(write_json(tmp_path, doc)).keypoints[2] == "haed"


def test_nan_literal_in_file_is_rejected_with_field(tmp_path):
    text = json.dumps(valid_doc()).replace("300.5", "NaN")
    p = tmp_path / "nan.json"
    p.write_text(text)
    with pytest.raises(FormatError) as info:
        read_observations(p)
    assert info.value.field == "frames[0][0][0]"


def test_huge_number_is_non_finite(tmp_path):
    text = json.dumps(valid_doc()).replace("300.5", "1e999")
    p = tmp_path / "huge.json"
    p.write_text(text)
    with pytest.raises(FormatError, match="non-finite") as info:
        read_observations(p)
    assert info.value.field == "frames[0][0][0]"


def test_truncated_and_non_json_files(tmp_path):
    text = json.dumps(valid_doc(), indent=1)
    p = tmp_path / "cut.json"
    p.write_text(text[: len(text) // 2])
    with pytest.raises(FormatError, match="invalid JSON") as info:
        read_observations(p)
    assert info.value.line is not None and info.value.line > 1
    assert "cut.json:" in str(info.value)
    p.write_bytes(b"\xff\xfe garbage")
    with pytest.raises(FormatError, match="UTF-8"):
        read_observations(p)
    with pytest.raises(FormatError, match="cannot read"):
        read_observations(tmp_path / "absent.json")
    p.write_text("[1, 2, 3]")
    with pytest.raises(FormatError, match="JSON object"):
        read_observations(p)


def test_parse_in_memory_document():
    obs = parse_observations(valid_doc())
    assert isinstance(obs, Observations) and obs.n_frames == 3


def test_observations_constructor_checks():
    cam = Camera.look_at([0, 1, 5], [0, 1, 0])
    with pytest.raises(InputError, match="uv"):
        Observations(30, (640, 480), cam, ["a"], np.zeros((2, 2, 2)), np.ones((2, 2)))
    with pytest.raises(InputError, match="confidence"):
        Observations(30, (640, 480), cam, ["a"], np.zeros((2, 1, 2)), 2 * np.ones((2, 1)))
    with pytest.raises(InputError, match="image_size"):
        Observations(30, (320, 240), cam, ["a"], np.zeros((2, 1, 2)), np.ones((2, 1)))
    with pytest.raises(InputError):
        RootInit([0, 0], [0, 0, 0])


# ---------------------------------------------------------------------------------------- simulate
def test_simulate_noise_free_matches_projection():
    motion = small_walk()
    obs, truth = simulate(motion, ["lfemur", "rfemur", "head"], camera="face", noise=0.0, rng=0, step=4)
    assert obs.n_frames == 12 and obs.fps == pytest.approx(30.0)
    positions = motion.skeleton.forward(motion.channels[::4])
    np.testing.assert_allclose(truth.joints3d, positions)
    idx = [JOINTS.index(n) for n in ("lfemur", "rfemur", "head")]
    np.testing.assert_allclose(obs.uv, obs.camera.project(positions[:, idx]), atol=1e-9)
    assert truth.backend == "truth" and truth.prior == "none"
    assert list(truth.joint_names) == list(JOINTS)
    np.testing.assert_array_equal(truth.extras["frame_index"], np.arange(0, 48, 4))
    np.testing.assert_array_equal(truth.extras["channels"], motion.channels[::4])
    assert truth.pose is None and truth.latent is None
    # Root pose: position from the channels, rotation vector of the yaw.
    np.testing.assert_allclose(truth.root[:, :3], positions[:, 0], atol=1e-12)
    np.testing.assert_allclose(truth.root[:, 4], motion.channels[::4, 5], atol=1e-12)
    np.testing.assert_allclose(obs.init.root_position, truth.root[0, :3])
    np.testing.assert_allclose(obs.init.root_rvec, truth.root[0, 3:])
    # Every keypoint of every frame is inside the image (the preset frames the subject).
    w, h = obs.image_size
    assert np.all((obs.uv >= 0) & (obs.uv <= [w, h]))


def test_simulate_noise_and_dropout_statistics():
    motion = small_walk(T=400)
    keypoints = ["lfemur", "rfemur", "head", "lhipjoint"]
    clean, _ = simulate(motion, keypoints, camera="side", noise=0.0, rng=1, step=1)
    noisy, _ = simulate(motion, keypoints, camera="side", noise=3.0, dropout=0.2, rng=1, step=1)
    resid = (noisy.uv - clean.uv)[~noisy.missing]
    assert resid.std() == pytest.approx(3.0, rel=0.06)
    assert abs(resid.mean()) < 0.2
    assert noisy.missing.mean() == pytest.approx(0.2, abs=0.03)
    assert np.all(np.isnan(noisy.uv[noisy.missing])) and np.all(noisy.confidence[noisy.missing] == 0)
    again, _ = simulate(motion, keypoints, camera="side", noise=3.0, dropout=0.2, rng=1, step=1)
    np.testing.assert_array_equal(again.uv, noisy.uv)


def test_image_fit_of_the_truth_is_the_noise_and_flags_a_wrong_frame():
    motion = small_walk(T=400)
    keypoints = ["lfemur", "rfemur", "head", "lhipjoint"]
    obs, truth = simulate(motion, keypoints, camera="side", noise=3.0, dropout=0.2, rng=1, step=1)
    rms = image_fit(truth, obs)
    # At the truth the mean squared 2D residual is 2σ².
    assert np.sqrt(np.nanmean(rms ** 2)) == pytest.approx(np.sqrt(2) * 3.0, rel=0.05)
    assert image_misfit(rms, 3.0).mean() < 0.01
    # Frame 7 with every keypoint missing has no fit; frame 5 moved 0.3 m sideways is flagged.
    obs.confidence[7] = 0.0
    moved = copy.deepcopy(truth)
    moved.joints3d[5, :, 0] += 0.3
    rms = image_fit(moved, obs)
    assert np.isnan(rms[7]) and not image_misfit(rms, 3.0)[7]
    assert rms[5] > 20 and image_misfit(rms, 3.0)[5]
    with pytest.raises(InputError, match="frames"):
        image_fit(moved, obs.first_frames(10))
    renamed = copy.deepcopy(truth)
    renamed.joint_names = np.array(["hips" if n == "head" else n for n in renamed.joint_names])
    with pytest.raises(InputError, match="head"):
        image_fit(renamed, obs)


def test_simulate_round_trips_through_files(tmp_path):
    obs, truth = simulate(small_walk(), ["head", "lfemur"], dropout=0.3, rng=3, start=4, stop=40, step=2)
    path = write_observations(obs, tmp_path / "sim.json")
    back = read_observations(path, skeleton=small_skeleton())
    np.testing.assert_array_equal(back.uv, obs.uv)
    truth_path = truth.save(tmp_path / "truth.npz")
    from sgprob.results import load_result

    loaded = load_result(truth_path)
    np.testing.assert_array_equal(loaded.joints3d, truth.joints3d)
    np.testing.assert_array_equal(loaded.extras["channels"], truth.extras["channels"])


def test_simulate_with_explicit_camera_and_errors():
    motion = small_walk()
    cam = Camera.look_at([0, 1, 6], [0, 1, 0])
    obs, _ = simulate(motion, ["head"], camera=cam, noise=0.0)
    assert obs.camera is cam
    with pytest.raises(InputError, match="lfemur"):
        simulate(motion, ["lknee"])  # the message lists the valid names
    with pytest.raises(InputError):
        simulate(motion, ["head"], dropout=1.5)
    with pytest.raises(InputError):
        simulate(motion, ["head"], start=100)
    with pytest.raises(InputError):
        simulate(motion, ["head"], camera="top")


def test_simulate_with_layout_gives_pose():
    class Layout:
        def split(self, channels):
            return channels[:, :6], channels[:, 6:]

    motion = small_walk()
    _, truth = simulate(motion, ["head"], layout=Layout())
    np.testing.assert_array_equal(truth.pose, motion.channels[::4, 6:])


@pytest.mark.data
def test_simulate_real_walk(cmu_dir, tmp_path):
    from sgprob.mocap.motion import load_motion

    motion = load_motion(asf=cmu_dir / "35" / "35.asf", amc=cmu_dir / "35" / "35_01.amc")
    keypoints = ["lfemur", "rfemur", "ltibia", "rtibia", "head", "lwrist", "rwrist"]
    obs, truth = simulate(motion, keypoints, camera="side", noise=2.0, rng=5)
    assert obs.n_frames == 90 and obs.fps == pytest.approx(30.0)
    assert truth.joints3d.shape == (90, 31, 3) and truth.extras["channels"].shape == (90, 62)
    # The initial root pose is the root joint's world position and orientation in frame 0.
    import cv2

    positions, rotations = motion.skeleton.forward(motion.channels[0], rotations=True)
    np.testing.assert_allclose(obs.init.root_position, positions[0], atol=1e-12)
    R_init, _ = cv2.Rodrigues(np.array(obs.init.root_rvec))
    np.testing.assert_allclose(R_init, rotations[0], atol=1e-9)
    back = read_observations(write_observations(obs, tmp_path / "walk.json"), skeleton=motion.skeleton)
    np.testing.assert_allclose(back.uv, obs.uv)
