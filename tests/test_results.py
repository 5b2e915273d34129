"""Tests of sgprob.results: the sgprob-result/1 NPZ file and evaluate()."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from sgprob.errors import FormatError, InputError
from sgprob.results import TrackingResult, evaluate, load_result

NAMES = ["root", "lfemur", "rfemur", "head"]


def make_result(T=5, quantiles=True, rng=0, **overrides) -> TrackingResult:
    rng = np.random.default_rng(rng)
    J = len(NAMES)
    joints = rng.normal(size=(T, J, 3))
    kwargs = {
        "joint_names": np.array(NAMES),
        "joints3d": joints,
        "root": rng.normal(size=(T, 6)),
        "backend": "mcmc",
        "prior": "sgplvm",
        "latent": rng.normal(size=(T, 2)),
        "pose": rng.normal(size=(T, 7)),
        "log_posterior": rng.normal(size=T),
        "runtime_s": rng.random(T),
        "extras": {"ess": rng.random(T), "acceptance": rng.random(T), "samples3d": rng.normal(size=(T, 3, J, 3))},
    }
    if quantiles:
        kwargs["joints3d_q05"] = joints - 0.1
        kwargs["joints3d_q95"] = joints + 0.1
    kwargs.update(overrides)
    return TrackingResult(**kwargs)


def test_save_load_round_trip(tmp_path):
    res = make_result()
    path = res.save(tmp_path / "result.out")  # the exact name is kept, no '.npz' appended
    assert path == tmp_path / "result.out" and path.exists()
    back = load_result(path)
    for name in ("joints3d", "root", "joints3d_q05", "joints3d_q95", "latent", "pose", "log_posterior", "runtime_s"):
        np.testing.assert_array_equal(getattr(back, name), getattr(res, name))
    assert list(back.joint_names) == NAMES
    assert back.backend == "mcmc" and back.prior == "sgplvm"
    assert set(back.extras) == {"ess", "acceptance", "samples3d"}
    np.testing.assert_array_equal(back.extras["samples3d"], res.extras["samples3d"])
    # Plain arrays only: loadable without pickle, with the format key.
    with np.load(path, allow_pickle=False) as raw:
        assert str(raw["format"]) == "sgprob-result/1"
        assert raw["joint_names"].dtype.kind == "U"


def test_optional_keys_may_be_absent(tmp_path):
    res = TrackingResult(joint_names=np.array(NAMES), joints3d=np.zeros((3, 4, 3)), root=np.zeros((3, 6)),
                         backend="map", prior="none")
    back = load_result(res.save(tmp_path / "r.npz"))
    assert back.latent is None and back.joints3d_q05 is None and back.extras == {}
    # The file still has the spec's latent key, with no columns (a track without a prior has no latent).
    with np.load(tmp_path / "r.npz", allow_pickle=False) as raw:
        assert raw["latent"].shape == (3, 0)


def _save_raw(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _good_arrays():
    res = make_result(quantiles=True)
    arrays = {
        "format": np.str_("sgprob-result/1"),
        "joint_names": res.joint_names,
        "joints3d": res.joints3d,
        "joints3d_q05": res.joints3d_q05,
        "joints3d_q95": res.joints3d_q95,
        "root": res.root,
        "backend": np.str_("map"),
        "prior": np.str_("sgplvm"),
        "latent": res.latent,
    }
    return arrays


@pytest.mark.parametrize(
    "change, field",
    [
        ({"format": np.str_("sgprob-result/2")}, "format"),
        ({"format": np.array(["sgprob-result/1"])}, "format"),
        ({"joints3d": None}, "joints3d"),
        ({"root": None}, "root"),
        ({"backend": None}, "backend"),
        ({"joints3d": np.zeros((5, 4, 2))}, "joints3d"),
        ({"joints3d": np.zeros((5, 3, 3))}, "joints3d"),
        ({"root": np.zeros((6, 6))}, "root"),
        ({"root": np.zeros((5, 7))}, "root"),
        ({"latent": np.zeros(5)}, "latent"),
        ({"joints3d_q95": None}, "joints3d_q95"),
        ({"joint_names": np.arange(4)}, "joint_names"),
        ({"backend": np.array([1.0])}, "backend"),
        ({"joints3d": np.full((5, 4, 3), "x")}, "joints3d"),
    ],
)
def test_load_rejects_with_field(tmp_path, change, field):
    arrays = _good_arrays()
    for key, value in change.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    path = _save_raw(tmp_path / "bad.npz", **arrays)
    with pytest.raises(FormatError) as info:
        load_result(path)
    assert info.value.field == field, str(info.value)
    assert "bad.npz" in str(info.value)


def test_load_accepts_a_file_written_to_the_spec_table(tmp_path):
    """The spec's table has no ``format`` key: a file another program writes to it loads."""
    arrays = _good_arrays()
    del arrays["format"]
    back = load_result(_save_raw(tmp_path / "spec.npz", **arrays))
    np.testing.assert_array_equal(back.joints3d, arrays["joints3d"])
    assert back.backend == "map"


