"""End-to-end tests of ``sgprob simulate``: the files it writes, checked without sgprob's own code.

The ground truth is compared with the independent forward kinematics of ``test_mocap_readers``
(own parsers, scipy rotations, frame by frame), the observation file is read as plain JSON and its
pixels are compared with ``cv2.projectPoints`` of those truth joints through the file's own camera.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from test_mocap_readers import (
    ref_fk_asf,
    ref_fk_bvh,
    ref_read_amc,
    ref_read_asf,
    ref_read_bvh,
)

from sgprob.cli import main
from sgprob.resources_path import resource_path

REPO = Path(__file__).resolve().parents[1]
MM = 1e-3
# Keypoints in a deliberately scrambled order, so that a reordering in the writer shows up.
ASF_KEYPOINTS = ["head", "lfemur", "rtibia", "lwrist", "root", "rfemur", "ltibia", "rwrist"]
BVH_KEYPOINTS = ["Head_end", "LeftLeg", "RightFoot", "LeftHand", "Hips", "RightLeg", "LeftFoot", "RightHand"]


# ----------------------------------------------------------------------------- helpers
def run(capsys, *argv):
    """In-process ``sgprob ARGV`` -> (exit code, stdout, stderr)."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def run_subprocess(*argv, env_extra=None):
    env = dict(os.environ, PYTHONPATH=str(REPO), **(env_extra or {}))
    return subprocess.run(
        [sys.executable, "-m", "sgprob.cli", *map(str, argv)],
        capture_output=True, text=True, env=env, timeout=120, check=False,
    )


def read_json_observations(path):
    """The observation file as plain arrays: (doc, uv (T,K,2) NaN where missing, conf (T,K))."""
    doc = json.loads(Path(path).read_text())
    frames = doc["frames"]
    uv = np.array([[[np.nan if e[0] is None else e[0], np.nan if e[1] is None else e[1]] for e in f] for f in frames])
    conf = np.array([[e[2] for e in f] for f in frames], dtype=float)
    return doc, uv, conf


def cv2_project(doc, points):
    """(N, 3) world points -> (N, 2) pixels with the file's camera, by OpenCV."""
    cam = doc["camera"]
    uv, _ = cv2.projectPoints(
        np.asarray(points, np.float64).reshape(-1, 1, 3),
        np.array(cam["rvec"], np.float64), np.array(cam["tvec"], np.float64),
        np.array(cam["K"], np.float64), np.array(cam["dist"], np.float64),
    )
    return uv.reshape(-1, 2)


