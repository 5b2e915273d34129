"""Bad input to the ``sgprob`` command line: exit code 2 and one line ``sgprob: error: ...`` naming the file.

Every broken file is made from a small *valid* file (checked to pass first), so that each case fails
for the one defect it introduces.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sgprob.cli import main

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = 12  # frames kept in the small AMC / BVH samples


# ----------------------------------------------------------------------------- helpers
def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, out, err, names=None):
    """Exit 2, exactly one stderr line starting 'sgprob: error:', naming ``names`` (a path), no traceback."""
    assert "Traceback" not in err
    assert code == 2, (code, err)
    assert err.endswith("\n") and err.count("\n") == 1, f"expected one stderr line, got:\n{err}"
    assert err.startswith("sgprob: error: ")
    if names is not None:
        assert str(names) in err, f"{names} not named in: {err}"
    assert "Traceback" not in out


def replace_once(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def replace_first(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


@pytest.fixture(autouse=True)
def _offline(monkeypatch):
    monkeypatch.setenv("SGPROB_OFFLINE", "1")


@pytest.fixture(scope="module")
def good(cmu_dir, tmp_path_factory):
    """Small valid inputs of every kind, and their text."""
    d = tmp_path_factory.mktemp("good")
    asf_text = (cmu_dir / "35" / "35.asf").read_text()
    amc_lines = (cmu_dir / "35" / "35_01.amc").read_text().splitlines()
    stop = amc_lines.index(str(N_FRAMES + 1))  # the line of frame number N_FRAMES + 1
    amc_text = "\n".join(amc_lines[:stop]) + "\n"
    bvh_lines = (cmu_dir / "golf" / "cmuGolf.bvh").read_text().splitlines()
    motion = bvh_lines.index("MOTION")
    bvh_text = "\n".join(
        bvh_lines[:motion] + ["MOTION", f"Frames: {N_FRAMES}", bvh_lines[motion + 2]]
        + bvh_lines[motion + 3 : motion + 3 + N_FRAMES]
    ) + "\n"
    files = {"asf": d / "s.asf", "amc": d / "s.amc", "bvh": d / "s.bvh"}
    files["asf"].write_text(asf_text)
    files["amc"].write_text(amc_text)
    files["bvh"].write_text(bvh_text)
    files["obs"], files["truth"] = d / "obs.json", d / "truth.npz"
    assert main(["simulate", "--asf", str(files["asf"]), "--amc", str(files["amc"]), "--keypoints", "head,lfemur",
                 "--out", str(files["obs"]), "--truth", str(files["truth"])]) == 0
    files["bvh_truth"] = d / "bvh_truth.npz"
    assert main(["simulate", "--bvh", str(files["bvh"]), "--keypoints", "Head", "--out", str(d / "bvh_obs.json"),
                 "--truth", str(files["bvh_truth"])]) == 0
    files["coco"] = d / "coco.json"
    files["coco"].write_text(json.dumps([
        {"image_id": t, "category_id": 1, "keypoints": [300.0, 200.0 + t, 2] + [310.0, 210.0, 2] * 16,
         "score": 0.9}
        for t in range(3)
    ]))
    text = {"asf": asf_text, "amc": amc_text, "bvh": bvh_text, "obs": files["obs"].read_text(),
            "coco": files["coco"].read_text()}
    return files, text


def write(tmp_path, name, content):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


def test_good_samples_work(good, capsys, tmp_path):
    files, _ = good
    code, _, err = run(capsys, "import", "--format", "coco", "--input", files["coco"], "--camera-from", files["obs"],
                       "--out", tmp_path / "imp.json")
    assert code == 0, err
    code, _, err = run(capsys, "evaluate", "--truth", files["truth"], "--result", files["truth"])
    assert code == 0, err


# ----------------------------------------------------------------------------- ASF
def _asf_cases(asf):
    cut = asf.index("name ltibia")
    return {
        "truncated in bonedata": asf[:cut],
        "truncated hierarchy": asf[: asf.index("    rhipjoint rfemur")],
        "missing hierarchy": asf[: asf.index(":hierarchy")],
        "non-numeric length": replace_once(asf, "length 7.41015", "length seven"),
        "non-numeric direction": replace_first(asf, "direction 0.34202 -0.939693 0", "direction 0.34202 x 0"),
        "short direction": replace_first(asf, "direction 0.34202 -0.939693 0", "direction 0.34202 -0.939693"),
        "unknown bone in hierarchy": replace_once(asf, "    lfemur ltibia\n", "    lfemur ltibiaa\n"),
        "bad dof": replace_first(asf, "dof rx ry rz", "dof rx ry rq"),
        "bad limits": replace_first(asf, "limits (-160.0 20.0)", "limits (-160.0 abc)"),
        "empty": "",
        "not text": b"\xff\xfe\x00garbage\x81",
    }


ASF_CASE_NAMES = ["truncated in bonedata", "truncated hierarchy", "missing hierarchy", "non-numeric length",
                  "non-numeric direction", "short direction", "unknown bone in hierarchy", "bad dof", "bad limits",
                  "empty", "not text"]


@pytest.mark.parametrize("case", ASF_CASE_NAMES)
def test_broken_asf(case, good, capsys, tmp_path):
    files, text = good
    bad = write(tmp_path, "broken.asf", _asf_cases(text["asf"])[case])
    result = run(capsys, "simulate", "--asf", bad, "--amc", files["amc"], "--keypoints", "head",
                 "--out", tmp_path / "o.json")
    assert_one_line_error(*result, names=bad)
    assert not (tmp_path / "o.json").exists()


# ----------------------------------------------------------------------------- AMC
def _amc_cases(amc):
    frame3 = amc.index("\n3\n")
    return {
        "too few values": replace_first(amc, "lfemur -27.9936 -4.46438 -9.04925", "lfemur -27.9936 -4.46438"),
        "too many values": replace_first(amc, "ltibia 22.5608", "ltibia 22.5608 1.0"),
        "root too short": replace_first(amc, "root 4.40047 17.8934 -21.0986 -0.943965 -8.37963 -7.42612",
                                        "root 4.40047 17.8934 -21.0986 -0.943965 -8.37963"),
        "unknown bone": replace_first(amc, "lfemur -27.9936", "lfemurr -27.9936"),
        "non-numeric": replace_first(amc, "ltibia 22.5608", "ltibia 22.5a08"),
        "nan value": replace_first(amc, "ltibia 22.5608", "ltibia nan"),
        "truncated mid frame": amc[: frame3 + 40],
        "bone before first frame": replace_first(amc, ":DEGREES\n1\n", ":DEGREES\nltibia 1.0\n1\n"),
        "frame numbers out of order": replace_first(amc, "\n3\n", "\n7\n"),
        "no frames": amc[: amc.index("\n1\n") + 1],
        "not text": b"\x00\xff\xfe" * 50,
    }


AMC_CASE_NAMES = ["too few values", "too many values", "root too short", "unknown bone", "non-numeric", "nan value",
                  "truncated mid frame", "bone before first frame", "frame numbers out of order", "no frames",
                  "not text"]


@pytest.mark.parametrize("case", AMC_CASE_NAMES)
def test_broken_amc(case, good, capsys, tmp_path):
    files, text = good
    bad = write(tmp_path, "broken.amc", _amc_cases(text["amc"])[case])
    result = run(capsys, "simulate", "--asf", files["asf"], "--amc", bad, "--keypoints", "head",
                 "--out", tmp_path / "o.json")
    assert_one_line_error(*result, names=bad)


# ----------------------------------------------------------------------------- BVH
def _bvh_cases(bvh):
    lines = bvh.splitlines()
    motion = lines.index("MOTION")
    first, last = motion + 3, len(lines) - 1
    row = lines[first].split()

    def with_row(values, at=first):
        return "\n".join(lines[:at] + [" ".join(values)] + lines[at + 1 :]) + "\n"

    return {
        "missing MOTION": "\n".join(lines[:motion]) + "\n",
        "MOTION without frames lines": "\n".join(lines[: motion + 1]) + "\n",
        "row too short": with_row(row[:-1]),
        "row too long": with_row(row + ["0.0"]),
        "non-numeric": with_row(row[:5] + ["abc"] + row[6:]),
        "nan value": with_row(row[:5] + ["nan"] + row[6:], at=last),
        "fewer rows than Frames": "\n".join(lines[:-3]) + "\n",
        "more rows than Frames": bvh + lines[last] + "\n",
        "truncated hierarchy": bvh[: bvh.index("JOINT LeftForeArm")],
        "channel count mismatch": replace_first(bvh, "CHANNELS 3 Zrotation Xrotation Yrotation",
                                                "CHANNELS 3 Zrotation Xrotation"),
        "unknown channel": replace_first(bvh, "CHANNELS 3 Zrotation Xrotation Yrotation",
                                         "CHANNELS 3 Zrotation Xrotation Wrotation"),
        "non-numeric offset": replace_first(bvh, "OFFSET", "OFFSET x"),
        "bad frame time": replace_once(bvh, lines[motion + 2], "Frame Time: 0"),
        "bad frame count": replace_once(bvh, f"Frames: {N_FRAMES}", "Frames: twelve"),
        "no HIERARCHY": bvh[bvh.index("ROOT") :],
        "empty": "",
    }


BVH_CASE_NAMES = ["missing MOTION", "MOTION without frames lines", "row too short", "row too long", "non-numeric",
                  "nan value", "fewer rows than Frames", "more rows than Frames", "truncated hierarchy",
                  "channel count mismatch", "unknown channel", "non-numeric offset", "bad frame time",
                  "bad frame count", "no HIERARCHY", "empty"]


@pytest.mark.parametrize("case", BVH_CASE_NAMES)
def test_broken_bvh(case, good, capsys, tmp_path):
    _, text = good
    bad = write(tmp_path, "broken.bvh", _bvh_cases(text["bvh"])[case])
    result = run(capsys, "simulate", "--bvh", bad, "--keypoints", "Hips", "--out", tmp_path / "o.json")
    assert_one_line_error(*result, names=bad)


# ----------------------------------------------------------------------------- observation JSON (import)
def _obs_cases(obs):
    doc = json.loads(obs)

    def edited(fn):
        d = json.loads(obs)
        fn(d)
        return json.dumps(d)

    return {
        "truncated": obs[: len(obs) // 2],
        "not JSON": "hello",
        "not UTF-8": b"\xff\xfe{}",
        "top-level list": "[1, 2, 3]",
        "wrong format": edited(lambda d: d.__setitem__("format", "sgprob-observations/9")),
        "missing camera": edited(lambda d: d.pop("camera")),
        "singular K": edited(lambda d: d["camera"].__setitem__("K", [[0, 0, 0], [0, 0, 0], [0, 0, 1]])),
        "short rvec": edited(lambda d: d["camera"].__setitem__("rvec", [0, 0])),
        "ragged frames": edited(lambda d: d["frames"][1].pop()),
        "non-numeric pixel": edited(lambda d: d["frames"][0][0].__setitem__(0, "x")),
        "NaN literal": obs.replace(str(doc["frames"][0][0][0]), "NaN", 1),
        "bad image size": edited(lambda d: d.__setitem__("image_size", [640])),
        "negative fps": edited(lambda d: d.__setitem__("fps", -30)),
    }


OBS_CASE_NAMES = ["truncated", "not JSON", "not UTF-8", "top-level list", "wrong format", "missing camera",
                  "singular K", "short rvec", "ragged frames", "non-numeric pixel", "NaN literal",
                  "bad image size", "negative fps"]


@pytest.mark.parametrize("case", OBS_CASE_NAMES)
def test_import_with_broken_observation_file(case, good, capsys, tmp_path):
    files, text = good
    bad = write(tmp_path, "broken.json", _obs_cases(text["obs"])[case])
    result = run(capsys, "import", "--format", "coco", "--input", files["coco"], "--camera-from", bad,
                 "--out", tmp_path / "o.json")
    assert_one_line_error(*result, names=bad)


COCO_CASES = {
    "truncated": lambda coco: coco[: len(coco) // 2],
    "wrong keypoint count": lambda coco: json.dumps([dict(d, keypoints=d["keypoints"][:-3]) for d in json.loads(coco)]),
    "missing keypoints": lambda coco: json.dumps([{k: v for k, v in d.items() if k != "keypoints"}
                                                 for d in json.loads(coco)]),
    "non-numeric keypoint": lambda coco: json.dumps([dict(d, keypoints=["x"] + d["keypoints"][1:])
                                                    for d in json.loads(coco)]),
    "not a list": lambda coco: '"detections"',
}


@pytest.mark.parametrize("case", sorted(COCO_CASES))
def test_import_with_broken_coco_file(case, good, capsys, tmp_path):
    files, text = good
    bad = write(tmp_path, "broken_coco.json", COCO_CASES[case](text["coco"]))
    result = run(capsys, "import", "--format", "coco", "--input", bad, "--camera-from", files["obs"],
                 "--out", tmp_path / "o.json")
    assert_one_line_error(*result, names=bad)


def test_import_openpose_not_a_directory(good, capsys, tmp_path):
    files, _ = good
    result = run(capsys, "import", "--format", "openpose", "--input", files["coco"], "--camera-from", files["obs"],
                 "--out", tmp_path / "o.json")
    assert_one_line_error(*result, names=files["coco"])


# ----------------------------------------------------------------------------- observation JSON (track)
@pytest.fixture(scope="module")
def model(good, tmp_path_factory):
    """A small prior trained by ``sgprob train`` (skipped while train/track are not implemented)."""
    import importlib.util

    if importlib.util.find_spec("sgprob.training") is None or importlib.util.find_spec("sgprob.tracking") is None:
        pytest.skip("sgprob train/track not implemented yet (no sgprob.training / sgprob.tracking)")
    files, _ = good
    path = tmp_path_factory.mktemp("model") / "model.npz"
    assert main(["train", "--kind", "pca", "--asf", str(files["asf"]), "--amc", str(files["amc"]),
                 "--out", str(path), "--quiet"]) == 0
    return path


@pytest.mark.parametrize("case", [*OBS_CASE_NAMES, "keypoint not in the model"])
def test_track_with_broken_observation_file(case, good, model, capsys, tmp_path):
    _files, text = good
    if case == "keypoint not in the model":
        doc = json.loads(text["obs"])
        doc["keypoints"][0] = "LeftLeg"  # a BVH joint name; the model has the ASF skeleton
        content = json.dumps(doc)
    else:
        content = _obs_cases(text["obs"])[case]
    bad = write(tmp_path, "broken.json", content)
    result = run(capsys, "track", "--model", model, "--observations", bad, "--out", tmp_path / "r.npz", "--quiet")
    assert_one_line_error(*result, names=bad)
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.parametrize("config, named", [
    ("{not json", "not valid JSON"),
    ('["damping_G"]', "JSON object"),
    ('{"dampng_G": 0.5}', "dampng_G"),
    ('{"damping_G": [0.5, 1.0, 1.0]}', "damping_G"),
    ('{"history": "kalman"}', "history"),
])
def test_track_with_a_bad_config(config, named, good, model, capsys, tmp_path):
    files, _ = good
    code, out, err = run(capsys, "track", "--model", model, "--observations", files["obs"], "--config", config,
                         "--out", tmp_path / "r.npz", "--quiet")
    assert_one_line_error(code, out, err)
    assert named in err
    assert not (tmp_path / "r.npz").exists()


def test_track_without_init_and_too_few_keypoints_to_place_the_root(good, model, capsys, tmp_path):
    _files, text = good
    doc = json.loads(text["obs"])
    del doc["init"]                                    # 2 keypoints: PnP needs 4
    bad = write(tmp_path, "no_init.json", json.dumps(doc))
    code, out, err = run(capsys, "track", "--model", model, "--observations", bad, "--out", tmp_path / "r.npz",
                         "--quiet")
    assert_one_line_error(code, out, err)
    assert "init" in err and "4 visible keypoints" in err


def test_track_config_reaches_the_backend(good, model, capsys, tmp_path):
    from sgprob.inference.map import MapConfig
    from sgprob.inference.pose_mcmc import McmcConfig
    from sgprob.tracking import backend_config

    files, _ = good
    assert run(capsys, "track", "--model", model, "--observations", files["obs"], "--config",
               '{"damping_G": [0.5, 1.0]}', "--out", tmp_path / "r.npz", "--quiet")[0] == 0
    assert backend_config("map", '{"damping_G": [0.5, 1.0]}') == MapConfig(damping_G=(0.5, 1.0))
    nested = backend_config("mcmc", {"min_ess": 200, "map_config": {"sigma_px": 2.0}}, lag=2)
    assert nested == McmcConfig(min_ess=200, lag=2, map_config=MapConfig(sigma_px=2.0))


# ----------------------------------------------------------------------------- result / truth NPZ (evaluate)
def _npz_bytes(tmp_path, **arrays):
    path = tmp_path / "tmp_member.npz"
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path.read_bytes()


def _npz_cases(tmp_path, truth_path):
    with np.load(truth_path, allow_pickle=False) as z:
        base = {k: z[k] for k in z.files}
    raw = truth_path.read_bytes()

    def edited(**changes):
        arrays = {k: v for k, v in {**base, **changes}.items() if v is not None}
        return _npz_bytes(tmp_path, **arrays)

    npy = tmp_path / "plain.npy"
    np.save(npy, base["joints3d"])
    return {
        "text renamed npz": "joints3d = 1, 2, 3\n",
        "empty": b"",
        "truncated": raw[: len(raw) // 2],
        "npy renamed npz": npy.read_bytes(),
        "missing joints3d": edited(joints3d=None),
        "wrong format": edited(format=np.str_("sgprob-model/1")),
        "joints3d 2-D coordinates": edited(joints3d=base["joints3d"][..., :2]),
        "joints3d strings": edited(joints3d=np.full(base["joints3d"].shape, "x")),
        "root wrong frames": edited(root=base["root"][:-1]),
        "object array": _pickled_npz(tmp_path, base),
    }


def _pickled_npz(tmp_path, base):
    path = tmp_path / "pickled.npz"
    arrays = dict(base, joint_names=np.array(list(base["joint_names"]), dtype=object))
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path.read_bytes()


NPZ_CASE_NAMES = ["text renamed npz", "empty", "truncated", "npy renamed npz", "missing joints3d", "wrong format", "joints3d 2-D coordinates", "joints3d strings",
                  "root wrong frames", "object array"]


@pytest.mark.parametrize("role", ["result", "truth"])
@pytest.mark.parametrize("case", NPZ_CASE_NAMES)
def test_evaluate_with_broken_npz(case, role, good, capsys, tmp_path):
    files, _ = good
    bad = write(tmp_path, f"broken_{role}.npz", _npz_cases(tmp_path, files["truth"])[case])
    other = "truth" if role == "result" else "result"
    result = run(capsys, "evaluate", f"--{role}", bad, f"--{other}", files["truth"])
    assert_one_line_error(*result, names=bad)


def test_evaluate_files_of_another_program(good, capsys, tmp_path):
    """A truth of only ``joint_names`` and ``joints3d``, and a result of the spec's keys without sgprob's
    ``format``, score as the files sgprob writes do."""
    files, _ = good
    with np.load(files["truth"], allow_pickle=False) as z:
        base = {k: z[k] for k in z.files}
    truth = write(tmp_path, "their_truth.npz", _npz_bytes(tmp_path, joint_names=base["joint_names"],
                                                          joints3d=base["joints3d"]))
    shifted = {k: v for k, v in base.items() if k != "format"}
    shifted["joints3d"] = base["joints3d"] + np.array([0.01, 0.0, 0.0])
    result = write(tmp_path, "their_result.npz", _npz_bytes(tmp_path, **shifted))
    code, out, err = run(capsys, "evaluate", "--truth", truth, "--result", result)
    assert code == 0, err
    assert json.loads(out)["mpjpe_mm"] == pytest.approx(10.0)


def test_evaluate_result_of_another_skeleton(good, capsys):
    files, _ = good
    result = run(capsys, "evaluate", "--truth", files["truth"], "--result", files["bvh_truth"])
    assert_one_line_error(*result)


# ----------------------------------------------------------------------------- missing files
def _missing_cases(files, missing):
    return {
        "asf": ["simulate", "--asf", missing, "--amc", files["amc"], "--keypoints", "head", "--out", "{out}"],
        "amc": ["simulate", "--asf", files["asf"], "--amc", missing, "--keypoints", "head", "--out", "{out}"],
        "bvh": ["simulate", "--bvh", missing, "--keypoints", "Hips", "--out", "{out}"],
        "camera-from": ["import", "--format", "coco", "--input", files["coco"], "--camera-from", missing,
                        "--out", "{out}"],
        "coco input": ["import", "--format", "coco", "--input", missing, "--camera-from", files["obs"],
                       "--out", "{out}"],
        "openpose input": ["import", "--format", "openpose", "--input", missing, "--camera-from", files["obs"],
                           "--out", "{out}"],
        "truth": ["evaluate", "--truth", missing, "--result", files["truth"]],
        "result": ["evaluate", "--truth", files["truth"], "--result", missing],
    }


MISSING_CASE_NAMES = ["asf", "amc", "bvh", "camera-from", "coco input", "openpose input", "truth", "result"]


@pytest.mark.parametrize("case", MISSING_CASE_NAMES)
def test_missing_file(case, good, capsys, tmp_path):
    files, _ = good
    missing = tmp_path / "does_not_exist" / "nothing.dat"
    argv = [str(tmp_path / "o.json") if a == "{out}" else a for a in _missing_cases(files, missing)[case]]
    assert_one_line_error(*run(capsys, *argv), names=missing)


def test_directory_instead_of_file(good, capsys, tmp_path):
    result = run(capsys, "simulate", "--bvh", tmp_path, "--keypoints", "Hips", "--out", tmp_path / "o.json")
    assert_one_line_error(*result, names=tmp_path)


def test_unwritable_output(good, capsys, tmp_path):
    files, _ = good
    out = tmp_path / "no_such_dir" / "o.json"
    result = run(capsys, "simulate", "--bvh", files["bvh"], "--keypoints", "Hips", "--out", out)
    assert_one_line_error(*result, names=out)


def test_trial_not_found(capsys, tmp_path, monkeypatch):
    """A trial that is neither in SGPROB_DATA_DIR nor in the cache, with downloads off."""
    monkeypatch.setenv("SGPROB_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("SGPROB_CACHE_DIR", str(tmp_path / "cache"))
    result = run(capsys, "simulate", "--trial", "35_01", "--keypoints", "head", "--out", tmp_path / "o.json")
    assert_one_line_error(*result, names="35/35.asf")


# ----------------------------------------------------------------------------- bad arguments
def _argument_cases(files):
    amc = ["--asf", files["asf"], "--amc", files["amc"]]
    return {
        "frames without colon": [*amc, "--frames", "10", "--keypoints", "head"],
        "frames not integers": [*amc, "--frames", "a:b", "--keypoints", "head"],
        "frames select nothing": [*amc, "--frames", "10:5", "--keypoints", "head"],
        "frames beyond the motion": [*amc, "--frames", "500:600", "--keypoints", "head"],
        "frames partly beyond the motion": [*amc, "--frames", "0:100000", "--keypoints", "head"],
        "bvh and asf": ["--bvh", files["bvh"], *amc, "--keypoints", "head"],
        "bvh and trial": ["--bvh", files["bvh"], "--trial", "35_01", "--keypoints", "head"],
        "no source": ["--keypoints", "head"],
        "asf without amc": ["--asf", files["asf"], "--keypoints", "head"],
        "unknown keypoint": [*amc, "--keypoints", "head,lknee"],
        "unknown bvh keypoint": ["--bvh", files["bvh"], "--keypoints", "Hips,LeftKnee"],
        "no keypoints": [*amc, "--keypoints", ","],
        "duplicate keypoint": [*amc, "--keypoints", "head,head"],
        "negative noise": [*amc, "--keypoints", "head", "--noise", "-1"],
        "nan noise": [*amc, "--keypoints", "head", "--noise", "nan"],
        "dropout above 1": [*amc, "--keypoints", "head", "--dropout", "1.5"],
        "zero step": [*amc, "--keypoints", "head", "--step", "0"],
        "zero scale": [*amc, "--keypoints", "head", "--scale", "0"],
        "skeleton as trial": ["--trial", "35", "--keypoints", "head"],
        "malformed trial": ["--trial", "walk-one", "--keypoints", "head"],
        "sequence on an AMC trial": ["--trial", "35_01:35_02", "--keypoints", "head"],
        "unknown GPmat sequence": ["--trial", "35walkjog:35_99", "--keypoints", "head"],
    }


ARGUMENT_CASE_NAMES = ["frames without colon", "frames not integers", "frames select nothing",
                       "frames beyond the motion", "frames partly beyond the motion", "bvh and asf", "bvh and trial", "no source", "asf without amc",
                       "unknown keypoint", "unknown bvh keypoint", "no keypoints", "duplicate keypoint",
                       "negative noise", "nan noise", "dropout above 1", "zero step", "zero scale",
                       "skeleton as trial", "malformed trial", "sequence on an AMC trial", "unknown GPmat sequence"]


@pytest.mark.parametrize("case", ARGUMENT_CASE_NAMES)
def test_bad_simulate_arguments(case, good, capsys, tmp_path, cmu_dir, monkeypatch):
    monkeypatch.setenv("SGPROB_DATA_DIR", str(cmu_dir))
    files, _ = good
    out = tmp_path / "o.json"
    result = run(capsys, "simulate", *_argument_cases(files)[case], "--out", out)
    assert_one_line_error(*result)
    assert not out.exists()


@pytest.mark.parametrize("argv", [
    ["simulate", "--keypoints", "head"],  # --out missing
    ["simulate", "--camera", "top", "--keypoints", "head", "--out", "o.json"],
    ["simulate", "--noise", "loud", "--keypoints", "head", "--out", "o.json"],
    ["frobnicate"],
    [],
])
def test_argparse_errors_exit_2_without_traceback(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    _, err = capsys.readouterr()
    assert info.value.code == 2
    assert "Traceback" not in err and "error:" in err


# ----------------------------------------------------------------------------- through the real entry point
@pytest.mark.parametrize("kind", ["amc", "npz"])
def test_subprocess_broken_file(kind, good, tmp_path):
    files, text = good
    if kind == "amc":
        bad = write(tmp_path, "broken.amc", _amc_cases(text["amc"])["too few values"])
        argv = ["simulate", "--asf", files["asf"], "--amc", bad, "--keypoints", "head", "--out", tmp_path / "o.json"]
    else:
        bad = write(tmp_path, "broken.npz", "this is text, not an archive\n")
        argv = ["evaluate", "--truth", files["truth"], "--result", bad]
    env = dict(os.environ, PYTHONPATH=str(REPO), SGPROB_OFFLINE="1")
    done = subprocess.run([sys.executable, "-m", "sgprob.cli", *map(str, argv)],
                          capture_output=True, text=True, env=env, timeout=120, check=False)
    assert_one_line_error(done.returncode, done.stdout, done.stderr, names=bad)
    assert done.stdout == ""
