"""Benchmark of the MCMC pose tracker (sgprob.inference.pose_mcmc), see docs/uncertainty.md.

Parts (``--parts``, comma-separated):

- ``cost``: for both histories (``McmcConfig.history``), golf - prior from cmuGolf.bvh frames 80:400 (35 poses, SGPLVM, q = 2), observations simulated
  from frames 82:402 (every 4th, 30 fps) with the paper's golf keypoints (``PAPER_KEYPOINTS["golf"]``: knees,
  ankles, head, hands; σ = 3 px). Per frame: MAP time, sampling time (mode refinement + Laplace + mixture proposal +
  emcee run), steps, max τ, min ESS (τ-based, bulk and tail), R̂, acceptance; plus MPJPE, coverage of the truth by
  the 5-95 % intervals of every joint coordinate and their mean width.
- ``jobs``: the same sequence (first ``--frames`` frames, ``history="map"``, whose frames are independent)
  with n_jobs=1 and n_jobs=2: wall time of the sampling stage and the speed-up; the results must be identical.
- ``walk``: held-out walk - prior from one cycle of 35_01 (AMC frames 0:140, 35 poses), observations of
  trial 35_02 of cmu35WalkJog.mat (30 fps) from the side, the paper's walk keypoints
  (``PAPER_KEYPOINTS["walk"]``): MPJPE, coverage, interval width.
- ``sbc``: simulation-based calibration on the golf prior (single frame, Gaussian root prior, no dynamics)
  with ``--draws`` (>= 200) draws: coverage of nominal 90 % intervals per quantity and pooled, and
  chi-square p-values of the rank histograms (10 bins); for each latent density of ``--latent``
  (``isotropic``: eq. 5's N(0, I); ``training``: N(0, I) times a kernel density on the training latents); and
  the draws whose latent intervals miss the truth, with their R̂ (``latent_misses``).
- ``sbc_reference``: the first ``--draws`` draws of the isotropic sbc part (the same truths), with the posterior
  of the latent computed without a sampler, by quadrature on a grid of x with a Laplace approximation of the rest
  (``grid_marginal``): its coverage and PIT histograms, and with ``--compare`` (an sbc part's JSON) the draws
  where it and the sampler disagree, over the draws both have. About 16 s per draw and core; ``--reference`` (the
  JSON of an earlier run) reuses its per-draw rows instead.
- ``gradient``: the Hamiltonian move's unit of work, the batched value and gradient of one frame's sampled density
  (φ whitened at the mode by the Laplace fit) for ``n_walkers`` points around the mode, at ``GRADIENT_FRAMES`` of
  the golf and walk sequences with the MAP history: median ms per call over ``--repeats`` rounds of 300 calls,
  and the same for each of the posterior's other components at θ(φ). Run it with ``PYTHONPATH`` at a worktree of
  another commit to compare the two (the part uses only the public API).

Run (2 cores)::

    PYTHONPATH=. python benchmarks/bench_mcmc_tracking.py --parts cost,jobs --frames 20 --out mcmc_cost.json
    PYTHONPATH=. python benchmarks/bench_mcmc_tracking.py --parts sbc --draws 200 --jobs 2 --out mcmc_sbc.json
    PYTHONPATH=. python benchmarks/bench_mcmc_tracking.py --parts walk --frames 40 --out mcmc_walk.json
    PYTHONPATH=. python benchmarks/bench_mcmc_tracking.py --parts sbc --latent isotropic \
        --config '{"latent_weight": 0.1, "independence_weight": 0.8}'      # with the latent moves
    PYTHONPATH=. python benchmarks/bench_mcmc_tracking.py --parts sbc_reference --draws 200 --jobs 2 \
        --compare mcmc_sbc.json --out mcmc_sbc_reference.json
    PYTHONPATH=. python benchmarks/bench_mcmc_tracking.py --parts sbc_reference --draws 200 \
        --reference mcmc_sbc_reference.json --compare another_sbc.json --out compared.json
    PYTHONPATH=. python benchmarks/bench_mcmc_tracking.py --parts gradient --out mcmc_gradient.json

The data directory comes from ``$SGPROB_DATA_DIR`` (default ``/work/shared/data/cmu``).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from sgprob.inference import map as map_backend
from sgprob.inference import mcmc
from sgprob.inference import pose_mcmc as pm
from sgprob.inference.convergence import unmixed
from sgprob.logdensity import Reparametrized, logp_and_grad_batch
from sgprob.mocap import read_amc, read_asf, read_bvh, read_gpmat_mat
from sgprob.observations import PAPER_KEYPOINTS, simulate
from sgprob.results import evaluate
from sgprob.tracking import backend_config
from sgprob.training import train_prior


def data_dir() -> Path:
    return Path(os.environ.get("SGPROB_DATA_DIR", "/work/shared/data/cmu"))


def golf(frames: int):
    motion = read_bvh(data_dir() / "golf" / "cmuGolf.bvh")
    bundle = train_prior(motion, 80, 400, 35, kind="sgplvm", latent_dim=2, rng=0)
    obs, truth = simulate(motion, PAPER_KEYPOINTS["golf"], start=82, stop=402, step=4, layout=bundle.layout, rng=1)
    return bundle, _first(obs, frames), _first_truth(truth, frames)


def walk(frames: int):
    skel = read_asf(data_dir() / "35" / "35.asf")
    train = read_amc(data_dir() / "35" / "35_01.amc", skel)
    bundle = train_prior(train, 0, 140, 35, kind="sgplvm", latent_dim=2, rng=0)
    test = read_gpmat_mat(data_dir() / "35" / "cmu35WalkJog.mat", skel, trial="35_02")
    obs, truth = simulate(test, PAPER_KEYPOINTS["walk"], camera="side", step=1, layout=bundle.layout, rng=1)
    return bundle, _first(obs, frames), _first_truth(truth, frames)


def _first(obs, n):
    return type(obs)(obs.fps, obs.image_size, obs.camera, obs.keypoints, obs.uv[:n], obs.confidence[:n], obs.init)


def _first_truth(truth, n):
    return type(truth)(truth.joint_names, truth.joints3d[:n], truth.root[:n], truth.backend, truth.prior,
                       pose=None if truth.pose is None else truth.pose[:n])


def summarise(result, truth) -> dict:
    ex = result.extras
    m = evaluate(truth, result)
    map_err = np.linalg.norm(ex["map_joints3d"] - truth.joints3d, axis=-1).mean() * 1000
    sampling = result.runtime_s - ex["map_runtime_s"]
    return {
        "frames": int(result.n_frames),
        "mpjpe_mm_posterior_mean": m["mpjpe_mm"],
        "mpjpe_mm_map": float(map_err),
        "coverage_90": m["coverage_90"],
        "mean_interval_width_mm": m["mean_interval_width_mm"],
        "map_s_per_frame": float(np.mean(ex["map_runtime_s"])),
        "sampling_s_per_frame": {"mean": float(sampling.mean()), "median": float(np.median(sampling)),
                                 "max": float(sampling.max())},
        # Which frames miss the target's 2 s, slowest first, with their steps: (frame, s, steps).
        "frames_over_2s": [(int(t), round(float(sampling[t]), 2), int(ex["n_steps"][t]))
                           for t in np.argsort(-sampling) if sampling[t] > 2.0],
        # The target, frame by frame: >= 200 effective samples in <= 2 s. The samples counted by the
        # bulk ESS, which compares the walkers (the τ-based "ess" is optimistic on chains shorter than 50 τ);
        # "_tau_ess" is the count of the earlier docs rows, "_tail" also asks it of the tail ESS.
        "frames_meeting_target": int(np.sum((sampling <= 2.0) & (ex["ess_bulk"] >= 200))),
        "frames_meeting_target_tau_ess": int(np.sum((sampling <= 2.0) & (ex["ess"] >= 200))),
        "frames_meeting_target_tail": int(np.sum((sampling <= 2.0) & (ex["ess_bulk"] >= 200)
                                                 & (ex["ess_tail"] >= 200))),
        "steps": {"median": float(np.median(ex["n_steps"])), "max": int(ex["n_steps"].max())},
        "converged_fraction": float(np.mean(ex["converged"])),
        "autocorr_time_max": {"median": float(np.median(ex["autocorr_time"])), "max": float(ex["autocorr_time"].max())},
        "ess_min": {"median": float(np.median(ex["ess"])), "min": float(ex["ess"].min())},
        "ess_bulk_min": {"median": float(np.median(ex["ess_bulk"])), "min": float(ex["ess_bulk"].min())},
        "ess_tail_min": {"median": float(np.median(ex["ess_tail"])), "min": float(ex["ess_tail"].min())},
        "rhat_max": {"median": float(np.median(ex["rhat"])), "max": float(ex["rhat"].max()),
                     "frames_above_1.1": int(unmixed(ex["rhat"]).sum())},
        "ess_bulk_of_converged_frames_min": float(ex["ess_bulk"][ex["converged"]].min()) if ex["converged"].any()
        else None,
        "acceptance": {"median": float(np.median(ex["acceptance"])), "min": float(ex["acceptance"].min())},
    }


def part_cost(args) -> dict:
    bundle, obs, truth = golf(args.frames)
    out = {}
    for history in ("gaussian", "map"):
        started = time.perf_counter()
        result = pm.track(bundle, obs, rng=0, n_jobs=1, config=replace(args.mcmc, history=history))
        out[history] = summarise(result, truth)
        out[history]["wall_s"] = time.perf_counter() - started
    return out


def part_jobs(args) -> dict:
    bundle, obs, _ = golf(args.frames)
    walls = {}
    results = {}
    for n in (1, 2):
        started = time.perf_counter()
        results[n] = pm.track(bundle, obs, rng=0, n_jobs=n, config=replace(args.mcmc, history="map"))
        walls[n] = time.perf_counter() - started
    map_total = float(np.sum(results[1].extras["map_runtime_s"]))
    s1, s2 = walls[1] - map_total, walls[2] - map_total
    return {"frames": args.frames, "wall_s": walls, "map_pass_s": map_total, "sampling_wall_s": {1: s1, 2: s2},
            "sampling_speedup": s1 / s2,
            "identical": bool(np.array_equal(results[1].joints3d, results[2].joints3d))}


def part_walk(args) -> dict:
    bundle, obs, truth = walk(args.frames)
    return {history: summarise(pm.track(bundle, obs, rng=0, n_jobs=args.jobs, config=replace(args.mcmc, history=history)),
                               truth) for history in ("gaussian", "map")}


def map_pass(bundle, obs, config: pm.McmcConfig, frames: int):
    """The MAP tracker over the first ``frames`` frames: ``(model, histories, estimates)``, the history each frame
    was conditioned on and its MAP θ - what ``pm.track(..., history="map")`` samples each frame around."""
    state = map_backend.init(bundle, obs, config=config.map_config)
    histories, estimates = [], []
    for t in range(frames):
        histories.append(state.history)
        state = map_backend.step(state, obs.uv[t], obs.confidence[t])
        estimates.append(state.estimate.theta)
    return state.model, histories, estimates


def frame_density(model, obs, history, theta_map, t: int, config: pm.McmcConfig):
    """``(posterior, base, phi)``: frame t's posterior conditioned on ``history``, its density over φ = [G, δ, x]
    (``pm.delta_density``, what the sampler samples) and the MAP point ``theta_map`` in φ."""
    posterior = map_backend.frame_posterior(model, obs.uv[t], obs.confidence[t], history, config.variance_weight)
    base = pm.delta_density(posterior, model.prior, model.params)
    return posterior, base, base.to_u(theta_map)


GRADIENT_FRAMES = {"golf": (10, 63), "walk": (30, 91)}


def part_gradient(args) -> dict:
    config = replace(args.mcmc, history="map")
    out = {}

    def median_ms(density, points):
        rounds = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            for _ in range(300):
                logp_and_grad_batch(density, points)
            rounds.append((time.perf_counter() - started) / 300 * 1e3)
        return float(np.median(rounds))

    for name, frames in GRADIENT_FRAMES.items():
        bundle, obs, _ = golf(80) if name == "golf" else walk(102)
        model, histories, estimates = map_pass(bundle, obs, config, max(frames) + 1)
        for t in frames:
            posterior, base, phi = frame_density(model, obs, histories[t], estimates[t], t, config)
            white = Reparametrized.affine(base, phi, pm.laplace(base, phi, config.hessian_step)[1])
            u = np.random.default_rng(t).standard_normal((config.n_walkers, white.dim))
            theta = base.to_theta(white.to_theta(u))
            row = {"whitened_density_ms": median_ms(white, u)}
            for component in posterior.components:
                row[type(component).__name__ + "_ms"] = median_ms(component, theta)
            out[f"{name}_{t}"] = row
    return out


SBC_JOINTS = ["Head_end", "LeftHand", "RightFoot"]


def sbc_prior():
    """The golf SGPLVM (q = 2) whose own model the sbc parts draw from."""
    motion = read_bvh(data_dir() / "golf" / "cmuGolf.bvh")
    return train_prior(motion, 80, 400, 35, kind="sgplvm", latent_dim=2, rng=0)


def part_sbc(args) -> dict:
    bundle = sbc_prior()
    out = {}
    for latent in args.latent.split(","):
        started = time.perf_counter()
        cal = pm.calibrate(bundle, PAPER_KEYPOINTS["golf"], args.draws, rng=0, joints=SBC_JOINTS,
                           n_jobs=args.jobs, latent=latent, config=args.mcmc)
        p = cal.rank_pvalues(bins=10)
        out[latent] = {"draws": args.draws, "wall_s": time.perf_counter() - started,
                       "coverage_90": dict(zip(cal.names, cal.coverage().round(3).tolist())),
                       "coverage_90_pooled": float(cal.inside.mean()),
                       "rank_chi2_p": dict(zip(cal.names, p.round(4).tolist())),
                       # τ (so the τ-based ESS) is undefined (NaN) on a draw where some walker never moved.
                       "min_rank_p": float(p.min()), "ess_min": float(np.nanmin(cal.ess)),
                       "ess_undefined_draws": int(np.isnan(cal.ess).sum()),
                       "ess_bulk_min": float(np.nanmin(cal.ess_bulk)), "rhat_max": float(np.nanmax(cal.rhat)),
                       # Does poor mixing show in the calibration? Pooled coverage of the draws whose walkers
                       # agree (R̂ <= 1.1) and of the others.
                       "coverage_90_pooled_by_rhat": {
                           name: {"draws": int(sel.sum()),
                                  "coverage_90_pooled": float(cal.inside[sel].mean()) if sel.any() else None}
                           for name, sel in (("rhat<=1.1", ~unmixed(cal.rhat)), ("rhat>1.1", unmixed(cal.rhat)))},
                       # Which draws' latent intervals miss the truth, and did their walkers agree?
                       "latent_misses": latent_misses(cal),
                       "sampling_s_per_draw": float(cal.runtime_s.mean()),
                       "converged_fraction": float(cal.converged.mean()),
                       # Acceptance and latent coverage near / away from the training latents (σ²(x) of the truth).
                       "by_truth_variance": {
                           name: {"draws": int(sel.sum()),
                                  "median_acceptance": float(np.median(cal.acceptance[sel])) if sel.any() else None,
                                  "converged_fraction": float(cal.converged[sel].mean()) if sel.any() else None}
                           for name, sel in (("sigma2<0.01", cal.truth_variance < 0.01),
                                             ("sigma2>=0.01", cal.truth_variance >= 0.01))}}
    return out


def latent_misses(cal) -> dict:
    """The draws whose 90 % interval misses the truth's latent coordinate: per coordinate, ``[draw, R̂]`` pairs,
    and how many of them have R̂ > 1.1 (walkers in different latent modes) against the 10 % expected misses."""
    out = {}
    for k, name in enumerate(cal.names):
        if not name.startswith("x["):
            continue
        missed = np.flatnonzero(~cal.inside[:, k])
        out[name] = {"draws": [[int(i), round(float(cal.rhat[i]), 3)] for i in missed],
                     "unmixed": int(np.sum(unmixed(cal.rhat[missed]))), "expected": round(0.1 * len(cal.inside), 1)}
    return out


def part_sbc_reference(args) -> dict:
    """The latent's posterior of the isotropic sbc draws without a sampler (:func:`grid_marginal`), its
    coverage, and the draws where it and the sampler's intervals disagree (``--compare``: an sbc part's JSON)."""
    started = time.perf_counter()
    if args.reference:
        # The per-draw rows of an earlier run of this part: compare another sampler run without recomputing them.
        rows = json.loads(Path(args.reference).read_text())["sbc_reference"]["per_draw"][:args.draws]
        if len(rows) < args.draws:
            raise SystemExit(f"{args.reference} has {len(rows)} draws, fewer than --draws {args.draws}")
    else:
        setup = pm.calibration_setup(sbc_prior(), PAPER_KEYPOINTS["golf"], joints=SBC_JOINTS,
                                     latent="isotropic")
        # The seed of part_sbc's calibrate(..., rng=0): draw i here is its draw i.
        rows = [{"draw": i, **row} for i, row in enumerate(
            mcmc.map_frames(_reference_draw, [setup] * args.draws, n_jobs=args.jobs, seed=np.random.default_rng(0)))]
    inside = np.array([r["inside"] for r in rows])
    out = {"draws": args.draws, "wall_s": time.perf_counter() - started, "rows_from": args.reference,
           "coverage_90": dict(zip(("x[0]", "x[1]"), inside.mean(axis=0).round(3).tolist())),
           # The truth's quantile under the posterior (PIT) is uniform when the posterior is calibrated.
           "pit_histogram": {f"x[{k}]": uniformity([r["pit"][k] for r in rows]) for k in range(2)},
           "truth_variance_rank_histogram": uniformity([r["variance_rank"] for r in rows]),
           "unconverged_grid_points": int(sum(r["unconverged"] for r in rows)), "per_draw": rows}
    if args.compare:
        sampler = json.loads(Path(args.compare).read_text())["sbc"]["isotropic"]
        n = min(args.draws, sampler["draws"])
        out["compared"] = {"draws": n, "reference_coverage_90": inside[:n].mean(axis=0).round(3).tolist(),
                           "sampler_coverage_90": [sampler["coverage_90"][f"x[{k}]"] for k in range(2)]}
        for k in range(2):
            misses = {d: rhat for d, rhat in sampler["latent_misses"][f"x[{k}]"]["draws"] if d < n}
            out["compared"][f"x[{k}]"] = {
                "sampler_misses_reference_covers": [[d, r] for d, r in misses.items() if inside[d, k]],
                "reference_misses_sampler_covers": [int(d) for d in np.flatnonzero(~inside[:n, k]) if d not in misses],
                "both_miss": [int(d) for d in np.flatnonzero(~inside[:n, k]) if d in misses]}
    return out


def uniformity(values, bins: int = 10) -> dict:
    """Histogram of values in [0, 1] over ``bins`` equal bins and its chi-square p-value against the uniform."""
    counts, p = pm.uniform_histogram(values, bins)
    return {"counts": counts.tolist(), "chi2_p": round(p, 4)}


def _reference_draw(setup, rng) -> dict:
    truth, posterior = pm.calibration_problem(setup, rng)
    started = time.perf_counter()
    return {**grid_marginal(posterior, setup, truth), "wall_s": round(time.perf_counter() - started, 1)}


def grid_marginal(posterior, setup, truth, coarse: int = 15, fine: int = 31, span: float = 3.5,
                  nats: float = 12.0) -> dict:
    """The posterior of a 2-D latent by quadrature on a grid, no sampler: at every grid x, the maximum of the
    φ-posterior (:func:`pose_mcmc.delta_density`) over the rest, (G, δ), plus the Laplace log-determinant of
    that block, ``log p(x | obs) ≈ max log p(G, δ, x | obs) − ½ ln det(−H)``. A coarse grid over
    [−span, span]² finds where the mass is (within ``nats`` of the best point); a fine grid over that box, its
    maxima started from the nearest coarse point's, gives the marginal. Returns the truth's quantile (PIT) per
    coordinate, the 5-95 % interval and whether it covers the truth, the mass where σ²(x) is below the truth's,
    and how many fine points did not converge (gradient > 1e-3)."""
    prior, params = setup.prior, setup.params
    base = pm.delta_density(posterior, prior, params)
    xs = params.slices["x"]
    rest = np.ones(base.dim, bool)
    rest[xs] = False
    # The start of the coarse grid's searches: the root prior's centre and δ = 0, the pose f(x).
    z_prior = params.pack(G=setup.root, y=np.zeros(prior.pose_dim), x=np.zeros(prior.latent_dim))[rest]
    axis = np.linspace(-span, span, coarse)
    X_coarse = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    Z_coarse, log_mass, _ = _conditional_laplace(base, rest, xs, X_coarse, np.tile(z_prior, (len(X_coarse), 1)))
    keep = (log_mass > np.nanmax(log_mass) - nats).reshape(coarse, coarse)
    ia, ib = np.nonzero(keep)
    step = axis[1] - axis[0]
    grids = [np.linspace(axis[idx.min()] - step, axis[idx.max()] + step, fine) for idx in (ia, ib)]
    X = np.stack(np.meshgrid(*grids, indexing="ij"), -1).reshape(-1, 2)
    nearest = np.argmin(((X[:, None, :] - X_coarse[None]) ** 2).sum(-1), axis=1)
    _, log_mass, grad_max = _conditional_laplace(base, rest, xs, X, Z_coarse[nearest])
    w = np.exp(log_mass - np.nanmax(log_mass))
    w[~np.isfinite(w)] = 0.0
    w = (w / w.sum()).reshape(fine, fine)
    x_true = truth[xs]
    out = {"x_true": x_true.round(3).tolist(), "pit": [], "interval": [], "inside": []}
    for k, grid in enumerate(grids):
        d = grid[1] - grid[0]
        edges = np.concatenate([[grid[0] - d / 2], grid + d / 2])     # each point the centre of its cell
        cdf = np.concatenate([[0.0], np.cumsum(w.sum(axis=1 - k))])
        lo, hi = np.interp([0.05, 0.95], cdf, edges)
        out["pit"].append(round(float(np.interp(x_true[k], edges, cdf)), 4))
        out["interval"].append([round(float(lo), 3), round(float(hi), 3)])
        out["inside"].append(bool(lo <= x_true[k] <= hi))
    variance = prior.predict(X)[1].reshape(fine, fine)
    out["variance_rank"] = round(float(w[variance < prior.predict(x_true)[1]].sum()), 4)
    out["unconverged"] = int(np.sum(grad_max > 1e-3))
    return out


def _conditional_laplace(base, rest, xs, X, Z, iterations: int = 40, h: float = 1e-5):
    """For every row of the latents ``X (B, 2)``: damped Newton from ``Z (B, n)`` on the φ-posterior over the
    other coordinates, all rows at once, each row stopping when its gradient is below 1e-6 (Hessians by central
    differences of the batched gradient). Returns the maxima ``Z``, ``max − ½ ln det(−H)`` and the final
    gradient norms (max abs)."""
    B, n = Z.shape
    Z = Z.copy()

    def value_grad(rows_x, rows_z):
        phi = np.empty((len(rows_z), base.dim))
        phi[:, rest], phi[:, xs] = rows_z, rows_x
        value, grad = [], []
        for a in range(0, len(phi), 20000):
            v, g = base.logp_and_grad_batch(phi[a:a + 20000])
            value.append(v)
            grad.append(g[:, rest])
        return np.concatenate(value), np.concatenate(grad)

    def precision(rows_x, rows_z):
        eye = np.eye(n) * h
        rx = np.repeat(rows_x, n, axis=0)
        plus = value_grad(rx, (rows_z[:, None, :] + eye).reshape(-1, n))[1].reshape(-1, n, n)
        minus = value_grad(rx, (rows_z[:, None, :] - eye).reshape(-1, n))[1].reshape(-1, n, n)
        H = (plus - minus) / (2 * h)
        return -0.5 * (H + np.swapaxes(H, 1, 2))

    value, grad = value_grad(X, Z)
    damping = np.full(B, 1e-3)
    for _ in range(iterations):
        active = np.flatnonzero(np.abs(grad).max(axis=1) > 1e-6)
        if not len(active):
            break
        lam, vec = np.linalg.eigh(precision(X[active], Z[active]))
        lam = np.maximum(lam, 0) + damping[active, None] * np.maximum(1.0, np.abs(lam).max(axis=1, keepdims=True))
        step = np.einsum("bij,bj->bi", vec, np.einsum("bji,bj->bi", vec, grad[active]) / lam)
        v_new, g_new = value_grad(X[active], Z[active] + step)
        better = np.isfinite(v_new) & (v_new >= value[active] - 1e-10)
        take = active[better]
        Z[take], value[take], grad[take] = Z[take] + step[better], v_new[better], g_new[better]
        damping[active] = np.where(better, np.maximum(damping[active] / 10, 1e-12), damping[active] * 10)
    sign, logdet = np.linalg.slogdet(precision(X, Z))
    return Z, np.where(sign > 0, value - 0.5 * logdet, np.nan), np.abs(grad).max(axis=1)


PARTS = {"cost": part_cost, "jobs": part_jobs, "walk": part_walk, "sbc": part_sbc,
         "sbc_reference": part_sbc_reference, "gradient": part_gradient}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--parts", default="cost,jobs,walk,sbc")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--draws", type=int, default=200)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7, help="gradient: rounds of timing per density")
    parser.add_argument("--latent", default="isotropic,training",
                        help="latent densities of the sbc part (pose_mcmc.calibrate's latent)")
    parser.add_argument("--out", default="bench_mcmc_tracking.json")
    parser.add_argument("--config", default="{}", help="JSON overrides of McmcConfig fields (every part)")
    parser.add_argument("--compare", help="sbc_reference: the JSON of an isotropic sbc part run (its first draws are "
                                          "compared)")
    parser.add_argument("--reference", help="sbc_reference: take the per-draw rows from this JSON of an earlier "
                                            "sbc_reference run instead of computing them")
    args = parser.parse_args()
    args.mcmc = backend_config("mcmc", args.config)
    report = {"config": json.loads(args.config)}
    for name in args.parts.split(","):
        report[name] = PARTS[name](args)
        print(name, json.dumps(report[name], indent=1), flush=True)
    Path(args.out).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
