"""Held-out tracking benchmark of the MAP tracker (SGPLVM vs PCA vs no prior), see docs/tracking.md.

Protocol: learn a prior from ONE exemplar, track *other* motion from simulated keypoints
(σ = 3 px Gaussian noise, 30 fps; the paper's keypoints ``observations.PAPER_KEYPOINTS``), report MPJPE
over all skeleton joints (mm), root-relative MPJPE and the worst frame. Priors: ``sgplvm`` (q = 2, the
paper's), ``sgplvm3`` (q = 3), ``pca2``, ``pca3`` and ``none``.

- golf: 35 poses evenly spaced over cmuGolf.bvh frames 80-399. Tests (all 30 fps, frames 82, 86, …,
  i.e. between training poses): ``offset`` (face-on), ``short`` (every rotation pulled toward the
  address pose, y = y_addr + 0.7 (y − y_addr)), ``scaled`` (a golfer with 5 % longer bones; the model
  keeps its own skeleton), ``az45``/``side`` (camera turned 45° / 90° about the vertical).
- walk: 35 poses evenly spaced over one cycle of 35_01 (AMC frames 0-139, 120 fps; ``--walk-poses N``
  takes N, 140 = every frame); tests: other walk trials of cmu35WalkJog.mat (30 fps) seen from
  the side and obliquely (45°).

Run (2 cores, a few minutes per scenario)::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_tracking.py --out bench.json
    python benchmarks/bench_tracking.py --scenarios golf-offset,walk-02-side --priors sgplvm3,pca3
    python benchmarks/bench_tracking.py --priors sgplvm --baseline '{"join_nats": 0}' --repeats 5   # paired timing

The data directory comes from ``$SGPROB_DATA_DIR`` (default ``/work/shared/data/cmu``).
"""

from __future__ import annotations

import os

# One BLAS thread: the optimiser's tiny vector operations are slowed down, not sped up, by threads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from sgprob.camera import Camera
from sgprob.inference import map as map_backend
from sgprob.mocap import Motion, PoseLayout, read_amc, read_asf, read_bvh, read_gpmat_mat
from sgprob.observations import PAPER_KEYPOINTS, simulate
from sgprob.results import evaluate
from sgprob.tracking import backend_config
from sgprob.training import train_prior

# "sgplvm" is the SGPLVM at q = 2 (the paper's), kept under its old name; "sgplvm3" is q = 3, to compare
# with "pca3" at the same latent dimension.
PRIORS = ("sgplvm", "sgplvm3", "pca2", "pca3", "none")
LATENT_DIM = {"sgplvm": 2, "sgplvm3": 3, "pca2": 2, "pca3": 3}
# One walk cycle of 35_01: AMC frames 0-139 at 120 fps; by default 35 poses of it are the training set.
WALK_CYCLE_FRAMES = 140
WALK_POSES = 35
WALK_TRIALS = ("35_02", "35_03")


def data_dir() -> Path:
    return Path(os.environ.get("SGPROB_DATA_DIR", "/work/shared/data/cmu"))


def train_bundles(motion: Motion, start: int, stop: int, n_poses: int, kinds, seed: int = 0,
                  active_set: int | None = None) -> dict:
    """Priors learned from ``n_poses`` poses evenly spaced over frames ``start..stop-1``, as ``sgprob train``
    learns them (:func:`sgprob.training.train_prior`; ``active_set`` None: every training pose active)."""
    bundles = {}
    for kind in kinds:
        if kind == "none":
            continue
        bundles[kind] = train_prior(motion, start, stop, n_poses, kind="sgplvm" if kind.startswith("sgplvm") else "pca",
                                    latent_dim=LATENT_DIM[kind], active_set=active_set, rng=seed)
    return bundles


def _with_channels(motion: Motion, channels, skeleton=None) -> Motion:
    return Motion(skeleton or motion.skeleton, np.asarray(channels), motion.fps, motion.source)


def golf_scenarios(kinds, active_set: int | None = None):
    motion = read_bvh(data_dir() / "golf" / "cmuGolf.bvh")
    bundles = train_bundles(motion, 80, 400, 35, kinds, active_set=active_set)
    layout = next(iter(bundles.values())).layout if bundles else PoseLayout.from_motion(motion.frames(80, 400))
    # "short swing": every non-root rotation pulled 30 % of the way back to the address pose.
    G, y = layout.split(motion.channels)
    short = _with_channels(motion, layout.join(G, y[80] + 0.7 * (y - y[80])))
    tests = {
        "golf-offset": (motion, "face"),
        "golf-short": (short, "face"),
        "golf-scaled": (_with_channels(motion, motion.channels, motion.skeleton.scaled(1.05)), "face"),
        "golf-az45": (motion, 45.0),
        "golf-side": (motion, 90.0),
    }
    for name, (test_motion, view) in tests.items():
        yield name, bundles, test_motion, PAPER_KEYPOINTS["golf"], view, {"start": 82, "stop": None, "step": 4}


