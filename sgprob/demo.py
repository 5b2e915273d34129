"""``sgprob demo``: the whole pipeline on the embedded default, written to a report folder.

1. Motion: the CMU golf swing when ``SGPROB_DATA_DIR`` or the cache has it, otherwise the synthetic
   swing that sgprob ships (:mod:`sgprob.synthetic`); the report says which.
2. Prior: an SGPLVM learned from 35 poses of the swing (frames 80–400, as in the paper), and a PCA prior
   of the same latent dimension for comparison.
3. Observations: frames 82, 86, … at 30 fps, a sampling of the swing other than the training poses' (a few
   of these frames coincide with training frames), projected into a face-on camera with σ = 3 px noise, the paper's seven keypoints (knees, ankles, head, hands).
4. Tracking with the three backends (MAP, MCMC, particle filter), scored against the ground truth.
5. Report: ``metrics.json``, ``latent.png`` (paper Fig. 2), ``tracking.mp4`` and ``tracking.png``
   (volumetric rendering over the observations, with posterior samples), ``uncertainty.png`` and
   ``report.md``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from sgprob.errors import DataNotFoundError

GOLF_KEYPOINTS = ["LeftLeg", "RightLeg", "LeftFoot", "RightFoot", "Head_end", "LeftHand", "RightHand"]
TRAIN_FRAMES = (80, 400)
TRAIN_POSES = 35
TEST_START = 82  # 30 fps from frame 82: a sampling of the swing other than the training poses'


@dataclass(frozen=True)
class DemoSettings:
    """How much work the demo does; ``quick`` is the reduced version the tests run."""

    test_stop: int
    particles: int
    backends: tuple[str, ...] = ("map", "mcmc", "pf")

    @classmethod
    def choose(cls, quick: bool) -> DemoSettings:
        return cls(test_stop=TEST_START + 4 * 12, particles=200) if quick else cls(test_stop=402, particles=1000)


@dataclass(frozen=True)
class DemoReport:
    out: Path
    index: Path
    source: str
    metrics: dict


def _golf_motion():
    """(motion, description): CMU golf if available locally, else the shipped synthetic swing."""
    from sgprob.data import find_trial
    from sgprob.mocap import read_bvh
    from sgprob.resources_path import resource_path

    try:
        path = find_trial("golf", download=False)
        return read_bvh(path), f"CMU golf swing ({path})"
    except DataNotFoundError:
        path = resource_path("synthetic_golf.bvh")
        return read_bvh(path), "synthetic golf swing shipped with sgprob (no CMU data found)"


def run_demo(out: str | Path = "sgprob-demo", quick: bool = False, progress: bool = False, rng=0) -> DemoReport:
    """Run the demo and write its report folder ``out``; return where the report is."""
    from sgprob.models import save_model
    from sgprob.observations import simulate, write_observations
    from sgprob.plots import plot_latent, plot_uncertainty
    from sgprob.render import render_video
    from sgprob.results import evaluate
    from sgprob.tracking import track
    from sgprob.training import train_prior

    settings = DemoSettings.choose(quick)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    motion, source = _golf_motion()

    priors = {}
    for kind in ("sgplvm", "pca"):
        bundle = train_prior(motion, *TRAIN_FRAMES, n_poses=TRAIN_POSES, kind=kind, latent_dim=2, rng=rng)
        save_model(out / f"model_{kind}.npz", bundle.prior, bundle.skeleton, bundle.layout,
                   bundle.training_poses, bundle.meta)
        priors[kind] = bundle
    plot_latent(priors["sgplvm"].prior, out=out / "latent.png")

    stop = min(settings.test_stop, motion.n_frames)
    observations, truth = simulate(motion, GOLF_KEYPOINTS, camera="face", noise=3.0, start=TEST_START, stop=stop,
                                   step=4, rng=rng)
    write_observations(observations, out / "observations.json")
    truth.save(out / "truth.npz")

    runs = [("sgplvm", backend) for backend in settings.backends] + [("pca", "map")]
    metrics: dict[str, dict] = {}
    results = {}
    for kind, backend in runs:
        started = time.perf_counter()
        result = track(priors[kind], observations, backend=backend, rng=rng, progress=progress,
                       particles=settings.particles)
        name = f"{backend}_{kind}"
        result.save(out / f"result_{name}.npz")
        metrics[name] = evaluate(truth, result) | {"seconds": time.perf_counter() - started}
        results[name] = result

    shown = results.get("mcmc_sgplvm") or results["map_sgplvm"]
    render_video(priors["sgplvm"].skeleton, observations.camera, shown, observations=observations,
                 out=out / "tracking.mp4", style="volumetric")
    render_video(priors["sgplvm"].skeleton, observations.camera, shown, observations=observations,
                 out=out / "tracking.png", style="volumetric")
    plot_uncertainty(shown, truth=truth, out=out / "uncertainty.png")

    (out / "metrics.json").write_text(json.dumps({"source": source, "runs": metrics}, indent=2) + "\n")
    index = out / "report.md"
    index.write_text(_report_text(source, observations, metrics))
    return DemoReport(out, index, source, metrics)


def _report_text(source: str, observations, metrics: dict) -> str:
    lines = [
        "# sgprob demo",
        "",
        f"Motion: {source}. Prior learned from {TRAIN_POSES} poses of frames {TRAIN_FRAMES[0]}–{TRAIN_FRAMES[1]};",
        f"tracked {observations.n_frames} held-out frames at {observations.fps:g} fps from "
        f"{len(observations.keypoints)} keypoints ({', '.join(observations.keypoints)}) with 3 px noise.",
        "",
        "| run | MPJPE (mm) | root-relative (mm) | worst frame (mm) | 90% coverage | interval width (mm) | s/frame |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in metrics.items():
        coverage = f"{m['coverage_90']:.2f}" if "coverage_90" in m else "–"
        width = f"{m['mean_interval_width_mm']:.0f}" if "mean_interval_width_mm" in m else "–"
        lines.append(
            f"| {name} | {m['mpjpe_mm']:.1f} | {m['root_relative_mpjpe_mm']:.1f} | {m['worst_frame_mpjpe_mm']:.1f} "
            f"| {coverage} | {width} | {m['seconds'] / observations.n_frames:.3f} |"
        )
    lines += [
        "",
        "![latent space](latent.png)",
        "",
        "![tracking](tracking.png)",
        "",
        "![uncertainty](uncertainty.png)",
        "",
        "Video: [tracking.mp4](tracking.mp4). Metrics: [metrics.json](metrics.json).",
        "",
    ]
    return "\n".join(lines)
