"""Model files: ``sgprob-model/1`` NPZ (no pickles).

Keys: ``format`` = 'sgprob-model/1'; ``prior/<name>`` the prior's ``to_arrays()`` (``prior/kind``
is 'sgplvm' or 'pca'); ``skeleton/<name>`` and ``layout/<name>`` the skeleton's and pose layout's
``to_arrays()``; ``training_poses (N,D)`` radians; ``meta/<name>`` free-form scalars, strings or
arrays. ``load_model`` validates every field and raises FormatError naming it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from sgprob.errors import DataNotFoundError, FormatError, InputError
from sgprob.models.pca import PPCA
from sgprob.models.sgplvm import SGPLVM
from sgprob.npz import read_npz

FORMAT = "sgprob-model/1"
PRIOR_KINDS = {"sgplvm": SGPLVM, "pca": PPCA}


class PriorBundle(NamedTuple):
    """Everything a tracker needs from a model file."""

    prior: Any
    skeleton: Any
    layout: Any
    training_poses: np.ndarray
    meta: dict


def _mocap_classes():
    """(Skeleton, PoseLayout); imported late so the models do not depend on mocap."""
    from sgprob.mocap import PoseLayout, Skeleton

    return Skeleton, PoseLayout


def save_model(path, prior, skeleton, layout, training_poses, meta: dict | None = None):
    """Write a model file. ``training_poses (N,D)`` radians; ``meta`` maps names to scalars,
    strings or numeric arrays."""
    if getattr(prior, "kind", None) not in PRIOR_KINDS:
        raise InputError(f"prior must be an SGPLVM or PPCA, got {type(prior).__name__}")
    poses = np.asarray(training_poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != prior.pose_dim:
        raise InputError(f"training_poses must have shape (N, {prior.pose_dim}), "
                         f"got {poses.shape}")
    out = {"format": np.str_(FORMAT), "training_poses": poses}
    for prefix, arrays in (("prior", prior.to_arrays()), ("skeleton", skeleton.to_arrays()),
                           ("layout", layout.to_arrays())):
        out.update({f"{prefix}/{k}": np.asarray(v) for k, v in arrays.items()})
    for k, v in (meta or {}).items():
        arr = np.asarray(v)
        if arr.dtype.kind not in "biufU":
            raise InputError(f"meta[{k!r}] must be a number, string or numeric array")
        out[f"meta/{k}"] = arr
    # Through a file object numpy does not append '.npz', so the file is at exactly the path given.
    with open(path, "wb") as stream:
        np.savez(stream, **out)


def load_model(path) -> PriorBundle:
    """Read and validate a model file written by :func:`save_model`."""
    try:
        data = read_npz(path)
    except FileNotFoundError:
        raise DataNotFoundError(f"{path}: no such model file") from None

    def fail(field, msg):
        raise FormatError(msg, path=path, field=field)

    if "format" not in data:
        fail("format", "missing key")
    if data["format"].dtype.kind != "U" or str(data["format"]) != FORMAT:
        fail("format", f"expected '{FORMAT}', got {data['format']!r}")

    def group(prefix):
        return {k[len(prefix) + 1:]: v for k, v in data.items() if k.startswith(prefix + "/")}

    prior = _load_prior(group("prior"), fail)
    poses = _array(data, "training_poses", fail, ndim=2)
    if poses.shape[1] != prior.pose_dim:
        fail("training_poses", f"expected {prior.pose_dim} columns, got {poses.shape[1]}")
    Skeleton, PoseLayout = _mocap_classes()
    parts = []
    for prefix, cls in (("skeleton", Skeleton), ("layout", PoseLayout)):
        arrays = group(prefix)
        if not arrays:
            fail(prefix, "missing")
        try:
            parts.append(cls.from_arrays(arrays))
        except FormatError as exc:
            fail(f"{prefix}/{exc.field}" if exc.field else prefix, exc.reason)
        except (InputError, KeyError, ValueError, TypeError, IndexError) as exc:
            fail(prefix, f"invalid: {exc}")
    skeleton, layout = parts
    names = getattr(layout, "pose_names", None)
    if names is not None and len(names) != prior.pose_dim:
        fail("layout", f"has {len(names)} pose dimensions, the prior {prior.pose_dim}")
    meta = {k: (v.item() if v.ndim == 0 else v) for k, v in group("meta").items()}
    _check_meta(meta, len(poses), fail)
    return PriorBundle(prior, skeleton, layout, poses, meta)


def _check_meta(meta: dict, n_poses: int, fail) -> None:
    """The metadata the trackers use (``sgprob train`` writes them; a model made by hand may lack them)."""
    if "fps" in meta:
        fps = meta["fps"]
        if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
            fail("meta/fps", f"must be a positive frame rate, got {fps!r}")
    if "frames" in meta:
        frames = np.asarray(meta["frames"])
        if frames.shape != (n_poses,) or frames.dtype.kind not in "iuf" or not np.all(np.isfinite(frames)) \
                or np.any(np.diff(frames) <= 0):
            fail("meta/frames", f"must be {n_poses} increasing frame indices, one per training pose")
    if "training_root" in meta:
        root = np.asarray(meta["training_root"])
        if root.shape != (n_poses, 6) or root.dtype.kind not in "iuf" or not np.all(np.isfinite(root)):
            fail("meta/training_root", f"must be finite root channels of shape ({n_poses}, 6), got "
                                       f"{root.dtype} {root.shape}")


def _array(d, key, fail, ndim=None, shape=None, kind="f", prefix=""):
    name = prefix + key
    if key not in d:
        fail(name, "missing key")
    a = d[key]
    if kind == "f":
        if a.dtype.kind not in "iuf":
            fail(name, f"expected numbers, got dtype {a.dtype}")
        a = a.astype(float)
        if not np.all(np.isfinite(a)):
            fail(name, "contains NaN/inf")
    elif kind == "i" and a.dtype.kind not in "iu":
        fail(name, f"expected integers, got dtype {a.dtype}")
    elif kind == "b" and a.dtype.kind != "b":
        fail(name, f"expected booleans, got dtype {a.dtype}")
    if ndim is not None and a.ndim != ndim:
        fail(name, f"expected {ndim} dimensions, got shape {a.shape}")
    if shape is not None and a.shape != shape:
        fail(name, f"expected shape {shape}, got {a.shape}")
    return a


def _load_prior(d, fail):
    if "kind" not in d:
        fail("prior/kind", "missing key")
    kind = str(d["kind"])
    if kind not in PRIOR_KINDS:
        fail("prior/kind", f"unknown prior kind {kind!r} (expected one of {sorted(PRIOR_KINDS)})")

    def arr(key, **kw):
        return _array(d, key, fail, prefix="prior/", **kw)

    X = arr("X", ndim=2)
    Y = arr("Y", ndim=2)
    N, q = X.shape
    D = Y.shape[1]
    if Y.shape[0] != N:
        fail("prior/Y", f"expected {N} rows (as prior/X), got {Y.shape[0]}")
    W = arr("W", shape=(D,))
    if np.any(W <= 0):
        fail("prior/W", "scales must be positive")
    arr("mean", shape=(D,))
    arr("dropped", shape=(D,), kind="b")
    if kind == "sgplvm":
        active = arr("active", ndim=1, kind="i")
        if len(active) == 0 or active.min() < 0 or active.max() >= N:
            fail("prior/active", f"indices must lie in [0, {N})")
        if len(np.unique(active)) != len(active):
            fail("prior/active", "indices must be distinct")
        for k in ("alpha", "beta", "gamma"):
            if arr(k, shape=()) <= 0:
                fail(f"prior/{k}", "must be positive")
    else:
        arr("W_pca", shape=(D, q))
        if arr("sigma2", shape=()) <= 0:
            fail("prior/sigma2", "must be positive")
    try:
        return PRIOR_KINDS[kind].from_arrays(d)
    except np.linalg.LinAlgError as exc:
        fail("prior", f"parameters give a singular model ({exc})")