def walk_scenarios(kinds, n_poses: int = WALK_POSES, trials=WALK_TRIALS, active_set: int | None = None):
    skeleton = read_asf(data_dir() / "35" / "35.asf")
    exemplar = read_amc(data_dir() / "35" / "35_01.amc", skeleton)
    bundles = train_bundles(exemplar, 0, WALK_CYCLE_FRAMES, n_poses, kinds, active_set=active_set)
    for trial in trials:
        test = read_gpmat_mat(data_dir() / "35" / "cmu35WalkJog.mat", skeleton, trial=trial)
        for view_name, view in (("side", "side"), ("oblique", 45.0)):
            yield (f"walk-{trial[3:]}-{view_name}", bundles, test, PAPER_KEYPOINTS["walk"], view,
                   {"start": 0, "stop": None, "step": 1})


def make_camera(motion: Motion, view, frames):
    positions = motion.skeleton.forward(motion.channels[frames])
    if isinstance(view, str):
        return Camera.preset(view, positions, motion.skeleton)
    return Camera.preset("face", positions, motion.skeleton, azimuth_deg=float(view))


def same_image_bound(truth, camera: Camera, scale: float) -> np.ndarray:
    """Per-frame MPJPE (mm) of a perfect track of a subject whose bones are ``scale`` times the model's, made
    with the model's skeleton: the true joints shrunk by ``1/scale`` toward the camera centre. Every joint
    stays on its ray, so this estimate has the true pose angles, the model's bone lengths and the same
    pixels as the truth (the monocular scale-depth ambiguity); a tracker that follows the image and keeps
    the model's skeleton can do no better without knowing the depth from elsewhere."""
    centre = -camera.R.T @ np.asarray(camera.tvec, dtype=float)
    shrunk = centre + (truth.joints3d - centre) / scale
    return 1000.0 * np.linalg.norm(shrunk - truth.joints3d, axis=-1).mean(axis=1)


def _timed_tracks(bundle, obs, use_prior: bool, configs, repeats: int):
    """Track ``obs`` with each of ``configs``, the configs alternating, ``repeats`` times -> the first result of
    each config (the rows' per-frame times are that run's) and its median wall time (s): alternating keeps a slow
    period of the machine from falling on one config only."""
    results, walls = [None] * len(configs), [[] for _ in configs]
    for _ in range(repeats):
        for i, config in enumerate(configs):
            started = time.perf_counter()
            result = map_backend.track(bundle, obs, use_prior=use_prior, config=config)
            walls[i].append(time.perf_counter() - started)
            if results[i] is None:
                results[i] = result
    return results, [float(np.median(w)) for w in walls]


def run(scenarios, kinds, config: map_backend.MapConfig, seed: int = 0, log=print,
        baseline: map_backend.MapConfig | None = None, repeats: int = 1) -> list[dict]:
    """One row per scenario and prior; with a ``baseline`` config, each track is timed against it in the same
    process (``repeats`` alternating runs of each, medians) and the row adds its frames/s and evaluations."""
    rows = []
    for name, bundles, motion, keypoints, view, frames in scenarios:
        idx = np.arange(motion.n_frames)[slice(frames["start"], frames["stop"], frames["step"])]
        camera = make_camera(motion, view, idx)
        obs, truth = simulate(motion, keypoints, camera=camera, noise=3.0, rng=seed, **frames)
        for kind in kinds:
            # Without a prior the bundle still supplies the skeleton, layout and initial poses.
            bundle = bundles[kind] if kind != "none" else next(iter(bundles.values()))
            configs = [config] if baseline is None else [config, baseline]
            (result, *reference), (wall, *reference_wall) = _timed_tracks(bundle, obs, kind != "none", configs,
                                                                          repeats)
            m = evaluate(truth, result)
            # The root's error in camera coordinates: depth (along the optical axis, + = too far) and sideways.
            true_root = truth.joints3d[:, list(truth.joint_names).index(result.joint_names[0])]
            root_error = 1000.0 * (result.joints3d[:, 0] - true_root) @ camera.R.T
            row = {
                "scenario": name, "prior": kind, "frames": int(obs.uv.shape[0]),
                "mpjpe_mm": round(m["mpjpe_mm"], 1),
                "root_relative_mpjpe_mm": round(m["root_relative_mpjpe_mm"], 1),
                "worst_frame": m["worst_frame"], "worst_frame_mpjpe_mm": round(m["worst_frame_mpjpe_mm"], 1),
                "root_depth_error_mm": round(float(np.abs(root_error[:, 2]).mean()), 1),
                "root_depth_bias_mm": round(float(root_error[:, 2].mean()), 1),
                "root_lateral_error_mm": round(float(np.abs(root_error[:, 0]).mean()), 1),
                "frames_per_s": round(obs.uv.shape[0] / wall, 2),
                "evaluations_per_frame": round(float(result.extras["n_evaluations"]) / obs.uv.shape[0], 1),
            }
            # Frames 0 and 1 fit every training pose (root fits, then local searches); from frame 2 on the
            # tracker runs its per-frame search, whose cost is what an online tracker pays.
            evals, runtime = result.extras["evaluations"][2:], result.runtime_s[2:]
            row.update({
                "first_frames_ms": round(1e3 * float(result.runtime_s[:2].sum()), 1),
                "evaluations_per_frame_t2": round(float(evals.mean()), 1),
                "ms_per_evaluation_t2": round(1e3 * float(runtime.sum()) / max(int(evals.sum()), 1), 3),
                "frames_per_s_t2": round(len(runtime) / float(runtime.sum()), 2),
                "wide_search_frames": len(result.extras["wide_frames"]),
            })
            if reference:
                row.update({
                    "baseline_mpjpe_mm": round(evaluate(truth, reference[0])["mpjpe_mm"], 1),
                    "baseline_frames_per_s": round(obs.uv.shape[0] / reference_wall[0], 2),
                    "baseline_evaluations_per_frame": round(float(reference[0].extras["n_evaluations"])
                                                            / obs.uv.shape[0], 1),
                    "speedup": round(reference_wall[0] / wall, 3),
                })
            scale = motion.skeleton.length_unit / bundle.skeleton.length_unit
            if not np.isclose(scale, 1.0):
                bound = same_image_bound(truth, camera, scale)
                row.update({"subject_scale": round(float(scale), 4),
                            "same_image_bound_mm": round(float(bound.mean()), 1),
                            "same_image_bound_frames_mm": [round(float(bound.min()), 1),
                                                           round(float(bound.max()), 1)]})
            rows.append(row)
            log(json.dumps(row))
    return rows