def load_truth(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# ----------------------------------------------------------------------------- the four motions
def _gpmat_frames(cmu_dir, asf, column):
    """Rows of cmu35WalkJog.mat for one sequence as AMC-like frames {bone: values in degrees}.

    Columns: root (6), then each bone's dofs in the ASF *bonedata* order (data README)."""
    mat = scipy.io.loadmat(cmu_dir / "35" / "cmu35WalkJog.mat")
    rows = mat["Y"][mat["lbls"][:, column] == 1]
    frames = []
    for row in rows:
        frame, k = {"root": row[:6]}, 6
        for name, bone in asf["bones"].items():
            if bone["dof"]:
                frame[name] = row[k : k + len(bone["dof"])]
                k += len(bone["dof"])
        assert k == rows.shape[1]
        frames.append(frame)
    return frames


class Case:
    """A motion source: CLI arguments, keypoints, and the reference FK of file frame ``t``."""

    def __init__(self, name, args, keypoints, n_file_frames, fk, start=0, stop=None, step=4):
        self.name, self.args, self.keypoints = name, list(args), keypoints
        self.fk, self.step = fk, step
        self.frame_index = np.arange(n_file_frames)[start:stop:step]
        self.frames_arg = [] if (start, stop) == (0, None) else ["--frames", f"{start}:{'' if stop is None else stop}"]

    def cli_args(self):
        return [*self.args, *self.frames_arg, "--step", str(self.step)]


@pytest.fixture(scope="module")
def cases(cmu_dir):
    asf = ref_read_asf(cmu_dir / "35" / "35.asf")
    amc = ref_read_amc(cmu_dir / "35" / "35_01.amc")
    walk2 = _gpmat_frames(cmu_dir, asf, column=1)  # column 1 = trial 35_02
    golf_joints, golf_frames, _ = ref_read_bvh(cmu_dir / "golf" / "cmuGolf.bvh")
    synth = resource_path("synthetic_golf.bvh")
    synth_joints, synth_frames, _ = ref_read_bvh(synth)
    return {
        "asf_amc": Case(
            "asf_amc", ["--asf", cmu_dir / "35" / "35.asf", "--amc", cmu_dir / "35" / "35_01.amc"],
            ASF_KEYPOINTS, len(amc), lambda t: ref_fk_asf(asf, amc[t]),
        ),
        "gpmat": Case(
            "gpmat", ["--trial", "35walkjog:35_02"], ASF_KEYPOINTS, len(walk2),
            lambda t: ref_fk_asf(asf, walk2[t]), step=1,
        ),
        "golf_bvh": Case(
            "golf_bvh", ["--bvh", cmu_dir / "golf" / "cmuGolf.bvh"], BVH_KEYPOINTS, len(golf_frames),
            lambda t: ref_fk_bvh(golf_joints, golf_frames[t]), start=80, stop=400,
        ),
        "synthetic_golf": Case(
            "synthetic_golf", ["--bvh", synth], BVH_KEYPOINTS, len(synth_frames),
            lambda t: ref_fk_bvh(synth_joints, synth_frames[t]),
        ),
    }


@pytest.fixture(autouse=True)
def _data_env(monkeypatch, cmu_dir):
    # --trial looks in SGPROB_DATA_DIR; never download from a test.
    monkeypatch.setenv("SGPROB_OFFLINE", "1")
    monkeypatch.setenv("SGPROB_DATA_DIR", str(cmu_dir))


CASE_NAMES = ["asf_amc", "gpmat", "golf_bvh", "synthetic_golf"]


def simulate(capsys, tmp_path, case, *extra, tag="run"):
    obs, truth = tmp_path / f"{tag}.json", tmp_path / f"{tag}.npz"
    code, out, err = run(
        capsys, "simulate", *case.cli_args(), "--keypoints", ",".join(case.keypoints),
        "--out", obs, "--truth", truth, *extra,
    )
    assert code == 0, err
    assert err == ""
    assert len(out.splitlines()) == 1 and str(obs) in out
    return obs, truth


# ----------------------------------------------------------------------------- checks
@pytest.mark.parametrize("name", CASE_NAMES)
def test_simulate_truth_and_pixels_match_independent_reference(name, cases, capsys, tmp_path):
    case = cases[name]
    obs_path, truth_path = simulate(capsys, tmp_path, case, "--noise", "0")
    truth = load_truth(truth_path)
    names = truth["joint_names"].tolist()
    P = truth["joints3d"]
    assert P.shape == (len(case.frame_index), len(names), 3)
    np.testing.assert_array_equal(truth["frame_index"], case.frame_index)

    for t, file_frame in enumerate(case.frame_index):
        ref = case.fk(int(file_frame))
        assert set(ref) == set(names)
        ref_P = np.array([ref[n] for n in names])
        err_m = np.abs(P[t] - ref_P).max()
        assert err_m < 1 * MM, f"frame {file_frame}: truth differs from reference FK by {err_m * 1e3:.3f} mm"
    # The root (first joint in both formats) carries the position part of the truth's 'root'.
    assert names[0] in ("root", "Hips")
    np.testing.assert_allclose(truth["root"][:, :3], P[:, 0], atol=1e-9, rtol=0)

    doc, uv, conf = read_json_observations(obs_path)
    assert doc["format"] == "sgprob-observations/1"
    assert doc["fps"] == 30.0
    assert doc["image_size"] == [640, 480]
    assert doc["keypoints"] == case.keypoints
    assert uv.shape == (len(case.frame_index), len(case.keypoints), 2)
    assert np.all(conf == 1.0) and not np.isnan(uv).any()
    kp = [names.index(k) for k in case.keypoints]
    expected = cv2_project(doc, P[:, kp].reshape(-1, 3)).reshape(uv.shape)
    np.testing.assert_allclose(uv, expected, atol=1e-6, rtol=0)


def test_gpmat_default_step_gives_30fps(cases, capsys, tmp_path):
    """The GPmat sequences are already 30 fps; the default --step must not subsample them to 7.5 fps."""
    case = cases["gpmat"]
    obs = tmp_path / "o.json"
    code, _, err = run(capsys, "simulate", *case.args, "--keypoints", "head", "--out", obs)
    assert code == 0, err
    doc = json.loads(obs.read_text())
    assert doc["fps"] == 30.0
    assert len(doc["frames"]) == 102


def test_frames_are_120fps_indices_on_a_30fps_file(cases, capsys, tmp_path):
    """``--frames`` counts frames at 120 fps (the spec): on GPmat's 30 fps trial, 0:140 is the file's frames
    0-34, the same 1.17 s as frames 0-139 of a 120 fps AMC file."""
    case = cases["gpmat"]
    model = tmp_path / "m.npz"
    code, _, err = run(capsys, "train", *case.args, "--frames", "0:140", "--poses", "20", "--out", model)
    assert code == 0, err
    from sgprob.models import load_model

    frames = load_model(model).meta["frames"]
    assert frames.min() == 0 and frames.max() == 34 and len(frames) == 20
    obs = tmp_path / "o.json"
    code, _, err = run(capsys, "simulate", *case.args, "--frames", "8:40", "--keypoints", "head", "--out", obs)
    assert code == 0, err
    assert len(json.loads(obs.read_text())["frames"]) == 8          # file frames 2-9


# The paper's keypoints (§5), spelled out here independently of sgprob.observations.PAPER_KEYPOINTS.
@pytest.mark.parametrize(("name", "preset", "names"), [
    ("gpmat", "walk", ["ltibia", "rtibia", "lfemur", "rfemur", "thorax", "head", "lclavicle", "lhumerus", "lwrist"]),
    ("golf_bvh", "golf", ["LeftLeg", "RightLeg", "LeftFoot", "RightFoot", "Head_end", "LeftHand", "RightHand"]),
])
def test_keypoint_preset_is_the_papers_set(name, preset, names, cases, capsys, tmp_path):
    case = cases[name]
    by_preset, by_names = tmp_path / "preset.json", tmp_path / "names.json"
    for keypoints, out in ((preset, by_preset), (",".join(names), by_names)):
        code, _, err = run(capsys, "simulate", *case.cli_args(), "--keypoints", keypoints, "--out", out)
        assert code == 0, err
    doc = json.loads(by_preset.read_text())
    assert doc["keypoints"] == names
    assert doc == json.loads(by_names.read_text())


@pytest.mark.parametrize("camera", ["face", "side"])
@pytest.mark.parametrize("name", CASE_NAMES)
def test_every_joint_stays_inside_the_image(name, camera, cases, capsys, tmp_path):
    obs_path, truth_path = simulate(capsys, tmp_path, cases[name], "--noise", "0", "--camera", camera)
    doc = json.loads(obs_path.read_text())
    P = load_truth(truth_path)["joints3d"]
    cam = doc["camera"]
    depth = (cv2.Rodrigues(np.array(cam["rvec"], float))[0] @ P.reshape(-1, 3).T).T[:, 2] + cam["tvec"][2]
    assert depth.min() > 0.1, "a joint is behind (or at) the camera"
    uv = cv2_project(doc, P.reshape(-1, 3))
    w, h = doc["image_size"]
    assert (w, h) == (640, 480)
    assert uv[:, 0].min() >= 0 and uv[:, 0].max() <= w, (uv[:, 0].min(), uv[:, 0].max())
    assert uv[:, 1].min() >= 0 and uv[:, 1].max() <= h, (uv[:, 1].min(), uv[:, 1].max())


def test_face_and_side_cameras_differ(cases, capsys, tmp_path):
    case = cases["asf_amc"]
    face, _ = simulate(capsys, tmp_path, case, "--camera", "face", tag="face")
    side, _ = simulate(capsys, tmp_path, case, "--camera", "side", tag="side")
    rf = cv2.Rodrigues(np.array(json.loads(face.read_text())["camera"]["rvec"]))[0]
    rs = cv2.Rodrigues(np.array(json.loads(side.read_text())["camera"]["rvec"]))[0]
    # Viewing directions (third rows of R) of 'face' and 'side' are about 90 degrees apart.
    angle = np.degrees(np.arccos(np.clip(rf[2] @ rs[2], -1, 1)))
    assert 60 < angle < 120


def test_noise_is_gaussian_with_the_requested_sigma(cases, capsys, tmp_path):
    case = cases["asf_amc"]
    obs_path, truth_path = simulate(capsys, tmp_path, case, "--noise", "3", "--seed", "4")
    doc, uv, _ = read_json_observations(obs_path)
    truth = load_truth(truth_path)
    kp = [truth["joint_names"].tolist().index(k) for k in case.keypoints]
    clean = cv2_project(doc, truth["joints3d"][:, kp].reshape(-1, 3)).reshape(uv.shape)
    resid = (uv - clean).ravel()
    n = resid.size  # 90 frames x 8 keypoints x 2 = 1440
    assert abs(resid.mean()) < 4 * 3 / np.sqrt(n)
    assert 3 * (1 - 4 / np.sqrt(2 * n)) < resid.std() < 3 * (1 + 4 / np.sqrt(2 * n))


def test_dropout_fraction(cases, capsys, tmp_path):
    case = cases["asf_amc"]
    obs_path, _ = simulate(capsys, tmp_path, case, "--dropout", "0.3", "--seed", "2")
    raw = json.loads(obs_path.read_text())["frames"]
    entries = [e for f in raw for e in f]
    missing = [e for e in entries if e[2] == 0]
    assert all(e[0] is None and e[1] is None for e in missing)
    assert all(e[2] == 1 and e[0] is not None and e[1] is not None for e in entries if e[2] != 0)
    n, p = len(entries), 0.3
    frac = len(missing) / n
    assert abs(frac - p) < 4 * np.sqrt(p * (1 - p) / n), frac
    # No dropout requested -> nothing missing.
    obs0, _ = simulate(capsys, tmp_path, case, "--dropout", "0", tag="none")
    assert all(e[2] == 1 for f in json.loads(obs0.read_text())["frames"] for e in f)


def test_same_seed_same_files_other_seed_other_noise(cases, capsys, tmp_path):
    case = cases["golf_bvh"]
    a, ta = simulate(capsys, tmp_path, case, "--seed", "7", "--dropout", "0.1", tag="a")
    b, tb = simulate(capsys, tmp_path, case, "--seed", "7", "--dropout", "0.1", tag="b")
    c, tc = simulate(capsys, tmp_path, case, "--seed", "8", "--dropout", "0.1", tag="c")
    assert a.read_bytes() == b.read_bytes()
    truth_a, truth_b, truth_c = load_truth(ta), load_truth(tb), load_truth(tc)
    assert truth_a.keys() == truth_b.keys()
    for key in truth_a:
        np.testing.assert_array_equal(truth_a[key], truth_b[key])
        np.testing.assert_array_equal(truth_a[key], truth_c[key])  # the truth does not depend on the seed
    doc_a, uv_a, conf_a = read_json_observations(a)
    doc_c, uv_c, conf_c = read_json_observations(c)
    assert doc_a["camera"] == doc_c["camera"]
    both = ~np.isnan(uv_a).any(-1) & ~np.isnan(uv_c).any(-1)
    assert both.mean() > 0.7
    assert np.all(uv_a[both] != uv_c[both])  # every coordinate's noise differs
    assert not np.array_equal(conf_a, conf_c)  # and so does the dropout pattern


def test_subprocess_simulate_and_error(cases, tmp_path):
    """The real entry point: success prints one line and nothing on stderr; an error, one line, no traceback."""
    case = cases["asf_amc"]
    obs = tmp_path / "o.json"
    done = run_subprocess("simulate", *case.cli_args(), "--keypoints", "head,lfemur", "--out", obs,
                          "--truth", tmp_path / "t.npz", "--quiet")
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
    assert done.stdout.count("\n") == 1 and str(obs) in done.stdout
    assert json.loads(obs.read_text())["keypoints"] == ["head", "lfemur"]

    missing = tmp_path / "no_such.bvh"
    done = run_subprocess("simulate", "--bvh", missing, "--keypoints", "Hips", "--out", tmp_path / "x.json")
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert done.stderr.count("\n") == 1 and done.stderr.startswith("sgprob: error:")
    assert str(missing) in done.stderr
    assert not (tmp_path / "x.json").exists()


def test_evaluate_truth_against_itself(cases, capsys, tmp_path):
    """``sgprob evaluate`` on a truth file against itself: zero error, JSON on stdout."""
    _, truth = simulate(capsys, tmp_path, cases["synthetic_golf"])
    out_json = tmp_path / "m.json"
    code, out, err = run(capsys, "evaluate", "--truth", truth, "--result", truth, "--out", out_json)
    assert code == 0, err
    metrics = json.loads(out_json.read_text())
    assert metrics["mpjpe_mm"] == pytest.approx(0.0, abs=1e-9)
    assert metrics["root_relative_mpjpe_mm"] == pytest.approx(0.0, abs=1e-9)
    # Standard output is the JSON alone (as --out writes it); the one-line summary goes to standard error.
    assert json.loads(out) == metrics
    assert err.splitlines()[-1].startswith("MPJPE 0.0 mm")
