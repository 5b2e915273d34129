"""Where a MAP track goes wrong: search failure or a wrong optimum? (docs/tracking.md, "Why the downswing fails").

For each frame of a range, the frame posterior the tracker maximised (conditioned on its own previous two
estimates) is evaluated at the truth (true G and y, x = ``infer_latent(y)``) term by term, and the local
search is started at the truth. If that search ends where the tracker ended, the search did not fail: the
optimum near the truth is the tracker's. The dynamics term is split into the root's translation, the
root's rotation and the pose angles, and also evaluated with the true previous frames as its history.

Run::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/diagnose_map_frames.py --scenario golf-offset --frames 44:61
    python benchmarks/diagnose_map_frames.py --config '{"damping_G": [0.5, 1.0]}'
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import sys

import bench_tracking
import numpy as np

from sgprob.inference import map as map_backend
from sgprob.observations import simulate
from sgprob.tracking import backend_config


def _dynamics_parts(dynamics, theta) -> tuple[float, float, float]:
    values = dynamics.channel_logp(theta)
    return tuple(float(np.sum(values[part])) for part in (slice(0, 3), slice(3, 6), slice(6, None)))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="golf-offset", help="a golf-* or walk-* scenario of bench_tracking")
    parser.add_argument("--prior", default="sgplvm", choices=[p for p in bench_tracking.PRIORS if p != "none"])
    parser.add_argument("--frames", default="44:61", help="start:stop of the frames to examine")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", default="{}", help="JSON overrides of MapConfig fields")
    parser.add_argument("--active-set", type=int, default=None,
                        help="active points of the SGPLVM (default: every training pose, as sgprob train)")
    args = parser.parse_args(argv)
    start, stop = (int(v) for v in args.frames.split(":"))
    config = backend_config("map", args.config)
    scenarios = (bench_tracking.golf_scenarios([args.prior], args.active_set) if args.scenario.startswith("golf")
                 else bench_tracking.walk_scenarios([args.prior], active_set=args.active_set))
    found = [s for s in scenarios if s[0] == args.scenario]
    if not found:
        parser.error(f"unknown scenario {args.scenario!r}")
    _, bundles, motion, keypoints, view, frames = found[0]
    idx = np.arange(motion.n_frames)[slice(frames["start"], frames["stop"], frames["step"])]
    obs, truth = simulate(motion, keypoints, camera=bench_tracking.make_camera(motion, view, idx), noise=3.0,
                          rng=args.seed, **frames)
    bundle = bundles[args.prior]
    G_true, y_true = bundle.layout.split(motion.channels[idx])
    state = map_backend.init(bundle, obs, config=config)
    model, sl = state.model, state.model.params.slices

    def true_theta(t):
        theta = np.zeros(model.params.size)
        theta[sl["G"]], theta[sl["y"]] = G_true[t], y_true[t]
        theta[sl["x"]] = model.prior.infer_latent(y_true[t])
        return theta

    def error_mm(theta, t):
        channels = bundle.layout.join(theta[None, sl["G"]], theta[None, sl["y"]])
        return 1000 * float(np.linalg.norm(bundle.skeleton.forward(channels)[0] - truth.joints3d[t], axis=-1).mean())

    print("frame | track: logp, mm | truth: logp (image, prior, dynamics) | search from truth: logp, mm | "
          "dynamics at truth (root translation, root rotation, pose); with the true history")
    for t in range(min(stop, obs.uv.shape[0])):
        history = state.history
        state = map_backend.step(state, obs.uv[t], obs.confidence[t])
        if t < max(start, 2):
            continue
        posterior = map_backend.frame_posterior(model, obs.uv[t], obs.confidence[t], history=history[-2:])
        theta = true_theta(t)
        searched, searched_logp, _ = map_backend._local_search(model, posterior, theta)
        true_history = map_backend.frame_posterior(model, obs.uv[t], obs.confidence[t],
                                                   history=(true_theta(t - 2), true_theta(t - 1)))
        terms = [c.logp(theta) for c in posterior.components]
        print(f"{t} | {state.estimate.log_posterior:.1f}, {error_mm(state.estimate.theta, t):.0f} | "
              f"{sum(terms):.1f} ({', '.join(f'{v:.1f}' for v in terms)}) | "
              f"{searched_logp:.1f}, {error_mm(searched, t):.0f} | "
              f"{', '.join(f'{v:.0f}' for v in _dynamics_parts(posterior.components[-1], theta))}; "
              f"{', '.join(f'{v:.0f}' for v in _dynamics_parts(true_history.components[-1], theta))} | "
              f"root rotation error {np.round(state.estimate.theta[sl['G']][3:] - G_true[t][3:], 2).tolist()} rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
