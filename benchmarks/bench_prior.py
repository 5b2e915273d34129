"""Pose-prior benchmarks: held-out reconstruction, latent interpolation, ablation, training time.

Data (``$SGPROB_DATA_DIR``, default /work/shared/data/cmu):
- golf: cmuGolf.bvh frames 80-400 evenly subsampled to 35 training poses; the other 286 frames
  of that range are held out.
- walk: one cycle of 35_01 (AMC frames 0-138 at 120 fps, 139 poses); held out: the walks
  35_02..35_16 of cmu35WalkJog.mat (30 fps), split with the training layout.

Reconstruction of a held-out pose y: ``y* = f(argmin_x L(x, y))`` (eq. 5; ``infer_latent``);
PCA baselines: orthogonal projection on the first q components, and PPCA through the same
``infer_latent``; nearest neighbour: the closest training pose. RMS over all pose entries,
degrees. Interpolation (golf): ``f`` at the midpoint of consecutive training latents against the
held-out frame halfway between the two training frames. Short swing (golf): the held-out poses pulled 30 % of the
way back to the address pose (frame 80), ``y_addr + 0.7 (y − y_addr)`` - the tracking benchmark's ``golf-short``
(``bench_tracking.py``): affine combinations of two swing poses, which stay in PCA's affine subspace and leave the
SGPLVM's curved one.

Run: ``PYTHONPATH=. python benchmarks/bench_prior.py [--repeats 3] [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from pathlib import Path

import numpy as np

from sgprob.mocap import Motion, PoseLayout, read_amc, read_asf, read_bvh, read_gpmat_mat
from sgprob.models import PPCA, SGPLVM

DATA = Path(os.environ.get("SGPROB_DATA_DIR", "/work/shared/data/cmu"))


def golf_data():
    """(train (35,D), test (286,D), train frame indices (35,)) radians."""
    motion = read_bvh(DATA / "golf" / "cmuGolf.bvh")
    idx = np.round(np.linspace(80, 400, 35)).astype(int)
    test = np.setdiff1d(np.arange(80, 401), idx)
    layout = PoseLayout.from_motion(Motion(motion.skeleton, motion.channels[idx], motion.fps))
    return layout.split(motion.channels[idx])[1], layout.split(motion.channels[test])[1], idx, \
        layout.split(motion.channels)[1]


def walk_data():
    """(train (139,D), test (n,D)) radians."""
    skeleton = read_asf(DATA / "35" / "35.asf")
    train = read_amc(DATA / "35" / "35_01.amc", skeleton).frames(0, 139)
    layout = PoseLayout.from_motion(train)
    mat = DATA / "35" / "cmu35WalkJog.mat"
    test = [read_gpmat_mat(mat, skeleton, trial=f"35_{k:02d}").channels for k in range(2, 17)]
    return layout.split(train.channels)[1], layout.split(np.vstack(test))[1]


def rms_deg(a, b):
    return float(np.rad2deg(np.sqrt(np.mean((a - b) ** 2))))


def reconstruct(prior, Y):
    return prior.predict(prior.infer_latent(Y))[0]


def pca_projection(train, test, q):
    mu = train.mean(0)
    V = np.linalg.svd(train - mu, full_matrices=False)[2][:q].T
    return mu + (test - mu) @ V @ V.T


def nearest_neighbour(train, test):
    d2 = (test * test).sum(1)[:, None] + (train * train).sum(1)[None] - 2 * test @ train.T
    return train[d2.argmin(1)]


def fit(cls, Y, q, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        t = time.perf_counter()
        prior = cls().fit(Y, latent_dim=q, **kw)
        return prior, time.perf_counter() - t


def interpolation_error(prior, full, idx):
    """Midpoints of consecutive training latents vs the in-between frames (degrees)."""
    mid = (idx[:-1] + idx[1:]) // 2
    return rms_deg(prior.predict(0.5 * (prior.X[:-1] + prior.X[1:]))[0], full[mid])


def length_ratio(prior):
    """Kernel length scale 1/sqrt(gamma) over the median step between consecutive training
    latents: < 1 means a spiky fit (neighbouring frames barely correlated)."""
    step = np.median(np.linalg.norm(np.diff(prior.X, axis=0), axis=1))
    return float(1 / np.sqrt(prior.gamma) / step)


def numpy_predict_grad(prior, x):
    """``SGPLVM.predict_grad`` as numpy computed it before it was compiled (2026-12-24): the baseline."""
    XA, Kinv, KinvY, kxx = prior._XA, prior._Kinv, prior._KinvY, prior._kxx
    k = prior.alpha * np.exp(-0.5 * prior.gamma * np.sum((x[:, None, :] - XA[None]) ** 2, axis=-1))
    mean = prior.mean + k @ KinvY
    kK = k @ Kinv
    var = np.maximum(kxx - np.sum(kK * k, axis=1), 1e-12 * kxx)
    dk = -prior.gamma * (x[:, None, :] - XA[None]) * k[..., None]                     # (B, M, q)
    B, M, q = dk.shape
    dmean = (np.swapaxes(dk, 1, 2).reshape(B * q, M) @ KinvY).reshape(B, q, -1).transpose(0, 2, 1)
    return mean, var, dmean, -2.0 * (kK[:, None, :] @ dk)[:, 0]


def prediction_cost(prior, repeats: int) -> None:
    """Median µs per call of the compiled ``predict`` / ``predict_grad`` per batch size, against the numpy
    version of ``predict_grad`` (same process; the results are checked to agree)."""
    rng = np.random.default_rng(0)
    rows = []
    for batch in (1, 16, 1000):
        x = rng.normal(0.0, 0.7, (batch, prior.latent_dim))
        for got, ref in zip(prior.predict_grad(x), numpy_predict_grad(prior, x)):
            assert np.allclose(got, ref, rtol=1e-9, atol=1e-12), "compiled and numpy predictions disagree"
        number = max(1, 4000 // batch)
        cost = {}
        for name, fn in (("predict", prior.predict), ("predict_grad", prior.predict_grad),
                         ("numpy", lambda x: numpy_predict_grad(prior, x))):
            times = []
            for _ in range(repeats):
                started = time.perf_counter()
                for _ in range(number):
                    fn(x)
                times.append((time.perf_counter() - started) / number)
            cost[name] = np.median(times) * 1e6
        rows.append([str(batch), f"{cost['predict']:.1f}", f"{cost['predict_grad']:.1f}", f"{cost['numpy']:.1f}",
                     f"{cost['numpy'] / cost['predict_grad']:.1f}x"])
    table(f"SGPLVM prediction (golf, q = 2, M = {len(prior.active)}), median µs per call",
          ["B", "predict", "predict_grad", "numpy predict_grad", "numpy / compiled"], rows)


def table(title, header, rows):
    print(f"\n{title}")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        print("| " + " | ".join(r) + " |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats (median reported)")
    ap.add_argument("--quick", action="store_true", help="skip the ablation")
    args = ap.parse_args(argv)

    g_train, g_test, g_idx, g_full = golf_data()
    w_train, w_test = walk_data()
    sets = {"golf": (g_train, g_test), "walk": (w_train, w_test)}
    print(f"golf: train {g_train.shape}, test {g_test.shape}; "
          f"walk: train {w_train.shape}, test {w_test.shape}")

    g_short = g_full[80] + 0.7 * (g_test - g_full[80])
    rows, interp_rows, short_rows, time_rows = [], [], [], []
    for name, (tr, te) in sets.items():
        nn = rms_deg(nearest_neighbour(tr, te), te)
        for q in (2, 3):
            sg, _ = fit(SGPLVM, tr, q)
            pp, _ = fit(PPCA, tr, q)
            rows.append([name, str(q), f"{rms_deg(reconstruct(sg, te), te):.2f}",
                         f"{rms_deg(pca_projection(tr, te, q), te):.2f}",
                         f"{rms_deg(reconstruct(pp, te), te):.2f}", f"{nn:.2f}",
                         f"{len(sg.active)}/{len(tr)}", f"{length_ratio(sg):.1f}"])
            if name == "golf":
                lin = rms_deg(0.5 * (g_full[g_idx[:-1]] + g_full[g_idx[1:]]),
                              g_full[(g_idx[:-1] + g_idx[1:]) // 2])
                interp_rows.append([str(q), f"{interpolation_error(sg, g_full, g_idx):.2f}",
                                    f"{lin:.2f}"])
                short_rows.append([str(q), f"{rms_deg(reconstruct(sg, g_short), g_short):.2f}",
                                   f"{rms_deg(pca_projection(tr, g_short, q), g_short):.2f}",
                                   f"{rms_deg(reconstruct(pp, g_short), g_short):.2f}"])
            times = [fit(SGPLVM, tr, q)[1] for _ in range(args.repeats)]
            time_rows.append([name, str(q), str(len(tr)), f"{np.median(times):.2f}",
                              f"{min(times):.2f}"])
    table("Held-out reconstruction, RMS degrees (y* = f(argmin_x L))",
          ["data", "q", "SGPLVM", "PCA proj.", "PPCA argmin L", "nearest nb.", "active M/N",
           "ℓ / latent step"], rows)
    table("Golf: latent midpoint interpolation vs in-between held-out frames, RMS degrees",
          ["q", "SGPLVM f(midpoint)", "linear pose interpolation"], interp_rows)
    table("Golf short swing (held-out poses pulled 30 % toward the address pose), reconstruction RMS degrees",
          ["q", "SGPLVM", "PCA proj.", "PPCA argmin L"], short_rows)
    table(f"SGPLVM training time, seconds (median of {args.repeats})",
          ["data", "q", "N", "median", "min"], time_rows)
    prediction_cost(fit(SGPLVM, g_train, 2)[0], max(args.repeats, 5))
    if args.quick:
        return

    d2r = np.deg2rad
    variants = [
        ("default", {}),
        ("naive: all poses jointly, no floors, no dedup", {
            "min_separation": 0.0, "scale_floor": 0.0, "noise_floor": 0.0}),
        ("IVM schedule (4 outer iterations)", {"schedule": "ivm"}),
        ("W learned freely (scale_floor=0)", {"scale_floor": 0.0}),
        ("scale_floor 2 deg", {"scale_floor": d2r(2.0)}),
        ("noise_floor 1e-2", {"noise_floor": 1e-2}),
        ("no noise floor", {"noise_floor": 0.0}),
        ("naive, run to convergence (maxiter 5000)", {
            "min_separation": 0.0, "scale_floor": 0.0, "noise_floor": 0.0, "maxiter": 5000}),
        ("default, maxiter 3000", {"maxiter": 3000}),
        ("dedup: drop poses within 1 deg RMS", {"min_separation": d2r(1.0)}),
        ("M = 12", {"active_set": 12}),
        ("M = 24", {"active_set": 24}),
        ("M = N", {"active_set": -1}),
    ]
    abl = []
    for label, kw in variants:
        row = [label]
        for name, (tr, te) in sets.items():
            for q in (2, 3):
                kw_q = dict(kw)
                if kw_q.get("active_set") == -1:
                    kw_q["active_set"] = len(tr)
                sg, t = fit(SGPLVM, tr, q, **kw_q)
                cell = f"{rms_deg(reconstruct(sg, te), te):.2f}"
                if name == "golf":
                    cell += f" / {interpolation_error(sg, g_full, g_idx):.2f}"
                row.append(cell + f" ({t:.1f}s, ℓ/step={length_ratio(sg):.2f})")
        abl.append(row)
    table("Ablation: held-out RMS deg (golf: held-out / interpolation), fit time, ℓ / latent step",
          ["variant", "golf q=2", "golf q=3", "walk q=2", "walk q=3"], abl)
    # The tracking benchmark learns its walk prior from 35 poses of the cycle, with every pose active (sgprob train).
    w35 = w_train[np.round(np.linspace(0, len(w_train) - 1, 35)).astype(int)]
    sizes = [[str(m)] + [f"{rms_deg(reconstruct(fit(SGPLVM, w35, q, active_set=m)[0], w_test), w_test):.2f}"
                         for q in (2, 3)] for m in (12, 18, 24, 35)]
    table("Walk from 35 poses evenly spaced over the cycle: held-out RMS deg by active set M",
          ["M", "walk q=2", "walk q=3"], sizes)


if __name__ == "__main__":
    main()
