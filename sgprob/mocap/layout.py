"""PoseLayout: the split of a channel vector into the root block G and the pose vector y."""

from __future__ import annotations

import numpy as np

from sgprob.errors import FormatError, InputError

from .motion import Motion


class PoseLayout:
    """Maps channels ``(…, C)`` to ``G (…, 6)`` (the root's six channels, metres and radians, in
    channel-matrix order) and ``y (…, D)`` (the non-root rotation channels that vary in the
    training motion), and back; every other channel is held at a fixed value.

    Parameters
    ----------
    channel_names : (C,) str
        The skeleton's channel names (for checking and for naming the pose entries).
    g_index : (6,) int
        Columns of G in the channel matrix.
    y_index : (D,) int
        Columns of y in the channel matrix.
    fixed_values : (C,) float
        Values written into the remaining columns by :meth:`join` (the training median).
    """

    def __init__(self, channel_names, g_index, y_index, fixed_values):
        names = tuple(str(n) for n in channel_names)
        C = len(names)
        g = np.asarray(g_index)
        y = np.asarray(y_index)
        fixed = np.array(fixed_values, dtype=float)
        for label, idx, shape in (("g_index", g, (6,)), ("y_index", y, None)):
            if idx.ndim != 1 or (shape and idx.shape != shape) or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
                raise InputError(f"{label} must be a 1-D integer array{' of length 6' if shape else ''}, got {idx.shape}")
        g = g.astype(np.int64)
        y = y.astype(np.int64)
        both = np.concatenate([g, y])
        if both.size and (both.min() < 0 or both.max() >= C or len(np.unique(both)) != both.size):
            raise InputError("g_index and y_index must be distinct channel indices in range")
        if fixed.shape != (C,):
            raise InputError(f"fixed_values must have shape ({C},), got {fixed.shape}")
        if not np.all(np.isfinite(fixed)):
            raise InputError("fixed_values must be finite (NaN or inf found)")
        for a in (g, y, fixed):
            a.setflags(write=False)
        self.channel_names = names
        self.g_index = g
        self.y_index = y
        self.fixed_values = fixed
        mask = np.ones(C, bool)
        mask[both] = False
        self.fixed_index = np.flatnonzero(mask)

    @classmethod
    def from_motion(cls, motion: Motion, min_std: float = 1e-6) -> PoseLayout:
        """Layout of ``motion``: G = the root channels; y = non-root rotation channels with standard
        deviation over the frames greater than ``min_std`` (radians); fixed values = the per-channel
        median (exactly the value of a constant channel)."""
        if not isinstance(motion, Motion):
            raise InputError(f"motion must be a Motion, got {type(motion).__name__}")
        sk = motion.skeleton
        g = sk.root_channel_index
        std = motion.channels.std(axis=0)
        y = [ci for ci, c in enumerate(sk.channels) if c.joint != 0 and c.is_rotation and std[ci] > min_std]
        return cls(sk.channel_names, g, np.array(y, dtype=np.int64), np.median(motion.channels, axis=0))

    @property
    def n_channels(self) -> int:
        return len(self.channel_names)

    @property
    def dim(self) -> int:
        """D, the length of the pose vector y."""
        return len(self.y_index)

    @property
    def pose_names(self) -> tuple[str, ...]:
        """(D,) channel names of the entries of y."""
        return tuple(self.channel_names[i] for i in self.y_index)

    @property
    def root_names(self) -> tuple[str, ...]:
        """(6,) channel names of the entries of G."""
        return tuple(self.channel_names[i] for i in self.g_index)

    def split(self, channels):
        """``channels (T, C)`` or ``(C,)`` -> ``G (T, 6)``, ``y (T, D)`` (or ``(6,)``, ``(D,)``)."""
        ch = np.asarray(channels, dtype=float)
        if ch.ndim not in (1, 2) or ch.shape[-1] != self.n_channels:
            raise InputError(f"channels must have shape (T, {self.n_channels}) or ({self.n_channels},), got {ch.shape}")
        return ch[..., self.g_index], ch[..., self.y_index]

    def join(self, G, y):
        """Inverse of :meth:`split`: ``G (T, 6)|(6,)`` and ``y (T, D)|(D,)`` -> channels ``(T, C)|(C,)``
        with the fixed channels at :attr:`fixed_values`."""
        G = np.asarray(G, dtype=float)
        y = np.asarray(y, dtype=float)
        if G.ndim not in (1, 2) or G.shape[-1] != 6 or y.ndim != G.ndim or y.shape[-1] != self.dim or (
            G.ndim == 2 and G.shape[0] != y.shape[0]
        ):
            raise InputError(f"join expects G (T, 6) and y (T, {self.dim}) (or single frames), got {G.shape} and {y.shape}")
        out = np.broadcast_to(self.fixed_values, G.shape[:-1] + (self.n_channels,)).copy()
        out[..., self.g_index] = G
        out[..., self.y_index] = y
        return out

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for ``numpy.savez``; inverse of :meth:`from_arrays`."""
        return {
            "channel_names": np.array(self.channel_names, dtype=np.str_),
            "g_index": np.array(self.g_index),
            "y_index": np.array(self.y_index),
            "fixed_values": np.array(self.fixed_values),
        }

    @classmethod
    def from_arrays(cls, arrays, path=None) -> PoseLayout:
        """Rebuild from :meth:`to_arrays` output; FormatError naming the bad field."""
        for k in ("channel_names", "g_index", "y_index", "fixed_values"):
            if k not in arrays:
                raise FormatError("missing layout array", path=path, field=k)
        try:
            return cls(
                [str(n) for n in np.asarray(arrays["channel_names"]).reshape(-1)],
                np.asarray(arrays["g_index"]),
                np.asarray(arrays["y_index"]),
                np.asarray(arrays["fixed_values"]),
            )
        except (InputError, ValueError, TypeError) as e:
            raise FormatError(f"invalid layout arrays: {e}", path=path) from None

    def check_skeleton(self, skeleton) -> None:
        """InputError unless ``skeleton`` has exactly this layout's channels."""
        if tuple(skeleton.channel_names) != self.channel_names:
            raise InputError("the layout's channels do not match the skeleton's channels")

    def __eq__(self, other) -> bool:
        if not isinstance(other, PoseLayout):
            return NotImplemented
        a, b = self.to_arrays(), other.to_arrays()
        return all(a[k].shape == b[k].shape and np.array_equal(a[k], b[k]) for k in a)

    __hash__ = None

    def __repr__(self) -> str:
        return f"PoseLayout(C={self.n_channels}, G=6, D={self.dim})"
