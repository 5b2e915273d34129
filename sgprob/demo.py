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

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

from sgprob.errors import DataNotFoundError

TRAIN_FRAMES = (80, 400)
TRAIN_POSES = 35
TEST_START = 82  # 30 fps from frame 82: a sampling of the swing other than the training poses'


@dataclass(frozen=True)
class DemoSettings:
    """How much work the demo does; ``quick`` is the reduced version the tests run.

    MAP tracks the whole test sequence; MCMC (tens of seconds per frame at its default run length, see
    BENCHMARKS.md) and the particle filter track its first ``sampled_frames`` frames.
    """

    test_stop: int
    sampled_frames: int
    particles: int
    mcmc_config: object = None

    @classmethod
    def choose(cls, quick: bool) -> DemoSettings:
        if not quick:
            return cls(test_stop=402, sampled_frames=6, particles=1000)
        from sgprob.inference.pose_mcmc import McmcConfig

        short_chains = McmcConfig(min_steps=60, max_steps=120, check_every=30, n_store=50)
        return cls(test_stop=TEST_START + 4 * 6, sampled_frames=3, particles=200, mcmc_config=short_chains)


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
    import numpy as np

    from sgprob.inference.convergence import unmixed
    from sgprob.models import save_model
    from sgprob.observations import PAPER_KEYPOINTS, simulate, write_observations
    from sgprob.plots import plot_latent, plot_uncertainty
    from sgprob.render import render_video
    from sgprob.results import evaluate, image_misfit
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
    observations, truth = simulate(motion, PAPER_KEYPOINTS["golf"], camera="face", noise=3.0, start=TEST_START,
                                   stop=stop, step=4, rng=rng)
    write_observations(observations, out / "observations.json")
    truth.save(out / "truth.npz")

    window = observations.first_frames(settings.sampled_frames)
    window_truth = _first_frames(truth, settings.sampled_frames)
    window_truth.save(out / "truth_sampled.npz")   # the frames the MCMC and PF results cover, for `sgprob evaluate`
    runs = [  # (prior, backend, observations, truth, backend settings)
        ("sgplvm", "map", observations, truth, None),
        ("pca", "map", observations, truth, None),
        ("sgplvm", "mcmc", window, window_truth, settings.mcmc_config),
        ("sgplvm", "pf", window, window_truth, None),
    ]
    metrics: dict[str, dict] = {}
    results = {}
    for kind, backend, obs, true, config in runs:
        started = time.perf_counter()
        result = track(priors[kind], obs, backend=backend, rng=rng, progress=progress,
                       particles=settings.particles, config=config)
        name = f"{backend}_{kind}"
        result.save(out / f"result_{name}.npz")
        rms = result.extras["reprojection_rms_px"]
        metrics[name] = evaluate(true, result) | {
            "seconds": time.perf_counter() - started, "frames_tracked": obs.n_frames,
            "image_rms_px_median": float(np.nanmedian(rms)),
            "image_misfit_frames": int(image_misfit(rms, float(result.extras["sigma_px"])).sum())}
        if "rhat" in result.extras:
            metrics[name] |= {"unmixed_frames": int(unmixed(result.extras["rhat"]).sum()),
                              "ess_bulk_min": float(np.min(result.extras["ess_bulk"]))}
        results[name] = result

    skeleton = priors["sgplvm"].skeleton
    render_video(skeleton, observations.camera, results["map_sgplvm"], observations=observations,
                 out=out / "tracking.mp4", style="volumetric")
    render_video(skeleton, observations.camera, results["mcmc_sgplvm"], observations=window,
                 out=out / "tracking.png", style="volumetric")
    plot_uncertainty(results["mcmc_sgplvm"], truth=window_truth, out=out / "uncertainty.png")

    (out / "metrics.json").write_text(json.dumps({"source": source, "runs": metrics}, indent=2) + "\n")
    index = out / "report.md"
    index.write_text(_report_text(source, observations, settings, metrics))
    return DemoReport(out, index, source, metrics)


def _first_frames(truth, n: int):
    """The first ``n`` frames of a truth result written by :func:`~sgprob.observations.simulate`."""
    per_frame = ("joints3d", "root", "pose")
    fields = {name: getattr(truth, name)[:n] for name in per_frame if getattr(truth, name) is not None}
    extras = {key: value[:n] for key, value in truth.extras.items()}  # channels (T, C), frame_index (T,)
    return dataclasses.replace(truth, extras=extras, **fields)


def _report_text(source: str, observations, settings: DemoSettings, metrics: dict) -> str:
    from sgprob.inference.convergence import UNMIXED_RHAT

    lines = [
        "# sgprob demo",
        "",
        f"Motion: {source}. Prior learned from {TRAIN_POSES} poses of frames {TRAIN_FRAMES[0]}–{TRAIN_FRAMES[1]};",
        (f"tracked {observations.n_frames} frames (from frame {TEST_START}, every 4th) at {observations.fps:g} fps from "
         f"{len(observations.keypoints)} keypoints ({', '.join(observations.keypoints)}) with 3 px noise."),
        f"MAP tracks every frame; MCMC and the particle filter the first {settings.sampled_frames}"
        + (" (quick mode: short chains, not converged)." if settings.mcmc_config is not None else "."),
        "",
        ("| run | frames | MPJPE (mm) | root-relative (mm) | worst frame (mm) | 90% coverage | interval width (mm) "
         "| image fit (px, misfit frames) | s/frame |"),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in metrics.items():
        coverage = f"{m['coverage_90']:.2f}" if "coverage_90" in m else "–"
        width = f"{m['mean_interval_width_mm']:.0f}" if "mean_interval_width_mm" in m else "–"
        lines.append(
            f"| {name} | {m['frames_tracked']} | {m['mpjpe_mm']:.1f} | {m['root_relative_mpjpe_mm']:.1f} | {m['worst_frame_mpjpe_mm']:.1f} "
            f"| {coverage} | {width} | {m['image_rms_px_median']:.1f}, {m['image_misfit_frames']} "
            f"| {m['seconds'] / m['frames_tracked']:.3f} |"
        )
    for name, m in metrics.items():
        if "unmixed_frames" in m:
            sentence = (f"Sampler of the {name} run: R̂ > {UNMIXED_RHAT} on {m['unmixed_frames']} of "
                        f"{m['frames_tracked']} frames, smallest bulk ESS {m['ess_bulk_min']:.0f} (its walkers "
                        "compared with each other; docs/uncertainty.md, 'Comparing the walkers').")
            lines += ["", sentence]
    lines += [
        "",
        "![latent space](latent.png)",
        "",
        "![tracking](tracking.png)",
        "",
        "![uncertainty](uncertainty.png)",
        "",
        "The strip shows the MCMC posterior (faint samples); the video the MAP track of every frame. Image fit: the",
        "median over frames of the keypoints' RMS residual from the point estimate, and the frames above twice what",
        "the 3 px noise gives at the true pose (8.5 px), where the model could not fit the image.",
        "Video: [tracking.mp4](tracking.mp4). Metrics: [metrics.json](metrics.json). Ground truth: truth.npz (every",
        (f"frame, for the MAP results) and truth_sampled.npz (the first {settings.sampled_frames}, for the MCMC and PF "
         "results), as `sgprob evaluate --truth` and `sgprob diagnose --truth` take them."),
        "",
    ]
    return "\n".join(lines)