def test_load_truth_needs_only_joint_names_and_joints3d(tmp_path):
    arrays = _good_arrays()
    path = _save_raw(tmp_path / "truth.npz", joint_names=arrays["joint_names"], joints3d=arrays["joints3d"])
    with pytest.raises(FormatError) as info:
        load_result(path)                              # as a result it lacks backend, prior and root
    assert info.value.field == "backend"
    truth = load_result(path, truth=True)
    assert truth.backend == "truth" and truth.prior == "none" and np.isnan(truth.root).all()
    assert evaluate(truth, make_result(quantiles=True))["mpjpe_mm"] >= 0
    # What is there is still checked.
    bad = _save_raw(tmp_path / "bad_truth.npz", joint_names=arrays["joint_names"], joints3d=arrays["joints3d"][..., :2])
    with pytest.raises(FormatError) as info:
        load_result(bad, truth=True)
    assert info.value.field == "joints3d"
    with pytest.raises(FormatError) as info:
        load_result(_save_raw(tmp_path / "no_joints.npz", joint_names=arrays["joint_names"]), truth=True)
    assert info.value.field == "joints3d"


def test_load_rejects_damaged_and_foreign_files(tmp_path):
    good = make_result().save(tmp_path / "good.npz").read_bytes()
    cases = {
        "truncated.npz": good[: len(good) // 2],
        "text.npz": b"hello, this is not numpy",
        "empty.npz": b"",
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(FormatError):
            load_result(tmp_path / name)
    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(FormatError, match="single"):
        load_result(tmp_path / "single.npy")
    with pytest.raises(FormatError, match="no such file"):
        load_result(tmp_path / "absent.npz")
    # A pickled object array is refused (allow_pickle=False), reported as a format problem.
    arrays = _good_arrays()
    arrays["weird"] = np.array([{"a": 1}], dtype=object)
    with open(tmp_path / "pickle.npz", "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(FormatError):
        load_result(tmp_path / "pickle.npz")
    # A damaged central directory flag that claims encryption (zipfile raises RuntimeError).
    damaged = bytearray(good)
    entry = damaged.find(b"PK\x01\x02")
    damaged[entry + 8] |= 1
    (tmp_path / "encrypted.npz").write_bytes(bytes(damaged))
    with pytest.raises(FormatError, match="NPZ"):
        load_result(tmp_path / "encrypted.npz")
    # A zip archive that holds something else than .npy members.
    with zipfile.ZipFile(tmp_path / "other.npz", "w") as zf:
        zf.writestr("format.npy", b"not an array")
    with pytest.raises(FormatError):
        load_result(tmp_path / "other.npz")


def test_constructor_validation():
    with pytest.raises(InputError, match="joints3d"):
        make_result(joints3d=np.zeros((5, 4)))
    with pytest.raises(InputError, match="extras"):
        make_result(extras={"joints3d": np.zeros(3)})
    with pytest.raises(InputError, match="extras"):
        make_result(extras={"obj": np.array([None, 1], dtype=object)})
    with pytest.raises(InputError, match="quantiles"):
        make_result(quantiles=False, joints3d_q05=np.zeros((5, 4, 3)))


# ---------------------------------------------------------------------------------------- evaluate
def _truth(T=4, names=("root", "lfemur", "rfemur", "head", "lhand")):
    rng = np.random.default_rng(7)
    return TrackingResult(joint_names=np.array(names), joints3d=rng.normal(size=(T, len(names), 3)),
                          root=np.zeros((T, 6)), backend="truth", prior="none")


def test_evaluate_known_errors():
    truth = _truth()
    # The result has the joints in another order and one fewer; offset every estimate by 3 cm along x,
    # and the head of frame 2 by a further 40 cm along y.
    order = ["head", "rfemur", "root", "lfemur"]
    idx = [list(truth.joint_names).index(n) for n in order]
    est = truth.joints3d[:, idx] + np.array([0.03, 0.0, 0.0])
    est[2, 0, 1] += 0.4
    res = TrackingResult(joint_names=np.array(order), joints3d=est, root=np.zeros((4, 6)), backend="map", prior="sgplvm")
    m = evaluate(truth, res)
    head_err_2 = np.hypot(30.0, 400.0)
    assert m["mpjpe_mm"] == pytest.approx((15 * 30.0 + head_err_2) / 16)
    # Root-relative: the constant shift cancels; only the head of frame 2 is off by 400 mm.
    assert m["root_relative_mpjpe_mm"] == pytest.approx(400.0 / 16)
    assert m["per_joint_mpjpe_mm"]["rfemur"] == pytest.approx(30.0)
    assert m["per_joint_mpjpe_mm"]["head"] == pytest.approx((3 * 30.0 + head_err_2) / 4)
    assert m["worst_frame"] == 2
    assert m["worst_frame_mpjpe_mm"] == pytest.approx((3 * 30.0 + head_err_2) / 4)
    assert "coverage_90" not in m
    assert m["frames_evaluated"] == 4


def test_evaluate_coverage_and_width():
    truth = _truth(names=("root", "a", "b"))
    T = truth.n_frames
    est = truth.joints3d.copy()
    lo = est - 0.05
    hi = est + 0.05
    # Joint 'b': shift the interval so that none of its x coordinates is covered.
    lo[:, 2, 0] += 0.2
    hi[:, 2, 0] += 0.2
    res = TrackingResult(joint_names=truth.joint_names, joints3d=est, root=np.zeros((T, 6)), backend="pf",
                         prior="sgplvm", joints3d_q05=lo, joints3d_q95=hi)
    m = evaluate(truth, res)
    assert m["mpjpe_mm"] == pytest.approx(0.0)
    assert m["coverage_90"] == pytest.approx(1 - 1 / 9)
    assert m["per_joint_coverage_90"] == pytest.approx({"root": 1.0, "a": 1.0, "b": 2 / 3})
    assert m["mean_interval_width_mm"] == pytest.approx(100.0)


def test_evaluate_skips_missing_frames_and_checks_alignment():
    truth = _truth()
    est = truth.joints3d + 0.01
    est[1] = np.nan
    res = TrackingResult(joint_names=truth.joint_names, joints3d=est, root=np.zeros((4, 6)), backend="map", prior="none")
    m = evaluate(truth, res)
    assert m["frames_evaluated"] == 3
    assert m["mpjpe_mm"] == pytest.approx(np.sqrt(3) * 10.0)
    assert m["worst_frame"] != 1
    bad = TrackingResult(joint_names=np.array(["root", "nose"]), joints3d=np.zeros((4, 2, 3)), root=np.zeros((4, 6)),
                         backend="map", prior="none")
    with pytest.raises(InputError, match="nose"):
        evaluate(truth, bad)
    short = TrackingResult(joint_names=truth.joint_names, joints3d=truth.joints3d[:2], root=np.zeros((2, 6)),
                           backend="map", prior="none")
    with pytest.raises(InputError, match="frames"):
        evaluate(truth, short)