def markdown(rows: list[dict]) -> str:
    paired = bool(rows) and "speedup" in rows[0]
    extra = " baseline frames/s | speed-up |" if paired else ""
    lines = ["| scenario | prior | MPJPE (mm) | root-rel. (mm) | worst frame (mm) | frames/s |" + extra,
             "|---|---|---|---|---|---|" + ("---|---|" if paired else "")]
    for r in rows:
        line = (f"| {r['scenario']} | {r['prior']} | {r['mpjpe_mm']:.0f} | {r['root_relative_mpjpe_mm']:.0f} | "
                f"{r['worst_frame_mpjpe_mm']:.0f} (#{r['worst_frame']}) | {r['frames_per_s']:.1f} |")
        if paired:
            line += f" {r['baseline_frames_per_s']:.1f} | {r['speedup']:.2f} |"
        lines.append(line)
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="all", help="comma-separated names or prefixes (golf, walk), or all")
    parser.add_argument("--priors", default=",".join(PRIORS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", default="{}", help="JSON overrides of MapConfig fields")
    parser.add_argument("--walk-poses", type=int, default=WALK_POSES,
                        help=f"walk training poses, evenly spaced over the cycle ({WALK_CYCLE_FRAMES}: every frame)")
    parser.add_argument("--walk-trials", default=",".join(WALK_TRIALS),
                        help="walk trials of cmu35WalkJog.mat to track (e.g. 35_04,35_06 for trials not used to choose defaults)")
    parser.add_argument("--active-set", type=int, default=None,
                        help="active points of the SGPLVM priors (default: every training pose, as sgprob train)")
    parser.add_argument("--baseline", help="JSON overrides of MapConfig fields for a baseline timed against --config "
                                           "in the same process (rows add its frames/s and the speed-up)")
    parser.add_argument("--repeats", type=int, default=1, help="timed runs of each track (median)")
    parser.add_argument("--out", type=Path, help="write the rows as JSON")
    args = parser.parse_args(argv)
    kinds = [k for k in args.priors.split(",") if k]
    unknown = [k for k in kinds if k not in PRIORS]
    if unknown:
        parser.error(f"unknown priors {unknown}; choose from {PRIORS}")
    config = backend_config("map", args.config)
    baseline = backend_config("map", args.baseline) if args.baseline is not None else None
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    wanted = args.scenarios.split(",")
    train_kinds = [k for k in kinds if k != "none"] or ["pca2"]

    def selected(gen):
        for item in gen:
            if wanted == ["all"] or any(item[0].startswith(w) for w in wanted):
                yield item

    rows = []
    if wanted == ["all"] or any(w.startswith("golf") for w in wanted):
        rows += run(selected(golf_scenarios(train_kinds, args.active_set)), kinds, config, args.seed,
                    baseline=baseline, repeats=args.repeats)
    if wanted == ["all"] or any(w.startswith("walk") for w in wanted):
        trials = tuple(t for t in args.walk_trials.split(",") if t)
        rows += run(selected(walk_scenarios(train_kinds, args.walk_poses, trials, args.active_set)), kinds, config,
                    args.seed, baseline=baseline, repeats=args.repeats)
    print(markdown(rows))
    if args.out:
        args.out.write_text(json.dumps({"config": json.loads(args.config),
                                        "baseline": None if args.baseline is None else json.loads(args.baseline),
                                        "repeats": args.repeats, "walk_poses": args.walk_poses,
                                        "active_set": args.active_set, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
