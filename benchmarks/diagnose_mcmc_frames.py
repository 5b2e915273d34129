"""Why some golf frames need the MCMC's whole step budget (docs/uncertainty.md, "The frames that run to max_steps").

The golf sequence of ``bench_mcmc_tracking.py --parts cost`` (SGPLVM, q = 2, 80 frames; ``--sequence walk``: the
102-frame walk of ``--parts walk``) is tracked by MAP,
then the chosen frames are sampled as ``pose_mcmc.track(..., history="map")`` samples them (each frame's own
generator, so a frame gives the same chain as in that run). Per frame: time, steps, the largest τ, the
smallest ESS (τ-based and bulk), the largest R̂, acceptance, the independence proposal's components and the
effective sample size of its last round of importance draws, and the shape of the posterior the chain found,
in the coordinates u the run sampled in - the Laplace whitening, re-whitened by the warm-up's draws with the
default Hamiltonian move (``hmc_metric_steps``; 0 keeps the Laplace whitening) - where a Gaussian posterior
the whitening fits would have identity covariance: the range of the eigenvalues of the draws' covariance, the
distance of their mean from u = 0 (the mode; with the warm-up's metric, the warm-up draws' mean), and the range of
σ²(x) over the draws against σ²(x) at the mode.

Run::

    PYTHONPATH=. python benchmarks/diagnose_mcmc_frames.py --frames 8,14,48,49,51,68
    PYTHONPATH=. python benchmarks/diagnose_mcmc_frames.py --frames 14,49,51 --config '{"proposal_df": 8}'
    PYTHONPATH=. python benchmarks/diagnose_mcmc_frames.py --sequence walk --frames 91
    PYTHONPATH=. python benchmarks/diagnose_mcmc_frames.py --frames 0,63 --laplace
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
from dataclasses import replace

import bench_mcmc_tracking
import numpy as np

from sgprob.inference import map as map_backend
from sgprob.inference import mcmc
from sgprob.inference import pose_mcmc as pm
from sgprob.logdensity import logp_and_grad_batch


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", default="8,14,48,49,51,68", help="comma-separated frames of the sequence")
    parser.add_argument("--config", default="{}", help="JSON overrides of McmcConfig fields")
    parser.add_argument("--sequence", choices=("golf", "walk"), default="golf")
    parser.add_argument("--laplace", action="store_true",
                        help="instead of sampling: the Laplace fit at each frame's MAP point in φ against a Hessian "
                             "from central differences of the analytic gradient, and its eigenvalues near 1")
    args = parser.parse_args(argv)
    frames = [int(f) for f in args.frames.split(",")]
    bundle, obs, truth = bench_mcmc_tracking.golf(80) if args.sequence == "golf" else bench_mcmc_tracking.walk(102)
    config = replace(pm.McmcConfig(**json.loads(args.config)), history="map")
    model, histories, estimates = bench_mcmc_tracking.map_pass(bundle, obs, config, obs.uv.shape[0])
    if args.laplace:
        for t in frames:
            print(t, laplace_check(model, obs, histories[t], estimates[t], t, config))
        return 0
    rngs = mcmc.spawn_generators(np.random.default_rng(0), len(estimates))   # as track(rng=0) spawns them
    x = model.params.slices["x"]
    print("frame   s  steps  tau  ESS bulk  R-hat accept | proposal: t's  ESS | draws in u: cov eigenvalues  |mean|"
          " | sigma2(x): draws (5-95 %)  mode | MPJPE mm")
    for t in frames:
        posterior = map_backend.frame_posterior(model, obs.uv[t], obs.confidence[t], histories[t],
                                                config.variance_weight)
        fs = pm.sample_frame(posterior, estimates[t], model.prior, model.params, config, rngs[t], keep_result=True)
        u = fs.result.samples
        eig = np.linalg.eigvalsh(np.cov(u.T))
        var = model.prior.predict(fs.theta[:, x])[1]
        var_mode = float(model.prior.predict(fs.mode[None, x])[1][0])
        joints = model.skeleton.forward(model.layout.join(fs.theta[:, model.params.slices["G"]],
                                                          fs.theta[:, model.params.slices["y"]]))
        error = np.linalg.norm(joints.mean(axis=0) - truth.joints3d[t], axis=-1).mean() * 1000
        print(f"{t:5d} {fs.runtime_s:4.2f} {fs.n_steps:5d} {fs.tau.max():4.0f} {fs.ess.min():4.0f} "
              f"{fs.ess_bulk.min():4.0f} {fs.rhat.max():6.2f} {fs.acceptance:6.3f}"
              f" | {fs.proposal_components:2d} {fs.proposal_ess:6.1f}"
              f" | {eig.min():5.2f}-{eig.max():5.2f} {np.linalg.norm(u.mean(axis=0)):5.2f}"
              f" | {np.quantile(var, 0.05):.4f}-{np.quantile(var, 0.95):.4f} {var_mode:.4f} | {error:5.1f}", flush=True)
    return 0


def laplace_check(model, obs, history, theta_map, t, config, h: float = 1e-5) -> dict:
    """The Laplace precision of ``pm.laplace`` (finite differences of values) at frame t's MAP point in φ, against
    ``−(∇logp(φ + h e_i) − ∇logp(φ − h e_i)) / 2h`` from the analytic gradient: the relative Frobenius error,
    the eigenvalue range, and how many eigenvalues lie within 2 % of 1 - a cluster inside which the
    eigenvectors, and so the whitened coordinates, are defined only up to a rotation."""
    _, base, phi = bench_mcmc_tracking.frame_density(model, obs, history, theta_map, t, config)
    precision = pm.laplace(base, phi, config.hessian_step)[0]
    steps = h * np.eye(len(phi))
    hessian = -(logp_and_grad_batch(base, phi + steps)[1] - logp_and_grad_batch(base, phi - steps)[1]) / (2 * h)
    hessian = 0.5 * (hessian + hessian.T)
    lam = np.linalg.eigvalsh(precision)
    return {"relative_error": float(np.linalg.norm(precision - hessian) / np.linalg.norm(hessian)),
            "eigenvalues": [float(lam.min()), float(lam.max())], "dim": len(phi),
            "within_2pct_of_1": int(np.sum(np.abs(lam - 1.0) < 0.02))}


if __name__ == "__main__":
    raise SystemExit(main())
