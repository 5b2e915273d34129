"""Training time of sgprob's SGPLVM against GPy's GPLVM on the same poses and latent dimension.

GPy is not a dependency of sgprob: it lives in its own virtual environment (default
/work/gpyvenv, override with ``--gpy-python``; create it with
``python3 -m venv /work/gpyvenv && /work/gpyvenv/bin/pip install GPy numpy scipy``). This script
runs under sgprob's environment, writes the training poses to a temporary .npy, and times
``GPy.models.GPLVM(Y, q)`` (RBF + Gaussian noise, PCA initialisation, L-BFGS-B) in a
subprocess twice: with GPy's default budget (``optimize()``, max_iters=1000) and with the same
budget as sgprob's parameter fit (``SGPLVM.fit`` maxiter, 100). Timings are wall time of the fit
only, medians of ``--repeats`` runs, one BLAS thread each.

Run: ``PYTHONPATH=. python benchmarks/gpy_compare.py [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_prior import golf_data, walk_data

from sgprob.models import SGPLVM

GPY_SCRIPT = r"""
import json, sys, time, warnings
import numpy as np
warnings.filterwarnings("ignore")
import GPy
Y = np.load(sys.argv[1]); q = int(sys.argv[2]); repeats = int(sys.argv[3]); iters = int(sys.argv[4])
times, lls = [], []
for _ in range(repeats):
    t = time.perf_counter()
    m = GPy.models.GPLVM(Y, q, kernel=GPy.kern.RBF(q))
    m.optimize("lbfgsb", max_iters=iters)
    times.append(time.perf_counter() - t)
    lls.append(float(m.log_likelihood()))
print(json.dumps({"times": times, "ll": lls, "lengthscale": float(m.kern.lengthscale[0])}))
"""


def gpy_times(python, Y, q, repeats, iters):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "Y.npy"
        np.save(path, Y)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
                   MKL_NUM_THREADS="1")
        out = subprocess.run([python, "-c", GPY_SCRIPT, str(path), str(q), str(repeats),
                              str(iters)], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gpy-python", default="/work/gpyvenv/bin/python")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if not Path(args.gpy_python).exists():
        sys.exit(f"gpy_compare: no GPy interpreter at {args.gpy_python} (see the docstring)")
    sets = {"golf": golf_data()[0], "walk": walk_data()[0]}
    budget = SGPLVM.fit.__kwdefaults__["maxiter"]
    print(f"| data | N x D | q | sgprob SGPLVM (s) | GPy GPLVM, 1000 it (s) | speed-up | "
          f"GPy GPLVM, {budget} it (s) | speed-up |")
    print("|---|---|---|---|---|---|---|---|")
    for name, Y in sets.items():
        for q in (2, 3):
            ours = []
            for _ in range(args.repeats):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    t = time.perf_counter()
                    SGPLVM().fit(Y, latent_dim=q)
                    ours.append(time.perf_counter() - t)
            a = np.median(ours)
            full = np.median(gpy_times(args.gpy_python, Y, q, args.repeats, 1000)["times"])
            same = np.median(gpy_times(args.gpy_python, Y, q, args.repeats, budget)["times"])
            print(f"| {name} | {Y.shape[0]} x {Y.shape[1]} | {q} | {a:.2f} | {full:.2f} | "
                  f"{full / a:.1f}x | {same:.2f} | {same / a:.1f}x |", flush=True)


if __name__ == "__main__":
    main()
