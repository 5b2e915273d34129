"""Figures: the latent-space map of a pose prior (paper Fig. 2) and per-frame posterior bands.

Both functions draw with matplotlib (on a machine without a screen it falls back to Agg) into
an ``ax`` the caller gives or create a figure; with ``out=`` they save it (PNG, PDF, SVG, ...).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import matplotlib.pyplot as plt
import numpy as np

from sgprob.errors import InputError

__all__ = ["LatentMap", "latent_map", "plot_latent", "plot_uncertainty", "result_arrays", "save_figure"]


# ----------------------------------------------------------------------------------------------
# Access to priors and results that may come as objects, bundles, mappings or file paths.


def _unwrap_prior(prior: Any) -> Any:
    """Return the object with ``predict``; a ``PriorBundle`` (from ``load_model``) holds it as ``.prior``."""
    if hasattr(prior, "predict"):
        return prior
    inner = getattr(prior, "prior", None)
    if inner is not None and hasattr(inner, "predict"):
        return inner
    raise InputError("expected a pose prior with predict(x) (SGPLVM, PPCA or a PriorBundle), "
                     f"got {type(prior).__name__}")


def _training_latents(prior: Any) -> np.ndarray:
    X = getattr(prior, "X", None)
    if X is None:
        raise InputError(f"{type(prior).__name__} has no training latents X to plot")
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[0] == 0:
        raise InputError(f"training latents X must be a non-empty (N, q) array, got shape {X.shape}")
    return X


def _active_indices(prior: Any) -> np.ndarray | None:
    """Indices of the active set into X, or None when the model has no sparse active set (PPCA)."""
    for name in ("active", "active_set", "active_indices", "active_idx"):
        value = getattr(prior, name, None)
        if value is not None:
            idx = np.asarray(value)
            if idx.dtype == bool:
                idx = np.flatnonzero(idx)
            return idx.astype(int)
    return None


def result_arrays(result: Any, truth: bool = False) -> dict[str, np.ndarray]:
    """Plain ``{key: ndarray}`` view of a tracking result.

    ``result`` may be a path to a result ``.npz`` (read with :func:`sgprob.results.load_result`, with
    ``truth`` passed on: a ground-truth file needs only ``joint_names`` and ``joints3d``),
    a :class:`~sgprob.results.TrackingResult`, or a mapping of result-file keys (what ``numpy.load``
    returns). Keys follow ``shared/spec/formats.md``; backend extras (``ess``, ``samples3d``, ...)
    are kept.
    """
    if isinstance(result, (str, os.PathLike)):
        from sgprob.results import load_result

        result = load_result(Path(result), truth=truth)
    if isinstance(result, Mapping) or hasattr(result, "files"):  # dict or numpy NpzFile
        return {k: np.asarray(result[k]) for k in (result.files if hasattr(result, "files") else result.keys())}
    if dataclasses.is_dataclass(result) and hasattr(result, "joints3d"):  # TrackingResult
        arrays = {f.name: getattr(result, f.name) for f in dataclasses.fields(result) if f.name != "extras"}
        arrays.update(getattr(result, "extras", None) or {})
        return {k: np.asarray(v) for k, v in arrays.items() if v is not None}
    raise InputError(f"expected a tracking result (path, TrackingResult or mapping), got {type(result).__name__}")


# ----------------------------------------------------------------------------------------------
# Latent map (Fig. 2 of Urtasun et al. 2005)


class LatentMap(NamedTuple):
    """Values of the latent-space log-likelihood on a regular grid.

    ``values[i, j]`` is ``-D/2 ln sigma^2(x) - |x|^2 / 2`` at ``x = (xs[j], ys[i], 0, ..., 0)``.
    """

    xs: np.ndarray  # (grid,)
    ys: np.ndarray  # (grid,)
    values: np.ndarray  # (grid, grid)
    D: int
    q: int


def _latent_box(X: np.ndarray, margin: float) -> tuple[float, float, float, float]:
    lo = X[:, :2].min(axis=0) if X.shape[1] >= 2 else np.array([X[:, 0].min(), 0.0])
    hi = X[:, :2].max(axis=0) if X.shape[1] >= 2 else np.array([X[:, 0].max(), 0.0])
    span = np.maximum(hi - lo, 1e-6)
    pad = margin * span
    return lo[0] - pad[0], hi[0] + pad[0], lo[1] - pad[1], hi[1] + pad[1]


def latent_map(prior: Any, grid: int = 200, margin: float = 0.15) -> LatentMap:
    """Evaluate ``-D/2 ln sigma^2(x) - |x|^2/2`` on a ``grid x grid`` lattice over the box around the training latents.

    The box spans the training latents' range in the first two latent dimensions, widened by
    ``margin`` times that range on every side. For ``q > 2`` the remaining dimensions are held at 0
    (a slice); for ``q == 1`` ``ys`` is ``[0]`` and ``values`` has one row.
    """
    prior = _unwrap_prior(prior)
    X = _training_latents(prior)
    grid = int(grid)
    if grid < 2:
        raise InputError(f"grid must be at least 2, got {grid}")
    q = X.shape[1]
    x0, x1, y0, y1 = _latent_box(X, margin)
    xs = np.linspace(x0, x1, grid)
    ys = np.linspace(y0, y1, grid) if q >= 2 else np.zeros(1)
    pts = np.zeros((ys.size, xs.size, q))
    pts[..., 0] = xs[None, :]
    if q >= 2:
        pts[..., 1] = ys[:, None]
    mean, var = prior.predict(pts.reshape(-1, q))
    D = int(np.asarray(mean).shape[-1])
    var = np.asarray(var, dtype=float).reshape(ys.size, xs.size)
    values = -0.5 * D * np.log(var) - 0.5 * np.sum(pts**2, axis=-1)
    return LatentMap(xs, ys, values, D, q)


def save_figure(fig, out: str | os.PathLike, **kwargs) -> Path:
    """Save ``fig`` at exactly ``out``: its extension names the format (none: PNG, the path kept as given); an
    extension matplotlib cannot write is an InputError naming the formats it can."""
    out = Path(out)
    formats = fig.canvas.get_supported_filetypes()
    ext = out.suffix.lower().lstrip(".")
    if ext and ext not in formats:
        raise InputError(f"{out}: cannot write a figure as '.{ext}' (use one of {', '.join(sorted(formats))})")
    fig.savefig(out, format=ext or "png", **kwargs)
    return out


def plot_latent(prior: Any, ax: Any = None, grid: int = 200, out: str | os.PathLike | None = None, *,
                margin: float = 0.15, title: str | None = None):
    """Draw the latent space of a pose prior as in Fig. 2 of Urtasun et al. (2005).

    Greyscale image (white = high) of ``-D/2 ln sigma^2(x) - |x|^2/2`` (``sigma^2`` the prior's
    predictive variance, ``D`` the pose dimension), training latents as red crosses and the active
    set (SGPLVM) as blue circles. ``prior`` is an ``SGPLVM``/``PPCA`` or a ``PriorBundle``.

    Returns the matplotlib ``Axes``; with ``out`` the figure is also saved there.
    """
    model = _unwrap_prior(prior)
    lm = latent_map(model, grid=grid, margin=margin)
    X = _training_latents(model)
    active = _active_indices(model)
    if ax is None:
        fig, ax = plt.subplots(figsize=(6, 5.2))
    else:
        fig = ax.figure
    kind = str(getattr(model, "kind", type(model).__name__))
    if lm.q >= 2:
        im = ax.imshow(lm.values, origin="lower", extent=(lm.xs[0], lm.xs[-1], lm.ys[0], lm.ys[-1]),
                       cmap="gray", aspect="auto", interpolation="nearest")
        fig.colorbar(im, ax=ax, label=r"$-\frac{D}{2}\ln\sigma^2(x)-\frac{1}{2}\|x\|^2$")
        ax.plot(X[:, 0], X[:, 1], "x", color="red", ms=5, mew=1.2, label="training latents")
        if active is not None and active.size:
            ax.plot(X[active, 0], X[active, 1], "o", mfc="none", mec="tab:blue", ms=8, mew=1.2, label="active set")
        ax.set_xlabel(r"$x_1$")
        ax.set_ylabel(r"$x_2$")
        ax.set_xlim(lm.xs[0], lm.xs[-1])
        ax.set_ylim(lm.ys[0], lm.ys[-1])
    else:
        ax.plot(lm.xs, lm.values[0], color="k")
        base = np.full(X.shape[0], lm.values.min())
        ax.plot(X[:, 0], base, "x", color="red", label="training latents")
        if active is not None and active.size:
            ax.plot(X[active, 0], base[active], "o", mfc="none", mec="tab:blue", ms=8, label="active set")
        ax.set_xlabel(r"$x_1$")
        ax.set_ylabel(r"$-\frac{D}{2}\ln\sigma^2(x)-\frac{1}{2}x^2$")
    if title is None:
        title = f"{kind} latent space (D={lm.D}, q={lm.q})"
        if lm.q > 2:
            title += f"\nslice at $x_3..x_{{{lm.q}}} = 0$"
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    if out is not None:
        save_figure(fig, out, dpi=120, bbox_inches="tight")
    return ax


# ----------------------------------------------------------------------------------------------
# Per-frame posterior bands


def _joint_indices(names: np.ndarray, joints: Sequence[str | int] | None, widths: np.ndarray | None) -> list[int]:
    names = [str(n) for n in names]
    if joints is None:
        if widths is not None:
            # The joints whose intervals are widest are the interesting ones to look at.
            order = np.argsort(-np.nanmean(widths, axis=(0, 2)))
            return [int(i) for i in order[:3]]
        return list(range(min(3, len(names))))
    out = []
    for j in joints:
        if isinstance(j, (int, np.integer)):
            if not 0 <= int(j) < len(names):
                raise InputError(f"joint index {j} out of range 0..{len(names) - 1}")
            out.append(int(j))
        elif str(j) in names:
            out.append(names.index(str(j)))
        else:
            raise InputError(f"unknown joint {j!r}; the result has {', '.join(names)}")
    if not out:
        raise InputError("joints must name at least one joint")
    return out


def plot_uncertainty(result: Any, truth: Any = None, joints: Sequence[str | int] | None = None,
                     out: str | os.PathLike | None = None, *, fps: float | None = None, axes: Any = None):
    """Per-frame 3D joint coordinates with the 5-95 % posterior band, against the truth when given.

    One row per joint, one column per world coordinate (x, y, z). ``result`` and ``truth`` are
    result files/objects (see :func:`result_arrays`); the truth's ``joints3d`` must have the same
    frame count and joints (matched by name). ``joints`` are names or indices (default: the three
    joints with the widest mean interval, or the first three without quantiles). With ``fps`` the
    horizontal axis is time in seconds, otherwise frame index. Returns the ``(n_joints, 3)`` axes
    array; with ``out`` the figure is saved.
    """
    res = result_arrays(result)
    if "joints3d" not in res:
        raise InputError("the result has no joints3d")
    est = np.asarray(res["joints3d"], dtype=float)
    if est.ndim != 3 or est.shape[2] != 3:
        raise InputError(f"joints3d must be (T, J, 3), got {est.shape}")
    T, J, _ = est.shape
    names = res.get("joint_names", np.array([f"joint{j}" for j in range(J)]))
    q05, q95 = res.get("joints3d_q05"), res.get("joints3d_q95")
    has_band = q05 is not None and q95 is not None
    idx = _joint_indices(names, joints, (q95 - q05) if has_band else None)
    gt = None
    if truth is not None:
        tr = result_arrays(truth, truth=True)
        gt_all = np.asarray(tr["joints3d"], dtype=float)
        if gt_all.shape[0] != T:
            raise InputError(f"truth has {gt_all.shape[0]} frames, result has {T}")
        tnames = [str(n) for n in tr.get("joint_names", names)]
        try:
            gt = gt_all[:, [tnames.index(str(names[j])) for j in idx]]
        except ValueError as exc:
            raise InputError(f"truth lacks a joint of the result: {exc}") from None
    t = np.arange(T) / fps if fps else np.arange(T)
    if axes is None:
        fig, axes = plt.subplots(len(idx), 3, figsize=(11, 2.2 * len(idx) + 0.6), sharex=True, squeeze=False)
    else:
        axes = np.asarray(axes).reshape(len(idx), 3)
        fig = axes[0, 0].figure
    for r, j in enumerate(idx):
        for c, coord in enumerate("xyz"):
            ax = axes[r, c]
            if has_band:
                ax.fill_between(t, q05[:, j, c], q95[:, j, c], color="tab:blue", alpha=0.25, lw=0, label="5-95 %")
            ax.plot(t, est[:, j, c], color="tab:blue", lw=1.2, label="estimate")
            if gt is not None:
                ax.plot(t, gt[:, r, c], color="k", lw=1.0, ls="--", label="truth")
            ax.set_ylabel(f"{names[j]} {coord} (m)", fontsize=8)
            ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)" if fps else "frame")
    axes[0, 0].legend(fontsize=7, loc="best")
    backend = str(res.get("backend", ""))
    note = "" if has_band else " (no quantiles in result)"
    fig.suptitle(f"per-frame joint coordinates{': ' + backend if backend else ''}{note}", fontsize=10)
    fig.tight_layout()
    if out is not None:
        save_figure(fig, out, dpi=110)
    return axes
