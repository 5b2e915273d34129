"""Reader for GPmat's pre-parsed CMU channel matrices (``cmu35WalkJog.mat``).

The file (built by GPmat ``lvmLoadData('cmu35WalkJog')``) holds raw AMC values - root
translation in ASF length units, angles in degrees - for every 4th AMC frame (30 fps):
``Y`` (N, C) with one-hot sequence labels ``lbls`` (N, S), and ``Ytest`` / ``lblstest``.
Columns follow the ASF ``:bonedata`` order skipping dof-less bones, which is the channel order
:func:`sgprob.mocap.read_asf` produces for the CMU skeletons.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgprob.errors import DataNotFoundError, FormatError, InputError

from .motion import Motion
from .skeleton import Skeleton

# Trial names of cmu35WalkJog.mat, in label-column order (see the data README).
CMU35_TRAIN_TRIALS = tuple(
    [f"35_{i:02d}" for i in range(1, 18)]
    + [f"35_{i:02d}" for i in range(19, 27)]
    + ["35_28"]
    + [f"35_{i:02d}" for i in range(30, 35)]
)
CMU35_TEST_TRIALS = ("35_18", "35_29")
GPMAT_FPS = 30.0


def _segments(Y, L, path, yname, lname):
    """Split rows of ``Y`` by the one-hot labels ``L`` -> list of (S,) row blocks."""
    if Y.ndim != 2 or L.ndim != 2 or L.shape[0] != Y.shape[0]:
        raise FormatError(f"{yname} {Y.shape} and {lname} {L.shape} do not match", path=path, field=lname)
    if not np.all((L == 0) | (L == 1)) or not np.all(L.sum(axis=1) == 1):
        raise FormatError("labels must be one-hot (one 1 per row)", path=path, field=lname)
    out = []
    for s in range(L.shape[1]):
        rows = np.flatnonzero(L[:, s])
        if rows.size == 0 or rows[-1] - rows[0] + 1 != rows.size:
            raise FormatError(f"sequence {s} is empty or not contiguous", path=path, field=lname)
        out.append(Y[rows])
    return out


def read_gpmat_mat(path, skeleton: Skeleton, trial=None, fps: float = GPMAT_FPS):
    """Read a GPmat CMU channel matrix as Motions (radians, metres) of ``skeleton``.

    ``trial``: None -> list of every training sequence (``Y``); an int -> that training sequence
    (0-based); a str -> the sequence of that name (``"35_01"``; test sequences ``"35_18"``,
    ``"35_29"`` too) when the file has the cmu35WalkJog layout (31 + 2 sequences); otherwise
    sequences are named ``train_<k>`` / ``test_<k>``. ``skeleton`` must come from the matching
    ASF file (its ``length_unit`` converts the root translation; angles are degrees).
    """
    import scipy.io

    p = Path(path)
    if not p.exists():
        raise DataNotFoundError(f"{p}: no such file")
    if not isinstance(skeleton, Skeleton):
        raise InputError(f"skeleton must be a Skeleton, got {type(skeleton).__name__}")
    try:
        d = scipy.io.loadmat(str(p))
    except Exception as e:  # noqa: BLE001 - scipy raises several unrelated types for corrupt files
        raise FormatError(f"not a readable MATLAB file: {e}", path=p) from None
    for k in ("Y", "lbls"):
        if k not in d:
            raise FormatError("missing variable", path=p, field=k)
    Y = np.asarray(d["Y"], dtype=float)
    C = skeleton.n_channels
    if Y.ndim != 2 or Y.shape[1] != C:
        raise FormatError(f"Y has shape {Y.shape}, the skeleton has {C} channels", path=p, field="Y")
    if not np.all(np.isfinite(Y)):
        raise FormatError("non-finite values", path=p, field="Y")
    train = _segments(Y, np.asarray(d["lbls"]), p, "Y", "lbls")
    test = []
    if "Ytest" in d and "lblstest" in d:
        Yt = np.asarray(d["Ytest"], dtype=float)
        if Yt.ndim != 2 or Yt.shape[1] != C or not np.all(np.isfinite(Yt)):
            raise FormatError(f"Ytest must be finite with {C} columns, got {Yt.shape}", path=p, field="Ytest")
        test = _segments(Yt, np.asarray(d["lblstest"]), p, "Ytest", "lblstest")
    if len(train) == len(CMU35_TRAIN_TRIALS) and len(test) in (0, len(CMU35_TEST_TRIALS)):
        train_names = list(CMU35_TRAIN_TRIALS)
        test_names = list(CMU35_TEST_TRIALS)[: len(test)]
    else:
        train_names = [f"train_{k}" for k in range(len(train))]
        test_names = [f"test_{k}" for k in range(len(test))]

    factors = np.array([skeleton.angle_unit if c.is_rotation else skeleton.length_unit for c in skeleton.channels])

    def make(block, name):
        with np.errstate(over="ignore"):
            channels = block * factors
        if not np.all(np.isfinite(channels)):
            raise FormatError("values overflow after unit conversion", path=p, field="Y")
        return Motion(skeleton, channels, fps, source=f"{p}#{name}")

    if trial is None:
        return [make(b, n) for b, n in zip(train, train_names)]
    if isinstance(trial, (int, np.integer)) and not isinstance(trial, bool):
        if not 0 <= trial < len(train):
            raise InputError(f"trial index {trial} out of range 0..{len(train) - 1}")
        return make(train[trial], train_names[trial])
    if isinstance(trial, str):
        named = dict(zip(train_names + test_names, train + test))
        if trial not in named:
            raise InputError(f"unknown trial {trial!r}; this file has {', '.join(named)}")
        return make(named[trial], trial)
    raise InputError(f"trial must be None, an int or a str, got {type(trial).__name__}")
