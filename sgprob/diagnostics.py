"""Posterior diagnostics of a tracking result: traces, autocorrelation, corner plots, ESS, interval widths.

Run on its own::

    python -m sgprob.diagnostics --result RESULT.npz --out DIR [--truth TRUTH.npz] [--frames 0,10,20]

(the CLI's ``sgprob diagnose`` calls :func:`diagnose`). It reads the optional result-file extras the
sampling backends write and makes a figure for each that is present; what is missing is listed in
``summary.json`` instead of failing:

| key | shape | used for |
|---|---|---|
| ``samples_latent`` | (T, S, q) or (T, C, S, q) | trace, autocorrelation and corner plots of x_t |
| ``samples3d`` | (T, S, J, 3) or (T, C, S, J, 3) | corner plot of joints; quantiles if the result has none |
| ``chains`` | (T, S) or (S,) int chain labels, or () the number of equal chain-major blocks | splitting S into chains |
| ``ess`` | (T,) or (T, n) | per-frame effective sample size |
| ``ess_bulk``, ``ess_tail``, ``rhat`` | (T,) or (T, n) | per-frame bulk / tail ESS and rank-normalised split R̂ (walkers compared) |
| ``acceptance`` | (T,) or (T, W) | per-frame acceptance fraction |
| ``autocorr_time`` | (T,) or (T, n) | per-frame integrated autocorrelation time |
| ``joints3d_q05``/``q95`` | (T, J, 3) | interval widths; coverage of the truth |
| ``reprojection_rms_px``, ``sigma_px`` | (T,), () | the fit of the point estimate to the keypoints, against the misfit threshold (σ_e: 3 px without ``sigma_px``) |

Files written to DIR (each only when its inputs exist): ``trace_latent.png``, ``autocorr_latent.png``,
``corner_latent.png``, ``corner_joints.png``, ``ess.png``, ``interval_width.png``, ``coverage.png``,
``image_fit.png``, ``uncertainty.png`` and always ``summary.json``. Trace, autocorrelation and corner plots use ArviZ on an
``InferenceData`` built from the samples (ArviZ chains = the stored chains, or one chain).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from sgprob.errors import InputError, SgprobError
from sgprob.inference.convergence import unmixed
from sgprob.plots import plot_uncertainty, result_arrays
from sgprob.results import expected_image_fit, image_misfit, misfit_threshold

__all__ = ["diagnose", "main"]


def _stats(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"min": float("nan"), "median": float("nan"), "mean": float("nan"), "max": float("nan")}
    return {"min": float(v.min()), "median": float(np.median(v)), "mean": float(v.mean()), "max": float(v.max())}


def _json_ready(value: Any) -> Any:
    """Non-finite floats become null, so summary.json is strict JSON."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _per_frame(arr: np.ndarray, T: int, name: str) -> np.ndarray:
    """A (T,) or (T, n) per-frame statistic as (T, n)."""
    a = np.asarray(arr, dtype=float)
    if a.ndim == 0 or a.shape[0] != T or a.ndim > 2:
        raise InputError(f"{name} must have shape (T,) or (T, n) with T={T}, got {a.shape}")
    return a.reshape(T, -1)


