"""Tracking results: the ``sgprob-result/1`` NPZ file, evaluation metrics against a ground truth, and the fit
of a result to its observations (:func:`image_fit`, which needs no ground truth).

The file layout is the table of ``shared/spec/formats.md``. Required keys: ``joint_names``, ``joints3d``,
``root``, ``backend``, ``prior``. Optional: ``joints3d_q05`` and ``joints3d_q95`` (both or neither), ``latent``,
``pose``, ``log_posterior``, ``runtime_s``. Every other array in the file is a backend-specific extra (``ess``,
``acceptance``, ``samples3d``, ...) and is kept in :attr:`TrackingResult.extras`. sgprob writes a ``format`` key
(``sgprob-result/1``) too; a reader refuses another format, but accepts a file without one, since the spec's
table - what other programs write - has no such key. A ground-truth file (:func:`load_result` with
``truth=True``, ``sgprob evaluate --truth``) needs only ``joint_names`` and ``joints3d``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from .errors import FormatError, InputError
from .npz import read_npz

__all__ = ["MISFIT_FACTOR", "RESULT_FORMAT", "TrackingResult", "evaluate", "expected_image_fit", "image_fit",
           "image_misfit", "load_result", "misfit_threshold"]

RESULT_FORMAT = "sgprob-result/1"
# A frame's keypoints are "misfit" when their RMS residual exceeds this many times √2 σ_e, the RMS that the
# likelihood's own noise gives at the true pose (docs/uncertainty.md, "Image fit").
MISFIT_FACTOR = 2.0

_REQUIRED_STRINGS = ("backend", "prior")
# name -> shape pattern; 'T', 'J' must agree across keys, 'q', 'D' are free, ints are fixed sizes.
_ARRAY_SHAPES: dict[str, tuple] = {
    "joints3d": ("T", "J", 3),
    "root": ("T", 6),
    "joints3d_q05": ("T", "J", 3),
    "joints3d_q95": ("T", "J", 3),
    "latent": ("T", "q"),
    "pose": ("T", "D"),
    "log_posterior": ("T",),
    "runtime_s": ("T",),
}
_OPTIONAL = ("joints3d_q05", "joints3d_q95", "latent", "pose", "log_posterior", "runtime_s")
_CORE_KEYS = frozenset({"format", "joint_names", *_REQUIRED_STRINGS, *_ARRAY_SHAPES})


def _check_shape(name: str, arr: np.ndarray, sizes: dict[str, int], fail) -> None:
    pattern = _ARRAY_SHAPES[name]
    if arr.ndim != len(pattern):
        raise fail(name, f"expected {len(pattern)} dimensions {pattern}, got shape {arr.shape}")
    for axis, (want, got) in enumerate(zip(pattern, arr.shape)):
        if isinstance(want, int):
            if got != want:
                raise fail(name, f"axis {axis} must have size {want}, got shape {arr.shape}")
        elif want in ("T", "J") and sizes.setdefault(want, got) != got:
            raise fail(name, f"has {got} along axis {axis} where other keys have {want}={sizes[want]}")


@dataclass(eq=False)
class TrackingResult:
    """Per-frame tracking output (or ground truth) for T frames and J joints.

    Attributes:
        joint_names: (J,) joint names of the model's skeleton.
        joints3d: (T, J, 3) point estimate, metres, world frame (NaN allowed for failed frames).
        root: (T, 6) root position (m) and rotation vector (rad).
        backend: e.g. 'map', 'mcmc', 'pf', 'truth'.
        prior: e.g. 'sgplvm', 'pca', 'none'.
        joints3d_q05, joints3d_q95: (T, J, 3) marginal 5 %/95 % posterior quantiles, or None.
        latent: (T, q) latent positions, or None.
        pose: (T, D) joint-angle vectors, radians, or None.
        log_posterior: (T,) log posterior at the point estimate, or None.
        runtime_s: (T,) wall-clock seconds per frame, or None.
        extras: backend-specific plain arrays (no object dtype), saved under their own keys.
    """

    joint_names: Any
    joints3d: Any
    root: Any
    backend: str
    prior: str
    joints3d_q05: Any = None
    joints3d_q95: Any = None
    latent: Any = None
    pose: Any = None
    log_posterior: Any = None
    runtime_s: Any = None
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        self._validate(lambda name, message: InputError(f"TrackingResult.{name}: {message}"))

    def _validate(self, fail) -> None:
        try:
            names = np.asarray(self.joint_names)
        except ValueError:
            raise fail("joint_names", "expected a 1-D array of strings") from None
        if names.ndim != 1 or names.dtype.kind not in "U" or names.size == 0:
            raise fail("joint_names", f"expected a non-empty 1-D array of strings, got {names.dtype} {names.shape}")
        if len(set(names.tolist())) != names.shape[0]:
            raise fail("joint_names", "joint names must be unique")
        self.joint_names = names.astype(str)
        for name in _REQUIRED_STRINGS:
            value = getattr(self, name)
            if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind == "U":
                value = str(value)
            if not isinstance(value, str):
                raise fail(name, f"expected a string, got {type(value).__name__}")
            setattr(self, name, value)
        sizes: dict[str, int] = {"J": names.shape[0]}
        for name in _ARRAY_SHAPES:
            value = getattr(self, name)
            if value is None:
                if name not in _OPTIONAL:
                    raise fail(name, "missing")
                continue
            try:
                arr = np.asarray(value)
            except ValueError:  # ragged nested sequences
                raise fail(name, "expected a rectangular array of numbers") from None
            if arr.dtype.kind not in "fiu":
                raise fail(name, f"expected real numbers, got dtype {arr.dtype}")
            arr = arr.astype(np.float64)
            _check_shape(name, arr, sizes, fail)
            setattr(self, name, arr)
        if (self.joints3d_q05 is None) != (self.joints3d_q95 is None):
            raise fail("joints3d_q95" if self.joints3d_q95 is None else "joints3d_q05",
                       "the 5 % and 95 % quantiles come together; only one is present")
        extras = {}
        for key, value in dict(self.extras).items():
            if not isinstance(key, str) or not key or key in _CORE_KEYS:
                raise fail("extras", f"invalid extra key {key!r} (empty or clashes with a result key)")
            arr = np.asarray(value)
            if arr.dtype.kind not in "biufcUSMm":
                raise fail(f"extras[{key!r}]", f"must be a plain array (no objects), got dtype {arr.dtype}")
            extras[key] = arr
        self.extras = extras

    @property
    def n_frames(self) -> int:
        return self.joints3d.shape[0]

    def save(self, path: str | PathLike) -> Path:
        """Write the result as an ``sgprob-result/1`` NPZ file at exactly ``path``; returns the path."""
        arrays: dict[str, np.ndarray] = {
            "format": np.str_(RESULT_FORMAT),
            "joint_names": self.joint_names.astype(np.str_),
            "backend": np.str_(self.backend),
            "prior": np.str_(self.prior),
        }
        for name in _ARRAY_SHAPES:
            value = getattr(self, name)
            if value is not None:
                arrays[name] = value
        if self.latent is None:
            # The spec's table has a latent for every result: a track without a prior has none, (T, 0).
            arrays["latent"] = np.zeros((self.n_frames, 0))
        arrays.update(self.extras)
        path = Path(path)
        # Through a file object numpy does not append '.npz', so the caller's name is kept.
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)
        return path


def load_result(path: str | PathLike, truth: bool = False) -> TrackingResult:
    """Read an ``sgprob-result/1`` NPZ file, raising FormatError naming the field on any problem.

    ``truth``: the file is a ground truth (e.g. from another program), of which only ``joint_names`` and
    ``joints3d`` are needed; a missing ``backend`` reads as ``"truth"``, ``prior`` as ``"none"`` and ``root``
    as NaN (``evaluate`` does not use it). The keys present are validated as in a result.
    """

    def fail(name, message):
        return FormatError(message, path=path, field=name or None)

    try:
        data = read_npz(path)
    except FileNotFoundError:
        raise FormatError("no such file", path=path) from None
    fmt = data.get("format")
    if fmt is not None and (fmt.dtype.kind != "U" or fmt.ndim != 0 or str(fmt) != RESULT_FORMAT):
        raise fail("format", f"expected {RESULT_FORMAT!r}, got {fmt!r}")
    if truth:
        data = {"backend": np.str_("truth"), "prior": np.str_("none"), **data}
        if "root" not in data and isinstance(data.get("joints3d"), np.ndarray) and data["joints3d"].ndim == 3:
            data["root"] = np.full((data["joints3d"].shape[0], 6), np.nan)
    kwargs: dict[str, Any] = {}
    for name in ("joint_names", *_REQUIRED_STRINGS, *_ARRAY_SHAPES):
        if name in data:
            kwargs[name] = data[name]
        elif name not in _OPTIONAL:
            raise fail(name, "missing")
    for name in _REQUIRED_STRINGS:
        value = kwargs[name]
        if value.dtype.kind != "U" or value.ndim != 0:
            raise fail(name, f"expected a string, got {value.dtype} array of shape {value.shape}")
    latent = kwargs.get("latent")
    if isinstance(latent, np.ndarray) and latent.ndim == 2 and latent.shape[1] == 0:
        del kwargs["latent"]          # written for a track without a prior (see TrackingResult.save)
    extras = {key: value for key, value in data.items() if key not in _CORE_KEYS}
    result = TrackingResult.__new__(TrackingResult)
    for name in TrackingResult.__dataclass_fields__:
        setattr(result, name, kwargs.get(name))
    result.extras = extras
    result._validate(fail)
    return result


# ---------------------------------------------------------------------------------------- evaluation
def evaluate(truth: TrackingResult, result: TrackingResult) -> dict[str, Any]:
    """Compare a result with the ground truth; errors in millimetres.

    Joints are matched by name (the truth must contain every joint of the result). Entries where either
    side is NaN are left out; ``frames_evaluated`` counts frames with at least one valid joint.

    Returns a JSON-ready dict:
        ``mpjpe_mm`` mean per-joint position error over all joints and frames;
        ``root_relative_mpjpe_mm`` the same after subtracting the root joint ('root' if both have it,
        else the result's first joint) from both; ``per_joint_mpjpe_mm`` {name: mm};
        ``worst_frame`` and ``worst_frame_mpjpe_mm``; and, when the result has quantiles,
        ``coverage_90`` (fraction of true coordinates inside [q05, q95]), ``per_joint_coverage_90`` and
        ``mean_interval_width_mm``.
    """
    names = list(result.joint_names)
    truth_names = list(truth.joint_names)
    missing = [n for n in names if n not in truth_names]
    if missing:
        listed = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise InputError(f"the truth lacks {len(missing)} of the result's {len(names)} joints: {listed}")
    if truth.n_frames != result.n_frames:
        raise InputError(f"truth has {truth.n_frames} frames, result has {result.n_frames}")
    idx = np.array([truth_names.index(n) for n in names])
    true = truth.joints3d[:, idx]
    est = result.joints3d
    root = names.index("root") if "root" in names else 0

    err = np.linalg.norm(est - true, axis=-1) * 1000.0  # (T, J), NaN where either side is missing
    rel_err = np.linalg.norm((est - est[:, root:root + 1]) - (true - true[:, root:root + 1]), axis=-1) * 1000.0
    valid = np.isfinite(err)
    if not np.any(valid):
        raise InputError("no frame has both a true and an estimated joint position")
    rel_valid = np.isfinite(rel_err)
    frame_ok = valid.any(axis=1)
    per_frame = np.where(frame_ok, np.where(valid, err, 0.0).sum(1) / np.maximum(valid.sum(1), 1), -np.inf)
    worst = int(np.argmax(per_frame))
    joint_counts = valid.sum(axis=0)
    per_joint = np.where(joint_counts > 0, np.where(valid, err, 0.0).sum(0) / np.maximum(joint_counts, 1), np.nan)
    metrics: dict[str, Any] = {
        "frames": int(result.n_frames),
        "frames_evaluated": int(frame_ok.sum()),
        "joints": len(names),
        "mpjpe_mm": float(err[valid].mean()),
        "root_relative_mpjpe_mm": float(rel_err[rel_valid].mean()) if rel_valid.any() else float("nan"),
        "per_joint_mpjpe_mm": {n: float(v) for n, v in zip(names, per_joint)},
        "worst_frame": worst,
        "worst_frame_mpjpe_mm": float(per_frame[worst]),
    }
    if result.joints3d_q05 is not None:
        lo, hi = result.joints3d_q05, result.joints3d_q95
        ok = np.isfinite(lo) & np.isfinite(hi) & np.isfinite(true)
        inside = (true >= lo) & (true <= hi)
        per_joint_ok = ok.sum(axis=(0, 2))
        metrics["coverage_90"] = float(inside[ok].mean()) if ok.any() else float("nan")
        covered = (inside & ok).sum(axis=(0, 2))
        metrics["per_joint_coverage_90"] = {
            n: float(covered[j] / per_joint_ok[j]) if per_joint_ok[j] else float("nan") for j, n in enumerate(names)
        }
        metrics["mean_interval_width_mm"] = float((hi - lo)[ok].mean() * 1000.0) if ok.any() else float("nan")
    return metrics


def image_fit(result: TrackingResult, observations) -> np.ndarray:
    """``(T,)`` RMS pixel distance, per frame, between the observed keypoints and the projection of the
    result's point estimate ``joints3d``: a check of the fit that needs no ground truth.

    Keypoints with confidence 0 or a NaN position are left out; a frame with none (or whose estimate has
    non-finite keypoint positions) gives NaN. Under the likelihood's noise model (σ_e per coordinate) the
    true pose has an RMS of about ``√2 σ_e``; frames far above it are ones the model could not make match the
    image (:func:`image_misfit`): a motion outside the prior's range, another skeleton, mislabelled keypoints.
    An image-consistent wrong answer (the depth or mirror ambiguities of one view) fits as well as the truth.
    """
    names = [str(n) for n in result.joint_names]
    unknown = [k for k in observations.keypoints if k not in names]
    if unknown:
        raise InputError(f"the result has no joints named {unknown} (the observations' keypoints)")
    T = len(observations.uv)
    if result.n_frames != T:
        raise InputError(f"the result has {result.n_frames} frames, the observations {T}")
    points = result.joints3d[:, [names.index(k) for k in observations.keypoints]]
    finite = np.all(np.isfinite(points), axis=-1)
    projected = observations.camera.project(np.where(finite[..., None], points, 0.0))
    sq = np.sum((projected - observations.uv) ** 2, axis=-1)
    visible = ~observations.missing & np.isfinite(sq)
    counts = visible.sum(axis=1)
    rms = np.sqrt(np.where(visible, sq, 0.0).sum(axis=1) / np.maximum(counts, 1))
    return np.where((counts > 0) & np.all(finite | ~visible, axis=1), rms, np.nan)


def expected_image_fit(sigma_px: float) -> float:
    """The :func:`image_fit` (px) the likelihood's own noise gives at the true pose, on average: ``√2 · sigma_px``."""
    return np.sqrt(2.0) * float(sigma_px)


def misfit_threshold(sigma_px: float) -> float:
    """The :func:`image_fit` (px) above which a frame is a misfit: ``MISFIT_FACTOR`` times :func:`expected_image_fit`."""
    return MISFIT_FACTOR * expected_image_fit(sigma_px)


def image_misfit(rms_px, sigma_px: float) -> np.ndarray:
    """``(T,)`` bool: frames whose :func:`image_fit` exceeds :func:`misfit_threshold` (NaN: False)."""
    rms_px = np.asarray(rms_px, dtype=float)
    return np.nan_to_num(rms_px, nan=0.0) > misfit_threshold(sigma_px)
