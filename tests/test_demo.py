"""``sgprob demo --quick`` writes a complete report, on the shipped swing and on the CMU swing."""

import json

import pytest

from sgprob.cli import main

REPORT_FILES = ["metrics.json", "latent.png", "tracking.mp4", "tracking.png", "uncertainty.png", "report.md",
                "observations.json", "truth.npz", "truth_sampled.npz", "model_sgplvm.npz", "model_pca.npz"]
RUNS = ["map_sgplvm", "map_pca", "mcmc_sgplvm", "pf_sgplvm"]


def _run(tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    assert str(out / "report.md") in capsys.readouterr().out
    for name in REPORT_FILES:
        assert (out / name).stat().st_size > 0, name
    return json.loads((out / "metrics.json").read_text())


def test_demo_without_data_uses_the_shipped_swing(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SGPROB_DATA_DIR", str(tmp_path / "empty"))
    monkeypatch.setenv("SGPROB_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("SGPROB_OFFLINE", "1")
    metrics = _run(tmp_path, capsys)
    assert metrics["source"].startswith("synthetic golf swing")
    assert sorted(metrics["runs"]) == sorted(RUNS)
    for name in ("mcmc_sgplvm", "pf_sgplvm"):
        assert 0.0 <= metrics["runs"][name]["coverage_90"] <= 1.0
    mcmc = metrics["runs"]["mcmc_sgplvm"]
    assert 0 <= mcmc["unmixed_frames"] <= mcmc["frames_tracked"] and mcmc["ess_bulk_min"] > 0
    assert "Sampler of the mcmc_sgplvm run: R̂ > 1.1 on" in (tmp_path / "report" / "report.md").read_text()
    # The sampled runs cover the first frames only; their truth file scores them as the report does.
    capsys.readouterr()
    report = tmp_path / "report"
    assert main(["evaluate", "--truth", str(report / "truth_sampled.npz"),
                 "--result", str(report / "result_mcmc_sgplvm.npz")]) == 0
    assert json.loads(capsys.readouterr().out)["mpjpe_mm"] == pytest.approx(mcmc["mpjpe_mm"])
    # The learned prior beats the linear one on this swing as well.
    assert metrics["runs"]["map_sgplvm"]["mpjpe_mm"] < metrics["runs"]["map_pca"]["mpjpe_mm"]
    # Its own swing, seen with 3 px noise: the track fits the keypoints to about the noise on most frames.
    fit = metrics["runs"]["map_sgplvm"]
    assert 0.5 < fit["image_rms_px_median"] < 6.0 and fit["image_misfit_frames"] < 0.25 * fit["frames_tracked"]


@pytest.mark.slow
def test_demo_with_cmu_data_uses_the_golf_swing(tmp_path, capsys, monkeypatch, cmu_dir):
    monkeypatch.setenv("SGPROB_DATA_DIR", str(cmu_dir))
    metrics = _run(tmp_path, capsys)
    assert metrics["source"].startswith("CMU golf swing")
    assert metrics["runs"]["map_sgplvm"]["mpjpe_mm"] < 150.0