def _split_chains(samples: np.ndarray, chains: np.ndarray | None, T: int, name: str) -> np.ndarray:
    """Samples (T, S, ...) or (T, C, S, ...) as (T, C, S_c, ...) using the ``chains`` labels when given.

    ``event_dims`` of the trailing shape are inferred from ``name`` (latent: 1, 3D joints: 2).
    """
    event = 1 if name == "samples_latent" else 2
    s = np.asarray(samples, dtype=float)
    if s.shape[0] != T or s.ndim not in (2 + event, 3 + event):
        raise InputError(f"{name} must be (T, S, ...) or (T, C, S, ...) with T={T}, got {s.shape}")
    if s.ndim == 3 + event:
        return s
    S = s.shape[1]
    if chains is None:
        return s[:, None]
    c = np.asarray(chains)
    if c.ndim == 0:
        n = int(c)
        if n < 1 or S % n:
            raise InputError(f"chains={n} does not divide the {S} samples of {name}")
        return s.reshape(T, n, S // n, *s.shape[2:])
    labels = c if c.ndim == 1 else c[0]
    if labels.shape != (S,) or (c.ndim == 2 and not np.all(c == labels)):
        raise InputError(f"chains must label the {S} samples of {name} identically in every frame")
    uniq, counts = np.unique(labels, return_counts=True)
    if np.any(counts != counts[0]):
        return s[:, None]  # ArviZ needs equal-length chains; fall back to one chain
    order = np.argsort(labels, kind="stable")
    return s[:, order].reshape(T, uniq.size, counts[0], *s.shape[2:])


def _choose_frames(T: int, frames: Sequence[int] | None, ess: np.ndarray | None, k: int) -> list[int]:
    if frames is not None:
        out = [int(f) for f in frames]
        bad = [f for f in out if not 0 <= f < T]
        if bad or not out:
            raise InputError(f"frames must be non-empty indices in 0..{T - 1}, got {list(frames)}")
        return out
    picks = set(np.linspace(0, T - 1, min(k, T)).astype(int).tolist())
    if ess is not None and np.isfinite(ess).any():
        picks.add(int(np.nanargmin(ess.min(axis=1))))  # the worst-mixing frame is the one to look at
    return sorted(picks)[: max(k, 1) + 1]


def _save(fig, path: Path, files: list[str]) -> None:
    fig.savefig(path, dpi=80, bbox_inches="tight")
    plt.close(fig)
    files.append(path.name)


def _latent_idata(lat: np.ndarray, frames: list[int]):
    import arviz as az

    q = lat.shape[-1]
    posterior = {f"x_t{t}": lat[t] for t in frames}  # each (C, S_c, q)
    return az.from_dict(posterior=posterior, dims={k: ["latent_dim"] for k in posterior},
                        coords={"latent_dim": np.arange(1, q + 1)})


def diagnose(result: Any, out: str | os.PathLike, truth: Any = None, *, frames: Sequence[int] | None = None,
             joints: Sequence[str] | None = None, max_frames: int = 4) -> dict[str, Any]:
    """Write the diagnostic figures and ``summary.json`` for ``result`` into directory ``out``.

    ``result``/``truth``: result files (or TrackingResult / mappings). ``frames``: frames for the trace,
    autocorrelation and corner plots (default: ``max_frames`` evenly spaced plus the lowest-ESS frame).
    ``joints``: joint names for the joint corner plot (default the two with the widest intervals).
    Returns the summary dict (also written as JSON).
    """
    res = result_arrays(result)
    if "joints3d" not in res:
        raise InputError("the result has no joints3d")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    joints3d = np.asarray(res["joints3d"], dtype=float)
    T, J, _ = joints3d.shape
    names = [str(n) for n in res.get("joint_names", [f"joint{j}" for j in range(J)])]
    files: list[str] = []
    missing: list[str] = []
    summary: dict[str, Any] = {"frames": T, "joints": J, "backend": str(res.get("backend", "")),
                               "prior": str(res.get("prior", ""))}
    chains = res.get("chains")

    # ---- per-frame sampler statistics
    stats = {}
    for key in ("ess", "ess_bulk", "ess_tail", "rhat", "acceptance", "autocorr_time"):
        if key in res:
            stats[key] = _per_frame(res[key], T, key)
            summary[key] = _stats(stats[key])
        else:
            missing.append(key)
    if "rhat" in stats:
        # Walkers that disagree (R̂ > 1.1): intervals less certain than they look.
        summary["unmixed_frames"] = np.flatnonzero(unmixed(stats["rhat"])).tolist()
    if stats:
        fig, axes = plt.subplots(len(stats), 1, figsize=(8, 2.3 * len(stats)), sharex=True, squeeze=False)
        for ax, (key, v) in zip(axes[:, 0], stats.items()):
            if v.shape[1] > 1:
                ax.fill_between(np.arange(T), np.nanmin(v, axis=1), np.nanmax(v, axis=1), alpha=0.25, lw=0,
                                label="min-max over dimensions")
                ax.plot(np.nanmedian(v, axis=1), lw=1.2, label="median")
                ax.legend(fontsize=7)
            else:
                ax.plot(v[:, 0], lw=1.2)
            ax.set_ylabel(key.replace("_", " "))
        axes[-1, 0].set_xlabel("frame")
        fig.suptitle("per-frame sampler diagnostics", fontsize=10)
        _save(fig, out / "ess.png", files)

    # ---- samples
    lat = None
    if "samples_latent" in res:
        lat = _split_chains(res["samples_latent"], chains, T, "samples_latent")
        summary["samples_latent_shape"] = list(np.shape(res["samples_latent"]))
    else:
        missing.append("samples_latent")
    s3d = None
    if "samples3d" in res:
        s3d = _split_chains(res["samples3d"], chains, T, "samples3d")
        if s3d.shape[3:] != (J, 3):
            raise InputError(f"samples3d must end in ({J}, 3), got {np.shape(res['samples3d'])}")
        summary["samples3d_shape"] = list(np.shape(res["samples3d"]))
    else:
        missing.append("samples3d")

    q05, q95 = res.get("joints3d_q05"), res.get("joints3d_q95")
    if q05 is None and s3d is not None:
        flat = s3d.reshape(T, -1, J, 3)
        q05, q95 = np.quantile(flat, 0.05, axis=1), np.quantile(flat, 0.95, axis=1)
        summary["quantiles_from"] = "samples3d"
    elif q05 is not None:
        summary["quantiles_from"] = "result"
    else:
        missing.append("joints3d_q05/joints3d_q95")

    if lat is not None or s3d is not None:
        import arviz as az  # slow to import (seconds); only needed for samples

    sel = _choose_frames(T, frames, stats.get("ess_bulk", stats.get("ess")), max_frames)
    summary["selected_frames"] = sel

    if lat is not None and lat.shape[2] >= 4:
        idata = _latent_idata(lat, sel)
        var_names = list(idata.posterior.data_vars)
        axes = az.plot_trace(idata, var_names=var_names, compact=True, figsize=(10, 2.0 * len(var_names)))
        _save(np.ravel(axes)[0].figure, out / "trace_latent.png", files)
        axes = az.plot_autocorr(idata, var_names=var_names, combined=True, max_lag=min(100, lat.shape[2] - 1))
        _save(np.ravel(axes)[0].figure, out / "autocorr_latent.png", files)
        frame = sel[len(sel) // 2]
        axes = az.plot_pair(idata, var_names=[f"x_t{frame}"], kind="scatter", marginals=True,
                            scatter_kwargs={"alpha": 0.3})
        fig = np.ravel(axes)[0].figure
        fig.suptitle(f"posterior of x at frame {frame}", fontsize=10)
        _save(fig, out / "corner_latent.png", files)
        ess_x = az.ess(idata)
        rhat = az.rhat(idata) if lat.shape[1] >= 2 else None
        summary["arviz"] = {
            str(v): {"ess_bulk": [float(e) for e in np.atleast_1d(ess_x[v].values)],
                     **({"r_hat": [float(r) for r in np.atleast_1d(rhat[v].values)]} if rhat is not None else {})}
            for v in var_names}
        summary["chains"] = int(lat.shape[1])
    elif lat is not None:
        missing.append("enough latent samples for trace plots (need >= 4 per chain)")

    widths = None if q05 is None else (np.asarray(q95) - np.asarray(q05))
    if s3d is not None and s3d.shape[2] >= 2:
        if joints is None:
            order = np.argsort(-np.nanmean(widths, axis=(0, 2))) if widths is not None else np.arange(J)
            jsel = [int(j) for j in order[:2]]
        else:
            unknown = [j for j in joints if j not in names]
            if unknown:
                raise InputError(f"unknown joints {unknown}; the result has {', '.join(names)}")
            jsel = [names.index(j) for j in joints]
        frame = sel[len(sel) // 2]
        post = {f"{names[j]}_{c}": s3d[frame][..., j, k] for j in jsel for k, c in enumerate("xyz")}
        idata3 = az.from_dict(posterior=post)
        side = 1.6 * len(post)
        axes = az.plot_pair(idata3, kind="scatter", marginals=True, scatter_kwargs={"alpha": 0.3}, figsize=(side, side))
        fig = np.ravel(axes)[0].figure
        fig.suptitle(f"posterior of joint positions (m) at frame {frame}", fontsize=10)
        _save(fig, out / "corner_joints.png", files)
        summary["corner_joints"] = [names[j] for j in jsel]

    if widths is not None:
        w_mm = 1000.0 * widths
        summary["interval_width_mm"] = _stats(w_mm)
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.2))
        axes[0].plot(np.nanmean(w_mm, axis=(1, 2)), lw=1.2)
        axes[0].set_xlabel("frame")
        axes[0].set_ylabel("mean 5-95 % width (mm)")
        axes[1].bar(np.arange(J), np.nanmean(w_mm, axis=(0, 2)))
        axes[1].set_xticks(np.arange(J), names, rotation=90, fontsize=6)
        axes[1].set_ylabel("mean width over frames (mm)")
        fig.suptitle("90 % interval widths", fontsize=10)
        _save(fig, out / "interval_width.png", files)

    if truth is not None:
        tr = result_arrays(truth, truth=True)
        true = np.asarray(tr["joints3d"], dtype=float)
        tnames = [str(n) for n in tr.get("joint_names", names)]
        absent = [n for n in names if n not in tnames]
        if absent or true.shape[0] != T:
            raise InputError(f"the truth does not match the result (frames {true.shape[0]} vs {T}, "
                             f"missing joints {absent})")
        true = true[:, [tnames.index(n) for n in names]]
        err = np.linalg.norm(joints3d - true, axis=-1) * 1000.0
        summary["mpjpe_mm"] = float(np.nanmean(err))
        if widths is not None:
            ok = np.isfinite(true) & np.isfinite(q05) & np.isfinite(q95)
            inside = (true >= q05) & (true <= q95)
            per_frame = np.where(ok, inside, 0).sum(axis=(1, 2)) / np.maximum(ok.sum(axis=(1, 2)), 1)
            per_joint = np.where(ok, inside, 0).sum(axis=(0, 2)) / np.maximum(ok.sum(axis=(0, 2)), 1)
            summary["coverage_90"] = float(inside[ok].mean()) if ok.any() else float("nan")
            summary["per_joint_coverage_90"] = {n: float(c) for n, c in zip(names, per_joint)}
            fig, axes = plt.subplots(1, 2, figsize=(11, 3.2))
            axes[0].plot(per_frame, lw=1.2)
            axes[0].axhline(0.9, color="k", ls="--", lw=0.8, label="nominal 0.9")
            axes[0].set_ylim(-0.02, 1.02)
            axes[0].set_xlabel("frame")
            axes[0].set_ylabel("fraction of true coords in 5-95 %")
            axes[0].legend(fontsize=7)
            axes[1].bar(np.arange(J), per_joint)
            axes[1].axhline(0.9, color="k", ls="--", lw=0.8)
            axes[1].set_xticks(np.arange(J), names, rotation=90, fontsize=6)
            axes[1].set_ylabel("coverage over frames")
            fig.suptitle(f"coverage of the truth: {summary['coverage_90']:.3f} (nominal 0.90)", fontsize=10)
            _save(fig, out / "coverage.png", files)
    if "reprojection_rms_px" in res:
        rms = np.asarray(res["reprojection_rms_px"], dtype=float)
        sigma_px = np.asarray(res.get("sigma_px", 3.0), dtype=float)
        if rms.shape != (T,) or sigma_px.shape != () or not sigma_px > 0:
            raise InputError(f"reprojection_rms_px must have shape ({T},) and sigma_px be one positive number, "
                             f"got {rms.shape} and {sigma_px!r}")
        _image_fit_panel(rms, float(sigma_px), summary, out, files)
    else:
        missing.append("reprojection_rms_px")
    band = dict(res)
    if q05 is not None:
        band["joints3d_q05"], band["joints3d_q95"] = np.asarray(q05), np.asarray(q95)
    axes = plot_uncertainty(band, truth=truth, joints=joints)
    _save(axes[0, 0].figure, out / "uncertainty.png", files)

    summary["files"] = files + ["summary.json"]
    summary["missing"] = missing
    with open(out / "summary.json", "w", encoding="utf-8") as fh:
        json.dump(_json_ready(summary), fh, indent=2, allow_nan=False)
    return summary


def _image_fit_panel(rms: np.ndarray, sigma_px: float, summary: dict, out: Path, files: list[str]) -> None:
    """The fit of the point estimate to the keypoints, frame by frame (:func:`sgprob.results.image_fit`), against
    what the likelihood's noise gives at the true pose and the misfit threshold."""
    threshold = misfit_threshold(sigma_px)
    misfit = image_misfit(rms, sigma_px)
    summary["reprojection_rms_px"] = _stats(rms)
    summary["image_misfit"] = {"threshold_px": threshold, "frames": np.flatnonzero(misfit).tolist(),
                               "fraction": float(misfit.mean()) if len(rms) else 0.0}
    fig, ax = plt.subplots(figsize=(8, 2.6))
    ax.plot(rms, lw=1.2, label="RMS residual of the point estimate")
    ax.axhline(expected_image_fit(sigma_px), color="k", ls=":", lw=0.8, label="√2 σ_e (the truth, on average)")
    ax.axhline(threshold, color="r", ls="--", lw=0.8, label=f"misfit threshold ({threshold:.1f} px)")
    ax.set_xlabel("frame")
    ax.set_ylabel("px")
    ax.legend(fontsize=7)
    fig.suptitle(f"image fit: {int(misfit.sum())} of {len(rms)} frames above the threshold", fontsize=10)
    _save(fig, out / "image_fit.png", files)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (2 with a one-line message on bad input)."""
    parser = argparse.ArgumentParser(prog="python -m sgprob.diagnostics", description=__doc__.split("\n")[0])
    parser.add_argument("--result", required=True, help="tracking result .npz")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--truth", help="ground-truth result .npz (for coverage)")
    parser.add_argument("--frames", help="comma-separated frame indices for trace/corner plots")
    parser.add_argument("--joints", help="comma-separated joint names for the joint corner plot")
    args = parser.parse_args(argv)
    try:
        frames = None if not args.frames else [int(f) for f in args.frames.split(",")]
    except ValueError:
        print(f"sgprob: error: --frames must be comma-separated integers, got {args.frames!r}", file=sys.stderr)
        return 2
    try:
        summary = diagnose(args.result, args.out, truth=args.truth, frames=frames,
                           joints=None if not args.joints else args.joints.split(","))
    except SgprobError as exc:
        print(f"sgprob: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(summary['files'])} files to {args.out}"
          + (f"; missing: {', '.join(summary['missing'])}" if summary["missing"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
