"""Observation files made outside ``sgprob.observations``, tracked through the command line (docs/tracking.md,
"Observation files from outside sgprob").

The issue is checked with observation files that other code makes: other trials, cameras, noise and variants.
This script makes such files with its own camera (``look_at`` below), its own projection (``cv2.projectPoints``,
with lens distortion on two of them), its own noise, dropout and ``null`` entries, and writes the spec's JSON
by hand; some files carry a perturbed ``init`` (10 cm, 0.05 rad), two none (the trackers then place the root
from the image). The ground truth files hold only ``joint_names`` and ``joints3d``. The 3D joints come from
sgprob's motion readers and forward kinematics (``simulate(noise=0)``). Models are trained, and files
tracked, with ``sgprob train`` / ``sgprob track``; the errors - and, for the backends that give intervals,
the coverage of the true joint coordinates by ``[q05, q95]`` and the intervals' mean width - are computed
here with numpy, not by ``sgprob evaluate``.

Run (2 cores, about a minute with the MAP tracker; ``--backend mcmc`` about 15 minutes)::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_external.py --out external.json
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_external.py --backend mcmc --priors sgplvm,pca

The data directory comes from ``$SGPROB_DATA_DIR`` (default ``/work/shared/data/cmu``).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from sgprob.cli import main as sgprob
from sgprob.inference.convergence import unmixed
from sgprob.mocap import read_asf, read_bvh, read_gpmat_mat
from sgprob.observations import PAPER_KEYPOINTS, simulate

# name: (motion, frames start:stop:step, camera azimuth (deg), distance (m), height above the mean root (m),
#        focal (px), image size, distortion, noise (px), dropout, share of dropped keypoints written as null,
#        with an init, seed)
FILES = {
    "walk05-80deg-tilted": ("35_05", (0, None, 1), 80, 6.0, 1.2, 1100, (1280, 720), [-0.05, 0.01, 0, 0, 0],
                            3.0, 0.1, 0.5, True, 1),
    "walk30-20deg-low": ("35_30", (0, None, 1), 20, 7.0, 0.3, 900, (640, 480), [0, 0, 0, 0, 0],
                         3.0, 0.0, 0.0, True, 2),
    "jog20-side": ("35_20", (0, None, 1), 90, 7.0, 0.0, 800, (640, 480), [0, 0, 0, 0, 0], 3.0, 0.05, 0.5, True, 3),
    "golf-behind-noinit": ("golf", (80, 400, 4), 180, 4.0, 0.5, 1000, (1280, 720), [0, 0, 0, 0, 0],
                           3.0, 0.0, 0.0, False, 4),
    "golf-high-dropout-noinit": ("golf", (82, 402, 4), 30, 5.0, 2.0, 1200, (1920, 1080), [0.02, 0, 0, 0, 0],
                                 2.0, 0.15, 0.5, False, 5),
}


def data_dir() -> Path:
    return Path(os.environ.get("SGPROB_DATA_DIR", "/work/shared/data/cmu"))


def look_at(eye, target, up=(0.0, 1.0, 0.0)):
    """World-to-camera ``(R, t)`` of a camera at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    R = np.vstack([right, np.cross(forward, right), forward])
    return R, -R @ eye


def write_files(name, spec, motion, folder: Path) -> dict:
    _, (start, stop, step), azimuth, distance, height, focal, size, dist, noise, dropout, nulls, init, seed = spec
    keypoints = PAPER_KEYPOINTS["golf" if spec[0] == "golf" else "walk"]
    rng = np.random.default_rng(seed)
    _, truth = simulate(motion, keypoints, start=start, stop=stop, step=step, noise=0.0)
    joints, names = truth.joints3d, list(truth.joint_names)
    centre = joints[:, 0].mean(axis=0)
    a = np.deg2rad(azimuth)
    R, t = look_at(centre + np.array([distance * np.sin(a), height, distance * np.cos(a)]), centre)
    K = np.array([[focal, 0.0, size[0] / 2], [0.0, focal, size[1] / 2], [0.0, 0.0, 1.0]])
    rvec = cv2.Rodrigues(R)[0]
    points = joints[:, [names.index(k) for k in keypoints]]
    uv, _ = cv2.projectPoints(points.reshape(-1, 3), rvec, t, K, np.asarray(dist, float))
    uv = uv.reshape(points.shape[:2] + (2,)) + noise * rng.standard_normal(points.shape[:2] + (2,))
    confidence = np.where(rng.random(uv.shape[:2]) < dropout, 0.0, np.round(rng.uniform(0.6, 1.0, uv.shape[:2]), 3))
    frames = [[[None, None, 0.0] if c == 0 and rng.random() < nulls else [float(u), float(v), float(c)]
               for (u, v), c in zip(uv_t, c_t)] for uv_t, c_t in zip(uv, confidence)]
    doc = {"format": "sgprob-observations/1", "fps": 30.0, "image_size": list(size),
           "camera": {"K": K.tolist(), "rvec": rvec.ravel().tolist(), "tvec": t.tolist(), "dist": list(dist)},
           "keypoints": list(keypoints), "frames": frames}
    if init:
        root = truth.root[0] + np.r_[rng.normal(0.0, 0.1, 3), rng.normal(0.0, 0.05, 3)]
        doc["init"] = {"root_position": root[:3].tolist(), "root_rvec": root[3:].tolist()}
    paths = {"obs": folder / f"{name}.json", "truth": folder / f"{name}_truth.npz"}
    paths["obs"].write_text(json.dumps(doc))
    np.savez(paths["truth"], joint_names=np.array(names), joints3d=joints)
    return paths


