"""A motion: a skeleton plus a channel matrix sampled at a fixed frame rate."""

from __future__ import annotations

import numpy as np

from sgprob.errors import InputError

from .skeleton import Skeleton


class Motion:
    """Channel values over time for one skeleton.

    Attributes
    ----------
    skeleton : Skeleton
    channels : (T, C) float
        Radians and metres, columns in ``skeleton.channels`` order (read-only array).
    fps : float
        Frames per second.
    source : str
        Where the motion came from (file path, trial name), for messages and reports.
    """

    def __init__(self, skeleton: Skeleton, channels, fps: float, source: str = ""):
        if not isinstance(skeleton, Skeleton):
            raise InputError(f"skeleton must be a Skeleton, got {type(skeleton).__name__}")
        ch = np.array(channels, dtype=float)
        if ch.ndim != 2 or ch.shape[1] != skeleton.n_channels:
            raise InputError(f"channels must have shape (T, {skeleton.n_channels}), got {ch.shape}")
        if not np.all(np.isfinite(ch)):
            raise InputError("channels must be finite")
        fps = float(fps)
        if not (np.isfinite(fps) and fps > 0):
            raise InputError(f"fps must be positive and finite, got {fps}")
        ch.setflags(write=False)
        self.skeleton = skeleton
        self.channels = ch
        self.fps = fps
        self.source = str(source)

    @property
    def n_frames(self) -> int:
        return self.channels.shape[0]

    def __len__(self) -> int:
        return self.n_frames

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self.skeleton.channel_names

    def positions(self) -> np.ndarray:
        """Joint positions of every frame, ``(T, J, 3)`` metres."""
        return self.skeleton.forward(self.channels)

    def frames(self, start: int | None = None, stop: int | None = None, step: int | None = None) -> Motion:
        """Frames ``start:stop:step`` (Python slice semantics) as a new Motion with ``fps / step``."""
        step_ = 1 if step is None else int(step)
        if step_ <= 0:
            raise InputError(f"step must be a positive integer, got {step}")
        ch = self.channels[slice(start, stop, step_)]
        if ch.shape[0] == 0:
            raise InputError(f"frames({start}, {stop}, {step}) selects no frame of {self.n_frames}")
        return Motion(self.skeleton, ch, self.fps / step_, self.source)

    def with_skeleton(self, skeleton: Skeleton) -> Motion:
        """The same channel values on another skeleton with identical channels (e.g.
        ``skeleton.scaled(f)``: longer bones, same root trajectory)."""
        if not isinstance(skeleton, Skeleton) or skeleton.channel_names != self.skeleton.channel_names:
            raise InputError("with_skeleton needs a skeleton with the same channels")
        return Motion(skeleton, self.channels, self.fps, self.source)

    def __repr__(self) -> str:
        return f"Motion({self.n_frames} frames at {self.fps:g} fps, {self.skeleton!r}, source={self.source!r})"


def load_motion(*, asf=None, amc=None, bvh=None) -> Motion:
    """Read a motion from either ``bvh=`` or the pair ``asf=`` + ``amc=``."""
    from .asf import read_amc, read_asf
    from .bvh import read_bvh

    if bvh is not None:
        if asf is not None or amc is not None:
            raise InputError("give either bvh= or asf= and amc=, not both")
        return read_bvh(bvh)
    if asf is None or amc is None:
        raise InputError("give either bvh= or both asf= and amc=")
    return read_amc(amc, read_asf(asf))
