"""Posterior diagnostics on synthetic result files, with and without samples."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg
import numpy as np
import pytest

from sgprob.diagnostics import _split_chains, diagnose, main
from sgprob.errors import InputError
from sgprob.results import TrackingResult

NAMES = np.array(["root", "lfemur", "ltibia", "head"])
T, S, J, Q = 5, 120, 4, 2


def ar1(rng, shape, rho):
    """AR(1) draws along axis 1 (a correlated 'chain')."""
    out = np.empty(shape)
    out[:, 0] = rng.standard_normal((shape[0],) + shape[2:])
    for s in range(1, shape[1]):
        out[:, s] = rho * out[:, s - 1] + np.sqrt(1 - rho**2) * rng.standard_normal((shape[0],) + shape[2:])
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("diag")
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(T, J, 3))
    s3d = truth[:, None] + 0.05 * rng.standard_normal((T, S, J, 3))
    lat = ar1(rng, (T, S, Q), 0.8)
    q05, q95 = np.quantile(s3d, 0.05, axis=1), np.quantile(s3d, 0.95, axis=1)
    full = TrackingResult(
        joint_names=NAMES, joints3d=s3d.mean(1), root=np.zeros((T, 6)), backend="mcmc", prior="sgplvm",
        joints3d_q05=q05, joints3d_q95=q95,
        extras={"samples_latent": lat, "samples3d": s3d, "ess": rng.uniform(50, 200, (T, Q)),
                    "ess_bulk": np.array([300.0, 250, 20, 400, 350]), "ess_tail": rng.uniform(50, 200, T),
                    "rhat": np.array([1.01, 1.02, 1.4, 1.0, 1.01]),
                    "acceptance": rng.uniform(0.2, 0.5, T), "autocorr_time": rng.uniform(5, 20, T), "chains": np.int64(3),
                    "reprojection_rms_px": np.array([3.5, 4.0, 12.0, np.nan, 4.4]), "sigma_px": np.float64(3.0)})
    full.save(d / "full.npz")
    # Truth that is inside [q05, q95] exactly for the first two joints and outside for the others.
    covered = np.where(np.arange(J)[None, :, None] < 2, 0.5 * (q05 + q95), q95 + 1.0)
    TrackingResult(joint_names=NAMES, joints3d=covered, root=np.zeros((T, 6)), backend="truth", prior="none").save(
        d / "truth.npz")
    TrackingResult(joint_names=NAMES, joints3d=truth, root=np.zeros((T, 6)), backend="map", prior="sgplvm").save(
        d / "map.npz")
    return d


def test_full_result_writes_every_figure(files, tmp_path):
    out = tmp_path / "diag"
    summary = diagnose(files / "full.npz", out, truth=files / "truth.npz", frames=[1, 3])
    for name in ("trace_latent.png", "autocorr_latent.png", "corner_latent.png", "corner_joints.png", "ess.png",
                 "interval_width.png", "coverage.png", "image_fit.png", "uncertainty.png", "summary.json"):
        assert (out / name).stat().st_size > (500 if name.endswith(".json") else 2000), name
        assert name in summary["files"]
    img = mpimg.imread(out / "trace_latent.png")
    assert img[..., :3].std() > 0.05
    assert summary["coverage_90"] == pytest.approx(0.5)
    assert summary["per_joint_coverage_90"] == {"root": 1.0, "lfemur": 1.0, "ltibia": 0.0, "head": 0.0}
    assert summary["chains"] == 3 and summary["selected_frames"] == [1, 3]
    assert summary["rhat"]["max"] == pytest.approx(1.4) and summary["ess_bulk"]["min"] == 20
    assert summary["unmixed_frames"] == [2]
    assert set(summary["arviz"]) == {"x_t1", "x_t3"}
    # AR(1) draws with rho = 0.8 have an ESS well below the number of draws.
    assert all(e < 0.6 * S for e in summary["arviz"]["x_t1"]["ess_bulk"])
    assert summary["missing"] == []
    # Frame 2's 12 px is above the misfit threshold 2 √2 σ_e = 8.5 px; frame 3 has no fit.
    assert summary["image_misfit"]["frames"] == [2]
    assert summary["image_misfit"]["threshold_px"] == pytest.approx(2 * np.sqrt(2) * 3.0)
    assert summary["reprojection_rms_px"]["max"] == 12.0
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["coverage_90"] == pytest.approx(0.5) and on_disk["ess"]["min"] >= 50


def test_result_without_samples_degrades_gracefully(files, tmp_path):
    summary = diagnose(files / "map.npz", tmp_path / "d", truth=files / "truth.npz")
    assert sorted(summary["files"]) == ["summary.json", "uncertainty.png"]
    for key in ("samples_latent", "samples3d", "ess", "ess_bulk", "ess_tail", "rhat", "acceptance", "autocorr_time",
                "joints3d_q05/joints3d_q95"):
        assert key in summary["missing"]
    assert "coverage_90" not in summary and summary["mpjpe_mm"] > 0


def test_a_malformed_image_fit_is_refused_by_name(files, tmp_path):
    data = dict(np.load(files / "map.npz"))
    data["reprojection_rms_px"] = np.ones(T + 1)
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(InputError, match="reprojection_rms_px"):
        diagnose(tmp_path / "bad.npz", tmp_path / "d")


def test_summary_is_strict_json_with_nan_statistics(files, tmp_path):
    data = dict(np.load(files / "map.npz"))
    data["ess"] = np.full(T, np.nan)
    np.savez(tmp_path / "nan.npz", **data)
    summary = diagnose(tmp_path / "nan.npz", tmp_path / "d")
    assert np.isnan(summary["ess"]["min"])
    text = (tmp_path / "d" / "summary.json").read_text()
    assert "NaN" not in text and json.loads(text)["ess"]["min"] is None


def test_quantiles_are_derived_from_samples3d(files, tmp_path):
    data = dict(np.load(files / "full.npz"))
    for key in ("joints3d_q05", "joints3d_q95", "samples_latent"):
        del data[key]
    np.savez(tmp_path / "noq.npz", **data)
    summary = diagnose(tmp_path / "noq.npz", tmp_path / "d")
    assert summary["quantiles_from"] == "samples3d"
    assert "interval_width.png" in summary["files"] and "trace_latent.png" not in summary["files"]
    s3d = data["samples3d"]
    want = 1000 * (np.quantile(s3d, 0.95, axis=1) - np.quantile(s3d, 0.05, axis=1)).mean()
    assert summary["interval_width_mm"]["mean"] == pytest.approx(want)


def test_split_chains():
    s = np.arange(2 * 6 * 1, dtype=float).reshape(2, 6, 1)
    labels = np.array([0, 1, 0, 1, 0, 1])
    split = _split_chains(s, labels, 2, "samples_latent")
    assert split.shape == (2, 2, 3, 1)
    np.testing.assert_array_equal(split[0, 1, :, 0], [1, 3, 5])
    assert _split_chains(s, np.int64(3), 2, "samples_latent").shape == (2, 3, 2, 1)
    assert _split_chains(s, None, 2, "samples_latent").shape == (2, 1, 6, 1)
    assert _split_chains(s, np.array([0, 0, 0, 0, 1, 1]), 2, "samples_latent").shape == (2, 1, 6, 1)
    four = np.zeros((2, 3, 5, 1))
    assert _split_chains(four, None, 2, "samples_latent").shape == (2, 3, 5, 1)
    s3d = np.zeros((2, 6, 4, 3))
    assert _split_chains(s3d, np.tile(labels, (2, 1)), 2, "samples3d").shape == (2, 2, 3, 4, 3)
    with pytest.raises(InputError, match="identically"):
        _split_chains(s3d, np.stack([labels, labels[::-1]]), 2, "samples3d")
    with pytest.raises(InputError, match="divide"):
        _split_chains(s, np.int64(4), 2, "samples_latent")
    with pytest.raises(InputError, match="samples_latent"):
        _split_chains(s[:1], None, 2, "samples_latent")


def test_command_line(files, tmp_path, capsys):
    assert main(["--result", str(files / "map.npz"), "--out", str(tmp_path / "c"), "--frames", "0"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert main(["--result", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "c")]) == 2
    assert "sgprob: error:" in capsys.readouterr().err
    assert main(["--result", str(files / "map.npz"), "--out", str(tmp_path / "c"), "--frames", "99"]) == 2
    assert main(["--result", str(files / "map.npz"), "--out", str(tmp_path / "c"), "--frames", "a"]) == 2


def test_runs_as_a_module(files, tmp_path):
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-m", "sgprob.diagnostics", "--result", str(files / "map.npz"),
                           "--out", str(tmp_path / "m")], capture_output=True, text=True, cwd=root,
                          env={**os.environ, "PYTHONPATH": str(root)}, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "m" / "summary.json").is_file()


def test_the_worst_mixing_frame_by_bulk_ess_is_among_those_plotted(files, tmp_path):
    summary = diagnose(files / "full.npz", tmp_path / "d", max_frames=1)
    assert 2 in summary["selected_frames"]     # the frame whose walkers disagree (bulk ESS 20, R̂ 1.4)