def score(truth_path: Path, result_path: Path, obs_path: Path) -> dict:
    """MPJPE (mm) over the truth's joints that the result names, root-relative MPJPE and the worst frame; with
    quantiles in the result, the share of true coordinates inside ``[q05, q95]`` and the mean width (mm); and
    the fit of the estimate to the file's keypoints: the median over frames of their RMS residual (px) and the
    frames above 2 √2 σ_e (σ_e = 3 px), from the file's own camera with ``cv2.projectPoints``."""
    with np.load(truth_path, allow_pickle=False) as t, np.load(result_path, allow_pickle=False) as r:
        names = [str(n) for n in r["joint_names"]]
        true = t["joints3d"][:, [[str(n) for n in t["joint_names"]].index(n) for n in names]]
        est = r["joints3d"]
        bounds = (r["joints3d_q05"], r["joints3d_q95"]) if "joints3d_q05" in r.files else None
        # The sampler's own diagnostics (MCMC), reported as the result file gives them.
        mixing = (r["rhat"], r["ess_bulk"]) if "rhat" in r.files else None
    doc = json.loads(obs_path.read_text())
    camera = doc["camera"]
    frames = np.array([[[np.nan if v is None else v for v in kp] for kp in frame] for frame in doc["frames"]])
    points = est[:, [names.index(k) for k in doc["keypoints"]]]
    uv, _ = cv2.projectPoints(points.reshape(-1, 3), np.array(camera["rvec"], float), np.array(camera["tvec"], float),
                              np.array(camera["K"], float), np.array(camera["dist"], float))
    sq = np.sum((uv.reshape(points.shape[:2] + (2,)) - frames[..., :2]) ** 2, axis=-1)
    seen = (frames[..., 2] > 0) & np.isfinite(sq)
    rms = np.sqrt(np.where(seen, sq, 0.0).sum(axis=1) / np.maximum(seen.sum(axis=1), 1))
    err = 1000.0 * np.linalg.norm(est - true, axis=-1)
    rel = 1000.0 * np.linalg.norm((est - est[:, :1]) - (true - true[:, :1]), axis=-1)
    out = {"mpjpe_mm": round(float(err.mean()), 1), "root_relative_mm": round(float(rel.mean()), 1),
           "worst_frame_mm": round(float(err.mean(axis=1).max()), 1),
           "image_rms_px": round(float(np.median(rms[seen.any(axis=1)])), 1),
           "image_misfit_frames": int(np.sum(seen.any(axis=1) & (rms > 2 * np.sqrt(2) * 3.0)))}
    if bounds is not None:
        lo, hi = bounds
        out["coverage_90"] = round(float(np.mean((lo <= true) & (true <= hi))), 3)
        out["interval_width_mm"] = round(1000.0 * float(np.mean(hi - lo)), 1)
    if mixing is not None:
        rhat, bulk = mixing
        out["frames_rhat_above_1.1"] = int(unmixed(rhat).sum())
        out["frames_ess_bulk_below_200"] = int(np.sum(bulk < 200))
        out["ess_bulk_min"] = round(float(np.min(bulk)), 1)
    return out


