"""Held-out comparison of the particle filter (100 / 1000 / 10000 particles, optionally with resample-move
steps) with the MAP tracker and the MCMC backend (history = the MAP estimates, eq. 9, or a Gaussian
propagated from the draws: backends ``mcmc`` and ``mcmc-gaussian``), see docs/particle.md.

Protocol (as benchmarks/bench_tracking.py, σ = 3 px Gaussian keypoint noise, 30 fps):
- golf: SGPLVM prior from 35 poses evenly spaced over cmuGolf.bvh frames 80-399 (``train_prior``);
  test = ``simulate`` of frames 82, 86, ..., 398 (between training poses), face-on camera, the paper's
  golf keypoints (``observations.PAPER_KEYPOINTS["golf"]``: knees, ankles, head, hands).
- walk: SGPLVM prior from 35 poses of one cycle of 35_01 (AMC frames 0-139); test = the cmu35WalkJog
  sequence 35_02 (30 fps) seen from the side, the paper's walk keypoints (``PAPER_KEYPOINTS["walk"]``: ankles,
  knees, chest, head, left shoulder, left elbow, left hand = ltibia, rtibia, lfemur, rfemur, thorax, head,
  lclavicle, lhumerus, lwrist).

Metrics: MPJPE over all skeleton joints (mm), root-relative MPJPE, coverage of the true joint coordinates by
the [q05, q95] intervals (nominal 90 %), mean interval width (mm), steady-state time per frame (frames ≥ 2;
frames 0-1 include the guiding MAP fits), mean ESS and resampling rate. Particle-filter rows are the mean
(± standard deviation) over ``--seeds``.

Run (single BLAS thread, data from ``$SGPROB_DATA_DIR``, default ``/work/shared/data/cmu``)::

    PYTHONPATH=. python benchmarks/bench_pf_tracking.py --move-steps 0,5 --out pf_bench.json
    PYTHONPATH=. python benchmarks/bench_pf_tracking.py --scenarios golf --particles 1000 --seeds 0 --backends pf
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time

import numpy as np

from sgprob.data import load_trial
from sgprob.inference import map as map_backend
from sgprob.inference import pose_particle
from sgprob.observations import PAPER_KEYPOINTS, simulate
from sgprob.results import evaluate
from sgprob.training import train_prior


def scenarios(names, walk_frames: int | None):
    """Yield ``(name, bundle, observations, truth)``."""
    if "golf" in names:
        golf = load_trial("golf")
        bundle = train_prior(golf, 80, 400, 35, rng=0)
        obs, truth = simulate(golf, PAPER_KEYPOINTS["golf"], camera="face", noise=3.0, rng=0, start=82, stop=402,
                              step=4)
        yield "golf", bundle, obs, truth
    if "walk" in names:
        bundle = train_prior(load_trial("35_01"), 0, 140, 35, rng=0)
        test = load_trial("35walkjog:35_02")
        obs, truth = simulate(test, PAPER_KEYPOINTS["walk"], camera="side", noise=3.0, rng=0, start=0, stop=walk_frames,
                              step=1)
        yield "walk-35_02", bundle, obs, truth


def metrics_row(truth, result, wall_s: float) -> dict:
    m = evaluate(truth, result)
    steady = np.asarray(result.runtime_s)[2:] if result.runtime_s is not None and len(result.runtime_s) > 2 else None
    row = {
        "frames": int(result.n_frames),
        "mpjpe_mm": m["mpjpe_mm"],
        "root_relative_mpjpe_mm": m["root_relative_mpjpe_mm"],
        "coverage_90": m.get("coverage_90", float("nan")),
        "mean_interval_width_mm": m.get("mean_interval_width_mm", float("nan")),
        "ms_per_frame": 1000.0 * float(steady.mean()) if steady is not None else 1000.0 * wall_s / result.n_frames,
        "wall_s": wall_s,
    }
    if "ess" in result.extras:   # PF: before resampling; MCMC: per frame, min over dimensions
        row["mean_ess"] = float(np.mean(result.extras["ess"]))
    if "resampled" in result.extras:
        row["resample_rate"] = float(np.mean(result.extras["resampled"]))
    return row


def run(names, particle_counts, seeds, which, walk_frames, move_steps=(0,), lag=0, log=print) -> list[dict]:
    rows = []
    for name, bundle, obs, truth in scenarios(names, walk_frames):
        log(f"# {name}: {obs.uv.shape[0]} frames, {len(obs.keypoints)} keypoints")
        backends = [(b, None, 0) for b in ("map", "mcmc", "mcmc-gaussian") if b in which]
        backends += [("pf", n, k) for k in move_steps for n in particle_counts] if "pf" in which else []
        for backend, n, moves in backends:
            for seed in (seeds if backend == "pf" else [0]):
                started = time.perf_counter()
                if backend == "map":
                    result = map_backend.track(bundle, obs)
                elif backend.startswith("mcmc"):
                    from sgprob.inference import pose_mcmc

                    history = "gaussian" if backend == "mcmc-gaussian" else "map"   # "mcmc": eq. 9 as printed
                    config = pose_mcmc.McmcConfig(history=history, lag=lag if history == "gaussian" else 0)
                    result = pose_mcmc.track(bundle, obs, rng=seed, config=config)
                else:
                    result = pose_particle.track(bundle, obs, rng=seed, n_particles=n,
                                                 config=pose_particle.PFConfig(move_steps=moves))
                row = {"scenario": name, "backend": backend + (f"-lag{lag}" if lag and backend == "mcmc-gaussian" else ""),
                       "particles": n, "move_steps": moves, "seed": seed,
                       **metrics_row(truth, result, time.perf_counter() - started)}
                rows.append(row)
                log(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}))
    return rows


def markdown(rows: list[dict]) -> str:
    """One line per (scenario, backend, particles, move steps): mean ± sd over seeds."""
    header = ("| scenario | backend | particles | moves | seeds | MPJPE (mm) | root-rel. (mm) | coverage 90 % | "
              "width (mm) | ms/frame | mean ESS |")
    lines = [header, "|---|---|---|---|---|---|---|---|---|---|---|"]
    keys = []
    for r in rows:
        key = (r["scenario"], r["backend"], r["particles"], r["move_steps"])
        if key not in keys:
            keys.append(key)

    def cell(values, fmt):
        v = np.array(values, dtype=float)
        if np.all(np.isnan(v)):
            return "-"
        return fmt.format(np.nanmean(v)) + (f" ± {fmt.format(np.nanstd(v))}" if len(v) > 1 else "")

    for key in keys:
        group = [r for r in rows if (r["scenario"], r["backend"], r["particles"], r["move_steps"]) == key]
        get = lambda k, group=group: [g.get(k, float("nan")) for g in group]
        lines.append(f"| {key[0]} | {key[1]} | {key[2] or '-'} | {key[3] if key[1] == 'pf' else '-'} | {len(group)} | {cell(get('mpjpe_mm'), '{:.0f}')} | "
                     f"{cell(get('root_relative_mpjpe_mm'), '{:.0f}')} | {cell(get('coverage_90'), '{:.2f}')} | "
                     f"{cell(get('mean_interval_width_mm'), '{:.0f}')} | {cell(get('ms_per_frame'), '{:.0f}')} | "
                     f"{cell(get('mean_ess'), '{:.0f}')} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="golf,walk", help="comma-separated: golf, walk")
    parser.add_argument("--particles", default="100,1000,10000")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--walk-frames", type=int, default=None, help="track only the first N walk frames")
    parser.add_argument("--backends", default="map,mcmc,mcmc-gaussian,pf",
                        help="comma-separated of map, mcmc (history = MAP estimates, eq. 9), mcmc-gaussian "
                             "(history = a Gaussian propagated from the draws), pf")
    parser.add_argument("--move-steps", default="0", help="comma-separated resample-move steps of the PF rows")
    parser.add_argument("--lag", type=int, default=0, help="fixed-lag smoothing of the mcmc-gaussian rows (McmcConfig.lag)")
    parser.add_argument("--out", help="write the rows as JSON")
    args = parser.parse_args(argv)
    names = [s for s in args.scenarios.split(",") if s]
    unknown = set(names) - {"golf", "walk"}
    if unknown:
        parser.error(f"unknown scenarios {sorted(unknown)}")
    which = [b for b in args.backends.split(",") if b]
    known = {"map", "mcmc", "mcmc-gaussian", "pf"}
    if set(which) - known:
        parser.error(f"unknown backends {sorted(set(which) - known)}")
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        rows = run(names, [int(n) for n in args.particles.split(",") if n],
                   [int(s) for s in args.seeds.split(",") if s], which, args.walk_frames,
                   [int(k) for k in args.move_steps.split(",") if k], args.lag)
    print(markdown(rows))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
