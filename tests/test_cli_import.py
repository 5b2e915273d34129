"""A COCO and an OpenPose file are imported with ``sgprob import`` and tracked with ``sgprob track``."""

import json

import numpy as np
import pytest

from sgprob.cli import main
from sgprob.importers import BODY25_NAMES, BODY25_TO_BVH, COCO17_NAMES, COCO_TO_BVH
from sgprob.observations import read_observations
from sgprob.resources_path import resource_path
from sgprob.results import load_result

SWING = str(resource_path("synthetic_golf.bvh"))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A PCA prior of the synthetic swing, an observation file (camera + init) and the true joints."""
    folder = tmp_path_factory.mktemp("import")
    assert main(["train", "--bvh", SWING, "--frames", "80:400", "--poses", "35", "--kind", "pca",
                 "--out", str(folder / "model.npz")]) == 0
    assert main(["simulate", "--bvh", SWING, "--frames", "100:124", "--keypoints", "LeftLeg,RightLeg",
                 "--out", str(folder / "template.json"), "--truth", str(folder / "truth.npz")]) == 0
    return folder, read_observations(folder / "template.json"), load_result(folder / "truth.npz")


def _pixels(observations, truth, joint):
    names = list(truth.joint_names)
    return observations.camera.project(truth.joints3d[:, names.index(joint)])  # (T, 2)


def _track_and_score(folder, observations_file):
    result = folder / (observations_file.stem + "_result.npz")
    assert main(["track", "--model", str(folder / "model.npz"), "--observations", str(observations_file),
                 "--out", str(result)]) == 0
    truth, tracked = load_result(folder / "truth.npz"), load_result(result)
    return float(np.mean(np.linalg.norm(truth.joints3d - tracked.joints3d, axis=-1)))


def test_coco_results_are_imported_and_tracked(scene):
    folder, template, truth = scene
    detections = []
    for name in COCO17_NAMES:
        assert name in COCO_TO_BVH or name in ("left_eye", "right_eye", "left_ear", "right_ear", "nose")
    columns = {name: _pixels(template, truth, joint) for name, joint in COCO_TO_BVH.items()}
    for t in range(template.n_frames):
        keypoints = []
        for name in COCO17_NAMES:
            keypoints += [*columns[name][t], 2] if name in columns else [0.0, 0.0, 0]
        detections.append({"image_id": t, "category_id": 1, "keypoints": keypoints, "score": 0.9})
    (folder / "coco.json").write_text(json.dumps(detections))
    out = folder / "coco_obs.json"
    assert main(["import", "--format", "coco", "--input", str(folder / "coco.json"), "--skeleton", "bvh",
                 "--camera-from", str(folder / "template.json"), "--out", str(out)]) == 0
    imported = read_observations(out)
    assert imported.init is not None and imported.n_frames == template.n_frames
    assert _track_and_score(folder, out) < 0.15


def test_openpose_folder_is_imported_and_tracked(scene):
    folder, template, truth = scene
    frames = folder / "openpose"
    frames.mkdir()
    columns = {name: _pixels(template, truth, joint) for name, joint in BODY25_TO_BVH.items()}
    for t in range(template.n_frames):
        flat = []
        for name in BODY25_NAMES:
            flat += [*columns[name][t], 0.9] if name in columns else [0.0, 0.0, 0.0]
        (frames / f"clip_{t:012d}_keypoints.json").write_text(json.dumps({"people": [{"pose_keypoints_2d": flat}]}))
    out = folder / "openpose_obs.json"
    assert main(["import", "--format", "openpose", "--input", str(frames), "--skeleton", "bvh",
                 "--camera-from", str(folder / "template.json"), "--out", str(out)]) == 0
    assert _track_and_score(folder, out) < 0.15
