"""Benchmarks of the inference core: MCMC cost per effective sample, particle-filter throughput, a large SBC run.

    PYTHONPATH=. python benchmarks/bench_samplers.py            # everything (~10 min on 2 cores)
    PYTHONPATH=. python benchmarks/bench_samplers.py --quick    # smaller sizes, ~2 min
    PYTHONPATH=. python benchmarks/bench_samplers.py --only mcmc|pf|sbc

Prints tables and the machine it ran on; numbers are wall-clock seconds.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import emcee
import filterpy
import numpy as np
import scipy
from scipy import stats

from sgprob.inference import mcmc
from sgprob.inference import particle as pf
from sgprob.logdensity import GaussianLogDensity


def machine_info() -> str:
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(line.split(":", 1)[1].strip() for line in fh if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{platform.platform()} | {cpu} | {os.cpu_count()} cores | Python {platform.python_version()} | "
            f"numpy {np.__version__} scipy {scipy.__version__} emcee {emcee.__version__} "
            f"filterpy {filterpy.__version__}")


def correlated_gaussian(n: int, seed: int, cond: float = 1e3) -> GaussianLogDensity:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    cov = q @ np.diag(np.logspace(-1, np.log10(cond) - 1, n)) @ q.T
    return GaussianLogDensity(rng.standard_normal(n), cov)


def bench_mcmc(dims) -> None:
    print("\n## MCMC (emcee, default DEMove, stop at 50 tau with tau stable to 1 %) on correlated Gaussians "
          "(condition number 1e3)")
    print(f"{'n':>4} {'walkers':>7} {'steps':>7} {'max tau':>8} {'min ESS':>8} {'bulk':>6} {'R-hat':>6} {'accept':>6} "
          f"{'max |z|':>7} {'wall s':>7} {'ms / eff. sample':>16}")
    for n in dims:
        target = correlated_gaussian(n, seed=n)
        t0 = time.perf_counter()
        res = mcmc.sample(target, target.mean, scale=1e-3, rng=0, min_steps=500, max_steps=100_000)
        wall = time.perf_counter() - t0
        z = np.abs(res.mean() - target.mean) / res.mcse()
        print(f"{n:>4} {res.state.n_walkers:>7} {res.n_steps:>7} {res.tau.max():>8.1f} {res.ess.min():>8.0f} "
              f"{res.ess_bulk.min():>6.0f} {res.rhat.max():>6.3f} {res.acceptance_fraction.mean():>6.2f} {z.max():>7.2f} {wall:>7.1f} "
              f"{1e3 * wall / res.ess.min():>16.2f}{'' if res.converged else '  (not converged)'}")


class ToyTracker:
    """A 60-D second-order random walk observed through a random linear map to 30 'pixel' coordinates."""

    def __init__(self, dim=60, n_obs=30, seed=0):
        rng = np.random.default_rng(seed)
        self.A = rng.standard_normal((n_obs, dim)) / np.sqrt(dim)
        self.q, self.r = 0.02, 0.1
        x_prev = np.zeros(dim)
        x = x_prev + 0.01
        self.zs = []
        for _ in range(60):
            x, x_prev = 2 * x - x_prev + self.q * rng.standard_normal(dim), x
            self.zs.append(self.A @ x + self.r * rng.standard_normal(n_obs))

    def propose(self, cur, prev, rng):
        prev = cur if prev is None else prev
        return 2 * cur - prev + self.q * rng.standard_normal(cur.shape)

    def log_weights(self, n_frames):
        def make(z):
            return lambda x: -0.5 * np.sum((x @ self.A.T - z) ** 2, axis=1) / self.r**2
        return [make(z) for z in self.zs[:n_frames]]


def bench_pf(particle_counts, n_frames=30) -> None:
    print(f"\n## Particle filter throughput: 60-D state, 30-D observations, {n_frames} frames, systematic resampling")
    print(f"{'particles':>9} {'frames/s':>9} {'ms/frame':>9} {'resample ms':>11} {'mean ESS':>9} {'resampled':>9}")
    model = ToyTracker()
    for n in particle_counts:
        rng = np.random.default_rng(1)
        state = pf.init(0.01 * rng.standard_normal((n, 60)), previous=np.zeros((n, 60)))
        t0 = time.perf_counter()
        res = pf.run(state, model.propose, model.log_weights(n_frames), rng)
        wall = time.perf_counter() - t0
        w = np.random.default_rng(2).random(n)
        t1 = time.perf_counter()
        for s in range(10):
            pf.resample(w, "systematic", s)
        resample_ms = 1e3 * (time.perf_counter() - t1) / 10
        print(f"{n:>9} {n_frames / wall:>9.1f} {1e3 * wall / n_frames:>9.2f} {resample_ms:>11.2f} "
              f"{res.ess.mean():>9.1f} {res.resampled.mean():>9.2f}")


class ConjugatePosterior:
    """θ ~ N(μ0, Σ0), y_1..m ~ N(θ, Σ): the unnormalised posterior prior × likelihood, and its MAP point."""

    def __init__(self, prior: GaussianLogDensity, lik_cov: np.ndarray, ys: np.ndarray):
        self.dim = prior.dim
        self.prior = prior
        self.lik_prec = np.linalg.inv(lik_cov)
        self.ys = ys
        prior_prec = np.linalg.inv(prior.cov)
        prec = prior_prec + len(ys) * self.lik_prec
        self.map_point = np.linalg.solve(prec, prior_prec @ prior.mean + self.lik_prec @ ys.sum(0))

    def logp_batch(self, th):
        d = self.ys[None, :, :] - th[:, None, :]
        return self.prior.logp_batch(th) - 0.5 * np.einsum("bmi,ij,bmj->b", d, self.lik_prec, d)

    def logp(self, th):
        return float(self.logp_batch(np.asarray(th, float)[None])[0])


SBC_DIM, SBC_M, SBC_DRAWS = 4, 3, 19
SBC_PRIOR = correlated_gaussian(SBC_DIM, seed=99, cond=10.0)
SBC_LIK_COV = correlated_gaussian(SBC_DIM, seed=98, cond=10.0).cov


def _sbc_rep(_, rng):
    truth = SBC_PRIOR.sample(1, rng)[0]
    ys = truth + rng.standard_normal((SBC_M, SBC_DIM)) @ np.linalg.cholesky(SBC_LIK_COV).T
    post = ConjugatePosterior(SBC_PRIOR, SBC_LIK_COV, ys)
    res = mcmc.sample(post, post.map_point, scale=1e-3, rng=rng, min_steps=300, max_steps=50_000)
    lo, hi = np.quantile(res.samples, [0.05, 0.95], axis=0)
    draws = res.samples[rng.choice(len(res.samples), SBC_DRAWS, replace=False)]
    return (lo < truth) & (truth < hi), (draws < truth).sum(axis=0), res.n_steps, res.converged


def bench_sbc(n_reps) -> None:
    print(f"\n## SBC: {SBC_DIM}-D conjugate Gaussian, {n_reps} replications, default stopping rule, "
          f"{SBC_DRAWS} draws per rank")
    t0 = time.perf_counter()
    out = mcmc.map_frames(_sbc_rep, range(n_reps), n_jobs=None, seed=2024)
    wall = time.perf_counter() - t0
    inside = np.array([o[0] for o in out])
    ranks = np.array([o[1] for o in out])
    steps = np.array([o[2] for o in out])
    print(f"{'dim':>4} {'90% coverage':>12} {'rank chi2 p':>11}")
    for d in range(SBC_DIM):
        p = stats.chisquare(np.bincount(ranks[:, d] // 2, minlength=10)).pvalue
        print(f"{d:>4} {inside[:, d].mean():>12.3f} {p:>11.3f}")
    se = np.sqrt(0.9 * 0.1 / inside.size)
    print(f" all {inside.mean():>12.3f}   (binomial s.e. {se:.3f}); steps per run median {np.median(steps):.0f}, "
          f"converged {np.mean([o[3] for o in out]):.2f}; wall {wall:.0f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes")
    ap.add_argument("--only", choices=["mcmc", "pf", "sbc"])
    ap.add_argument("--sbc-reps", type=int, default=None)
    args = ap.parse_args()
    print("# sgprob inference benchmarks")
    print(machine_info())
    if args.only in (None, "mcmc"):
        bench_mcmc([10, 30] if args.quick else [10, 30, 60])
    if args.only in (None, "pf"):
        bench_pf([100, 1000] if args.quick else [100, 1000, 10000])
    if args.only in (None, "sbc"):
        bench_sbc(args.sbc_reps or (100 if args.quick else 400))


if __name__ == "__main__":
    main()
