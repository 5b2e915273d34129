"""From a motion-capture exemplar to a prior bundle: frame selection, pose layout, model fit."""

from __future__ import annotations

import numpy as np

from sgprob.errors import InputError
from sgprob.mocap import Motion, PoseLayout
from sgprob.models import PPCA, SGPLVM, PriorBundle

PRIOR_CLASSES = {"sgplvm": SGPLVM, "pca": PPCA}

# Training poses beyond which a tracking prior's active set stops growing: the largest set measured
# (docs/tracking.md, "Every training pose active"); a prediction costs O(M²).
TRACKING_ACTIVE_MAX = 140


def tracking_active_size(n_poses: int) -> int:
    """Active points of a prior learned for tracking: every training pose (the SGPLVM fit leaves out
    repeated poses), up to ``TRACKING_ACTIVE_MAX``.

    Not ``SGPLVM.fit``'s own default, ``min(N, 18)``, which was chosen for held-out reconstruction through
    ``argmin_x L(x, y)`` (docs/prior.md). In tracking the image pins the pose and the prior pulls it onto the
    exemplar's poses; with all 35 poses of the default exemplar active the walk tracks fell from 84 to 54 mm
    (mean of 12 runs), on six walk trials never used to choose it from 87 to 60 mm, and golf stayed about level
    (127 → 131 mm on seeds 0-2, 159 → 141 on seeds 3-4; docs/tracking.md, "Every training pose active").
    """
    return int(min(n_poses, TRACKING_ACTIVE_MAX))


def training_frames(n_frames: int, start: int = 0, stop: int | None = None, n_poses: int | None = None) -> np.ndarray:
    """Indices of frames ``start..stop-1`` evenly subsampled to ``n_poses`` (all of them when None)."""
    stop = n_frames if stop is None else stop
    if not 0 <= start < stop <= n_frames:
        raise InputError(f"frames {start}:{stop} are outside the motion's 0:{n_frames}")
    if n_poses is None:
        return np.arange(start, stop)
    if not 2 <= n_poses <= stop - start:
        raise InputError(f"--poses must be between 2 and the {stop - start} frames selected, got {n_poses}")
    return np.unique(np.round(np.linspace(start, stop - 1, n_poses)).astype(int))


def train_prior(
    motion: Motion,
    start: int = 0,
    stop: int | None = None,
    n_poses: int | None = None,
    kind: str = "sgplvm",
    latent_dim: int = 2,
    active_set: int | None = None,
    rng=None,
    **fit_options,
) -> PriorBundle:
    """Learn a pose prior from frames ``start..stop-1`` of ``motion`` (its own frame indices).

    The pose vector y holds the non-root rotation channels that vary over the selected frames
    (:class:`~sgprob.mocap.PoseLayout`); the root channels of the same frames are kept in the bundle's
    ``meta['training_root']`` (N, 6) for the trackers' dynamics. ``active_set`` defaults to
    :func:`tracking_active_size` (the bundle is for tracking).
    """
    if kind not in PRIOR_CLASSES:
        raise InputError(f"kind must be one of {sorted(PRIOR_CLASSES)}, got {kind!r}")
    frames = training_frames(motion.n_frames, start, stop, n_poses)
    selected = Motion(motion.skeleton, motion.channels[frames], motion.fps, motion.source)
    layout = PoseLayout.from_motion(selected)
    root, poses = layout.split(selected.channels)
    if active_set is None:
        active_set = tracking_active_size(len(poses))
    prior = PRIOR_CLASSES[kind]().fit(poses, latent_dim=latent_dim, active_set=active_set, rng=rng, **fit_options)
    meta = {
        "source": str(motion.source),
        "frames": frames,
        "fps": float(motion.fps),
        "training_root": root,
    }
    return PriorBundle(prior, motion.skeleton, layout, poses, meta)
