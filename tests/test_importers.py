"""COCO-17 and OpenPose BODY_25 importers: selection, ordering, missing keypoints, mappings, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgprob.camera import Camera
from sgprob.errors import FormatError, InputError
from sgprob.importers import (
    BODY25_NAMES,
    BODY25_TO_ASF,
    BODY25_TO_BVH,
    COCO17_NAMES,
    COCO_TO_ASF,
    COCO_TO_BVH,
    default_mapping,
    import_keypoints,
    main,
    read_coco_keypoints,
    read_openpose_dir,
)
from sgprob.observations import read_observations, write_observations

CAM = Camera.look_at([0.0, 1.0, 5.0], [0.0, 1.0, 0.0], image_size=(640, 480))


def coco_kps(offset, missing=()):
    """17 keypoints at (offset + 10 k, offset + 10 k + 1), v=2, except v=0 at ``missing``."""
    out = []
    for k in range(17):
        out += [0.0, 0.0, 0] if k in missing else [offset + 10.0 * k, offset + 10.0 * k + 1, 2]
    return out


def write_json(path, doc):
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture
def coco_file(tmp_path):
    doc = [
        {"image_id": 7, "category_id": 1, "keypoints": coco_kps(100.0), "score": 0.3},
        {"image_id": 7, "category_id": 1, "keypoints": coco_kps(200.0, missing=(13,)), "score": 0.9},
        {"image_id": 3, "category_id": 1, "keypoints": coco_kps(300.0), "score": 0.5},
        {"image_id": 3, "category_id": 2, "keypoints": coco_kps(400.0), "score": 1.0},  # not a person
    ]
    return write_json(tmp_path / "det.json", doc)


def test_coco_best_person_ordering_and_missing(coco_file):
    obs = read_coco_keypoints(coco_file, CAM, 25.0)
    assert obs.fps == 25.0 and obs.camera == CAM and obs.image_size == (640, 480)
    assert obs.keypoints == [COCO_TO_ASF[n] for n in COCO17_NAMES if n in COCO_TO_ASF]
    assert obs.uv.shape == (2, 13, 2)
    knee = obs.keypoints.index("lfemur")  # COCO left_knee, index 13
    wrist = obs.keypoints.index("lradius")  # COCO left_wrist, index 9
    # Frame 0 is image 3 (ids ascending), the person detection with offset 300.
    np.testing.assert_allclose(obs.uv[0, wrist], [390.0, 391.0])
    # Frame 1 is image 7: the higher-scoring detection (offset 200), whose left knee is unlabelled.
    np.testing.assert_allclose(obs.uv[1, wrist], [290.0, 291.0])
    assert np.all(np.isnan(obs.uv[1, knee])) and obs.confidence[1, knee] == 0.0
    assert obs.confidence[1, wrist] == 1.0
    scored = read_coco_keypoints(coco_file, CAM, 25.0, use_score=True)
    assert scored.confidence[1, wrist] == pytest.approx(0.9) and scored.confidence[0, wrist] == pytest.approx(0.5)


def test_coco_image_ids_and_bvh_mapping(coco_file):
    obs = read_coco_keypoints(coco_file, CAM, 30.0, mapping="bvh", image_ids=[3, 5, 7])
    assert obs.keypoints == [COCO_TO_BVH[n] for n in COCO17_NAMES if n in COCO_TO_BVH]
    assert obs.uv.shape[0] == 3 and np.all(np.isnan(obs.uv[1])) and np.all(obs.confidence[1] == 0)
    np.testing.assert_allclose(obs.uv[2, obs.keypoints.index("LeftLeg")], [np.nan, np.nan])
    custom = read_coco_keypoints(coco_file, CAM, 30.0, mapping={"nose": "head", "right_ankle": "rtibia"})
    assert custom.keypoints == ["head", "rtibia"]
    np.testing.assert_allclose(custom.uv[0], [[300.0, 301.0], [460.0, 461.0]])
    with pytest.raises(InputError, match="not in image_ids"):
        read_coco_keypoints(coco_file, CAM, 30.0, image_ids=[3])


def test_coco_annotation_file_without_scores(tmp_path):
    doc = {"annotations": [
        {"image_id": 1, "category_id": 1, "keypoints": coco_kps(0.0, missing=range(10))},
        {"image_id": 1, "category_id": 1, "keypoints": coco_kps(50.0, missing=(0,))},
    ]}
    obs = read_coco_keypoints(write_json(tmp_path / "ann.json", doc), CAM, 30.0)
    # The annotation with more labelled keypoints wins.
    np.testing.assert_allclose(obs.uv[0, obs.keypoints.index("rtibia")], [210.0, 211.0])
    assert np.isnan(obs.uv[0, obs.keypoints.index("head")]).all()


@pytest.mark.parametrize("doc, field", [
    ([{"image_id": 1, "category_id": 1, "keypoints": [1.0] * 50, "score": 1.0}], "[0].keypoints"),
    ([{"image_id": 1, "category_id": 1, "keypoints": ["a"] * 51, "score": 1.0}], "[0].keypoints"),
    ([{"category_id": 1, "keypoints": [1.0] * 51, "score": 1.0}], "[0].image_id"),
    ([{"image_id": "x", "category_id": 1, "keypoints": [1.0] * 51, "score": 1.0}], "[0].image_id"),
    ([{"image_id": 1, "category_id": 1, "keypoints": [1.0] * 51}], "[0].score"),
    ([{"image_id": 1, "category_id": 1, "keypoints": [1.0] * 51, "score": "high"}], "[0].score"),
    ([5], "[0]"),
    ({"images": []}, None),
])
def test_coco_malformed(tmp_path, doc, field):
    path = write_json(tmp_path / "bad.json", doc)
    with pytest.raises(FormatError) as err:
        read_coco_keypoints(path, CAM, 30.0)
    assert "bad.json" in str(err.value)
    if field:
        assert err.value.field == field


def test_coco_invalid_json_and_missing_file(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('[{"image_id": 1,\n "keypoints": [1, 2,]}]')
    with pytest.raises(FormatError, match="broken.json:2"):
        read_coco_keypoints(path, CAM, 30.0)
    with pytest.raises(FormatError, match="no such file"):
        read_coco_keypoints(tmp_path / "none.json", CAM, 30.0)
    empty = write_json(tmp_path / "empty.json", [])
    with pytest.raises(FormatError, match="no detections"):
        read_coco_keypoints(empty, CAM, 30.0)


def body25(offset, conf=0.8, missing=()):
    out = []
    for k in range(25):
        out += [0.0, 0.0, 0.0] if k in missing else [offset + k, offset + 2.0 * k, conf]
    return out


@pytest.fixture
def openpose_dir(tmp_path):
    d = tmp_path / "op"
    d.mkdir()
    write_json(d / "clip_2_keypoints.json", {"version": 1.3, "people": [
        {"pose_keypoints_2d": body25(10.0, conf=0.2)}, {"pose_keypoints_2d": body25(20.0, conf=0.7, missing=(4,))}]})
    write_json(d / "clip_10_keypoints.json", {"people": []})
    write_json(d / "clip_1_keypoints.json", {"people": [{"pose_keypoints_2d": body25(30.0, conf=1.3)}]})
    (d / "notes.txt").write_text("ignored")
    return d


def test_openpose_order_person_and_missing(openpose_dir):
    obs = read_openpose_dir(openpose_dir, CAM, 30.0)
    assert obs.keypoints == [BODY25_TO_ASF[n] for n in BODY25_NAMES if n in BODY25_TO_ASF]
    assert obs.uv.shape == (3, len(BODY25_TO_ASF), 2)
    wrist = obs.keypoints.index("rradius")  # RWrist, BODY_25 index 4
    neck = obs.keypoints.index("thorax")  # Neck, index 1
    # Natural order: clip_1, clip_2, clip_10.
    np.testing.assert_allclose(obs.uv[0, neck], [31.0, 32.0])
    assert obs.confidence[0, neck] == 1.0  # 1.3 clipped
    # clip_2: the person with the larger total confidence, whose right wrist is missing.
    np.testing.assert_allclose(obs.uv[1, neck], [21.0, 22.0])
    assert obs.confidence[1, neck] == pytest.approx(0.7)
    assert np.isnan(obs.uv[1, wrist]).all() and obs.confidence[1, wrist] == 0
    assert np.isnan(obs.uv[2]).all()  # no people
    bvh = read_openpose_dir(openpose_dir, CAM, 30.0, mapping="bvh")
    assert "LeftFoot" in bvh.keypoints and "LeftToeBase" not in bvh.keypoints
    np.testing.assert_allclose(bvh.uv[0, bvh.keypoints.index("Hips")], [38.0, 46.0])  # MidHip, index 8


def test_openpose_malformed(tmp_path):
    d = tmp_path / "op"
    d.mkdir()
    with pytest.raises(FormatError, match="no \\*_keypoints.json"):
        read_openpose_dir(d, CAM, 30.0)
    write_json(d / "a_keypoints.json", {"people": [{"pose_keypoints_2d": [1.0] * 54}]})
    with pytest.raises(FormatError) as err:
        read_openpose_dir(d, CAM, 30.0)
    assert "a_keypoints.json" in str(err.value) and err.value.field == "people[0].pose_keypoints_2d"
    assert "75" in str(err.value)
    write_json(d / "a_keypoints.json", {"persons": []})
    with pytest.raises(FormatError, match="people"):
        read_openpose_dir(d, CAM, 30.0)
    with pytest.raises(FormatError, match="directory"):
        read_openpose_dir(d / "a_keypoints.json", CAM, 30.0)


def test_mapping_errors(coco_file):
    with pytest.raises(InputError, match="unknown coco keypoints"):
        read_coco_keypoints(coco_file, CAM, 30.0, mapping={"left_toe": "ltoes"})
    with pytest.raises(InputError, match="same joint"):
        read_coco_keypoints(coco_file, CAM, 30.0, mapping={"left_eye": "head", "nose": "head"})
    with pytest.raises(InputError, match="no default mapping"):
        default_mapping("coco", "smpl")
    with pytest.raises(InputError, match="fps"):
        read_coco_keypoints(coco_file, CAM, -1.0)


def test_default_tables_name_real_joints(cmu_dir):
    from sgprob.mocap import read_asf
    from sgprob.mocap.bvh import read_bvh

    asf = set(read_asf(cmu_dir / "35" / "35.asf").names)
    bvh = set(read_bvh(cmu_dir / "golf" / "cmuGolf.bvh").skeleton.names)
    for table in (COCO_TO_ASF, BODY25_TO_ASF):
        assert set(table.values()) <= asf
    for table in (COCO_TO_BVH, BODY25_TO_BVH):
        assert set(table.values()) <= bvh


def test_round_trip_through_observation_file(coco_file, tmp_path, cmu_dir):
    from sgprob.mocap import read_asf

    sk = read_asf(cmu_dir / "35" / "35.asf")
    obs = read_coco_keypoints(coco_file, CAM.to_dict(), 30.0, skeleton=sk)
    write_observations(obs, tmp_path / "obs.json")
    back = read_observations(tmp_path / "obs.json", skeleton=sk)
    assert back.keypoints == obs.keypoints
    np.testing.assert_allclose(back.uv, obs.uv, equal_nan=True)
    np.testing.assert_allclose(back.confidence, obs.confidence)


def test_command_line(coco_file, openpose_dir, tmp_path, capsys):
    cam = write_json(tmp_path / "cam.json", CAM.to_dict())
    assert main(["coco", str(coco_file), "--camera", str(cam), "--fps", "30", "--out", str(tmp_path / "a.json")]) == 0
    assert read_observations(tmp_path / "a.json").uv.shape == (2, 13, 2)
    assert main(["openpose", str(openpose_dir), "--camera", str(cam), "--fps", "30", "--skeleton", "bvh",
                 "--out", str(tmp_path / "b.json")]) == 0
    assert "3 frames" in capsys.readouterr().out
    assert main(["coco", str(tmp_path / "missing.json"), "--camera", str(cam), "--fps", "30",
                 "--out", str(tmp_path / "c.json")]) == 2
    assert "sgprob: error:" in capsys.readouterr().err


def test_import_keypoints_dispatch(coco_file, openpose_dir):
    a = import_keypoints(coco_file, "coco", CAM, 30.0, skeleton="bvh", use_score=True)
    b = read_coco_keypoints(coco_file, CAM, 30.0, mapping="bvh", use_score=True)
    assert a.keypoints == b.keypoints and np.array_equal(a.confidence, b.confidence)
    c = import_keypoints(openpose_dir, "openpose", CAM, 30.0, image_size=(640, 480))
    assert sorted(c.keypoints) == sorted(BODY25_TO_ASF.values())
    with pytest.raises(InputError, match="unknown keypoint format"):
        import_keypoints(coco_file, "h36m", CAM, 30.0)
    with pytest.raises(InputError, match="image_size"):
        import_keypoints(coco_file, "coco", CAM, 30.0, image_size=(100, 100))