def run(folder: Path, log=print, config: str | None = None, backend: str = "map",
        priors=("sgplvm", "pca", "none")) -> list[dict]:
    """``config``: JSON overrides passed to every ``sgprob track`` (``--config``); ``backend``: its
    ``--backend``; ``priors``: which of the SGPLVM, PCA and no-prior runs to make."""
    d = data_dir()
    skeleton = read_asf(d / "35" / "35.asf")
    golf = read_bvh(d / "golf" / "cmuGolf.bvh")
    models = {}
    for kind in ("sgplvm", "pca"):
        models[("walk", kind)] = folder / f"walk_{kind}.npz"
        models[("golf", kind)] = folder / f"golf_{kind}.npz"
        assert sgprob(["train", "--asf", str(d / "35" / "35.asf"), "--amc", str(d / "35" / "35_01.amc"),
                       "--frames", "0:140", "--poses", "35", "--kind", kind, "--quiet",
                       "--out", str(models[("walk", kind)])]) == 0
        assert sgprob(["train", "--bvh", str(d / "golf" / "cmuGolf.bvh"), "--frames", "80:400", "--poses", "35",
                       "--kind", kind, "--quiet", "--out", str(models[("golf", kind)])]) == 0
    rows = []
    for name, spec in FILES.items():
        motion = golf if spec[0] == "golf" else read_gpmat_mat(d / "35" / "cmu35WalkJog.mat", skeleton, trial=spec[0])
        paths = write_files(name, spec, motion, folder)
        family = "golf" if spec[0] == "golf" else "walk"
        for prior in priors:
            result = folder / f"{name}_{prior}.npz"
            args = ["track", "--model", str(models[(family, "sgplvm" if prior == "none" else prior)]),
                    "--observations", str(paths["obs"]), "--out", str(result), "--quiet", "--backend", backend] \
                + (["--config", config] if config else [])
            started = time.perf_counter()
            code = sgprob(args + (["--no-prior"] if prior == "none" else []))
            row = {"file": name, "prior": prior, "exit": code, "wall_s": round(time.perf_counter() - started, 2)}
            if code == 0:
                row.update(score(paths["truth"], result, paths["obs"]))
            rows.append(row)
            log(json.dumps(row))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, help="where the files go (default: a temporary folder)")
    parser.add_argument("--out", type=Path, help="write the rows as JSON")
    parser.add_argument("--config", help="JSON overrides of the tracker's configuration, passed to sgprob track")
    parser.add_argument("--backend", choices=["map", "mcmc", "pf"], default="map")
    parser.add_argument("--priors", default="sgplvm,pca,none", help="comma-separated: sgplvm, pca, none")
    args = parser.parse_args(argv)
    priors = args.priors.split(",")
    if not set(priors) <= {"sgplvm", "pca", "none"}:
        parser.error(f"--priors: unknown {sorted(set(priors) - {'sgplvm', 'pca', 'none'})}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.workdir or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        rows = run(folder, config=args.config, backend=args.backend, priors=priors)
    titles = {"sgplvm": "SGPLVM q=2", "pca": "PCA q=2", "none": "no prior"}
    print(f"{args.backend}: MPJPE / root-relative / worst frame (mm); with intervals, coverage of [q05, q95] / width"
          " (mm); image fit: median RMS residual, frames above 8.5 px; MCMC: frames of R̂ > 1.1, smallest bulk ESS")
    print("| file | " + " | ".join(titles[p] for p in priors) + " |\n" + "|---" * (len(priors) + 1) + "|")
    for name in FILES:
        cells = [next(r for r in rows if r["file"] == name and r["prior"] == p) for p in priors]
        print(f"| {name} | " + " | ".join(_cell(c) for c in cells) + " |")
    if args.out:
        args.out.write_text(json.dumps({"rows": rows}, indent=1))
    return 0 if all(r["exit"] == 0 for r in rows) else 1


def _cell(row: dict) -> str:
    if row["exit"] != 0:
        return f"exit {row['exit']}"
    text = f"{row['mpjpe_mm']:.0f} / {row['root_relative_mm']:.0f} / {row['worst_frame_mm']:.0f}"
    if "coverage_90" in row:
        text += f"; {row['coverage_90']:.2f} / {row['interval_width_mm']:.0f}"
    text += f"; {row['image_rms_px']:.1f} px, {row['image_misfit_frames']} misfit"
    if "ess_bulk_min" in row:
        text += f"; R̂ > 1.1 on {row['frames_rhat_above_1.1']}, bulk ESS min {row['ess_bulk_min']:.0f}"
    return text


if __name__ == "__main__":
    raise SystemExit(main())
