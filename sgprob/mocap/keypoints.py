"""Compiled forward kinematics of a few keypoint joints: positions ``(B, K, 3)`` and their Jacobian.

The image term of the tracking posterior evaluates the kinematics thousands of times per frame: one
point at a time in the MAP search, 16 walkers at a time in the MCMC's Hamiltonian move, thousands of
particles in the particle filter. Vectorised numpy pays a fixed cost per operation (at 16 walkers the
stacked 3x3 products of a numpy version cost ~1.2 ms per Jacobian, almost all of it per-call overhead),
so these loops are compiled with numba: the same kinematics as :class:`~sgprob.mocap.skeleton.Skeleton`
(``R_j = R_parent C_j M_j(θ) C_jᵀ``, ``M_j = R_{a1} R_{a2} …``, ``p_j = p_parent + (R_j | R_parent) · offset_j``),
restricted to the keypoints and their ancestors, one walker after another. Right-multiplying by an
elementary rotation about axis a only mixes the other two columns, so no 3x3 product is formed for it.
The Jacobian of keypoint k with respect to a rotation channel is ``axis × (p_k − pivot)``, with the
channel's world axis and the point it turns about; with respect to a translation channel it is the
channel's world axis. A test checks both against the skeleton's own kinematics.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["KeypointKinematics", "channel_derivatives", "world_frames"]


class KeypointKinematics:
    """Positions and Jacobian of keypoint joints ``keypoints (K,)`` of ``skeleton``, with respect to the
    channels ``channels (n,)`` (indices into the skeleton's channel vector)."""

    def __init__(self, skeleton, keypoints, channels):
        parents = np.asarray(skeleton.parents)
        keep: set[int] = set()
        for k in np.asarray(keypoints):
            j = int(k)
            while j >= 0 and j not in keep:
                keep.add(j)
                j = int(parents[j])
        joints = np.array(sorted(keep))                       # topological: parents first
        local = {int(j): i for i, j in enumerate(joints)}
        n_j = len(joints)
        self.n_channels = len(skeleton.channels)
        # Index n_j stands for the world frame: the missing parent of a root.
        self._parent = np.array([local.get(int(parents[j]), n_j) for j in joints], dtype=np.int64)
        self._offsets = np.ascontiguousarray(np.asarray(skeleton.offsets, dtype=float)[joints])
        own = np.asarray(skeleton.offset_in_own_frame, dtype=bool)[joints] & (self._parent < n_j)
        # A joint's offset is turned by its own rotation, or by its parent's (the world's for a root).
        self._offset_frame = np.where(own, np.arange(n_j), self._parent).astype(np.int64)
        self._pre = np.ascontiguousarray(np.asarray(skeleton.pre_rotation, dtype=float)[joints])

        kinds = {(c.joint, c.kind): ci for ci, c in enumerate(skeleton.channels)}
        n_slots = max(1, max(len(skeleton.rotation_order[j]) for j in joints))
        self._slot_channel = np.full((n_j, n_slots), -1, dtype=np.int64)   # −1: no rotation in the slot
        self._slot_axis = np.zeros((n_j, n_slots), dtype=np.int64)
        for i, j in enumerate(joints):
            for s, a in enumerate(skeleton.rotation_order[j]):
                self._slot_channel[i, s] = kinds[(int(j), "r" + a)]
                self._slot_axis[i, s] = "xyz".index(a)
        trans = [(local[c.joint], ci, "xyz".index(c.kind[1])) for ci, c in enumerate(skeleton.channels)
                 if c.kind[0] == "t" and c.joint in local]
        self._trans = np.array(trans, dtype=np.int64).reshape(-1, 3)        # (joint, channel, axis)

        self._key = np.array([local[int(k)] for k in np.asarray(keypoints)], dtype=np.int64)
        ancestors = np.zeros((len(self._key), n_j), dtype=bool)
        for row, i in enumerate(self._key):
            while i < n_j:
                ancestors[row, i] = True
                i = self._parent[i]
        slot_of = {int(self._slot_channel[i, s]): (i, s) for i in range(n_j) for s in range(n_slots)
                   if self._slot_channel[i, s] >= 0}
        trans_of = {int(ci): (i, a) for i, ci, a in self._trans}
        chan = np.asarray(channels)
        self.n_out = len(chan)
        rot_cols = [c for c, ci in enumerate(chan) if int(ci) in slot_of]
        trans_cols = [c for c, ci in enumerate(chan) if int(ci) in trans_of]
        rot_rows, trans_rows, out_rows = [], [], []
        for c in rot_cols:
            j, s = slot_of[int(chan[c])]
            # A joint whose offset is in its own frame turns about its parent's position.
            pivot = self._parent[j] if self._offset_frame[j] == j else j
            for k in range(len(self._key)):
                if ancestors[k, j]:
                    rot_rows.append((k, j, s, pivot))
                    out_rows.append((k, c))
        for c in trans_cols:
            j, a = trans_of[int(chan[c])]
            for k in range(len(self._key)):
                if ancestors[k, j]:
                    # A root translates along the world's axis, other joints along their offset frame's.
                    trans_rows.append((k, self._offset_frame[j], a))
                    out_rows.append((k, c))
        # One row per (keypoint, channel that moves it), the only nonzero entries of the Jacobian: rotation pairs
        # (keypoint, joint, slot, pivot), translation pairs (keypoint, frame, axis), and for both, in that order,
        # where the derivative goes (keypoint, column).
        self._rot = np.array(rot_rows, dtype=np.int64).reshape(-1, 4)
        self._trans_pairs = np.array(trans_rows, dtype=np.int64).reshape(-1, 3)
        self._pair_out = np.array(out_rows, dtype=np.int64).reshape(-1, 2)

    def _arrays(self):
        return (self._parent, self._offsets, self._offset_frame, self._pre, self._slot_channel, self._slot_axis,
                self._trans)

    @property
    def tables(self) -> tuple:
        """The arguments of the compiled kernels after the channels: ``(key, rotation pairs, translation
        pairs, pair outputs, n_out, parent, offsets, offset frames, pre-rotations, slot channels, slot axes,
        translations)``, for compiled terms built on :func:`world_frames` and :func:`channel_derivatives`
        (``sgprob.image_term``)."""
        return (self._key, self._rot, self._trans_pairs, self._pair_out, self.n_out) + self._arrays()

    def positions(self, channels) -> np.ndarray:
        """``channels (B, C)`` -> keypoint positions ``(B, K, 3)``."""
        ch = np.ascontiguousarray(channels, dtype=float)
        return _positions(ch, self._key, *self._arrays())

    def jacobian(self, channels) -> tuple[np.ndarray, np.ndarray]:
        """``channels (B, C)`` -> keypoint positions ``(B, K, 3)`` and their derivatives with respect to the
        differentiated channels ``(B, K, 3, n)``."""
        ch = np.ascontiguousarray(channels, dtype=float)
        return _jacobian(ch, *self.tables)


# Kernels pass arrays to other compiled functions once per walker, not per joint, keypoint or pair: every such
# call increments and decrements the arrays' reference counts (atomically), which cost 10x the arithmetic when a
# projection was called per point.
@numba.njit(cache=True)
def world_frames(ch, parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans, rot, pos, axes, want_axes):
    """One walker's world rotations ``rot (n_j + 1, 3, 3)`` (the last the identity), joint positions
    ``pos (n_j + 1, 3)`` (the last the origin) and, with ``want_axes``, every rotation slot's world axis
    ``axes (n_j, S, 3)``."""
    n_j, n_slots = slot_channel.shape
    partial, local = np.empty((3, 3)), np.empty((3, 3))
    vec = np.empty(3)
    for r in range(3):
        pos[n_j, r] = 0.0
        for k in range(3):
            rot[n_j, r, k] = 1.0 if r == k else 0.0
    for i in range(n_j):
        p = parent[i]
        for r in range(3):
            for k in range(3):
                partial[r, k] = pre[i, r, k]
        for s in range(n_slots):
            c = slot_channel[i, s]
            if c < 0:
                continue
            a = slot_axis[i, s]
            if want_axes:
                # The slot's axis, column a of C R_1 … R_{s−1}, taken to the world by the parent's rotation.
                for r in range(3):
                    axes[i, s, r] = (rot[p, r, 0] * partial[0, a] + rot[p, r, 1] * partial[1, a]
                                     + rot[p, r, 2] * partial[2, a])
            b, d = (a + 1) % 3, (a + 2) % 3
            sin, cos = np.sin(ch[c]), np.cos(ch[c])
            for r in range(3):
                xb, xd = partial[r, b], partial[r, d]
                partial[r, b] = cos * xb + sin * xd
                partial[r, d] = cos * xd - sin * xb
        # R_i = R_parent · (C M Cᵀ)
        for r in range(3):
            for k in range(3):
                local[r, k] = partial[r, 0] * pre[i, k, 0] + partial[r, 1] * pre[i, k, 1] + partial[r, 2] * pre[i, k, 2]
        for r in range(3):
            for k in range(3):
                rot[i, r, k] = rot[p, r, 0] * local[0, k] + rot[p, r, 1] * local[1, k] + rot[p, r, 2] * local[2, k]
        for r in range(3):
            vec[r] = offsets[i, r]
        for t in range(trans.shape[0]):
            if trans[t, 0] == i:
                vec[trans[t, 2]] += ch[trans[t, 1]]
        f = offset_frame[i]
        for r in range(3):
            pos[i, r] = pos[p, r] + rot[f, r, 0] * vec[0] + rot[f, r, 1] * vec[1] + rot[f, r, 2] * vec[2]


@numba.njit(cache=True)
def channel_derivatives(key, rot_pairs, trans_pairs, rot, pos, axes, out):
    """``out (P, 3)``: for each (keypoint, channel) pair of the tables, rotation pairs first, the derivative of the
    keypoint's position with respect to the channel: ``axis × (p_k − pivot)`` for a rotation, the frame's axis
    for a translation (world frames from :func:`world_frames`)."""
    n_rot = rot_pairs.shape[0]
    for q in range(n_rot):
        p, j, s, pivot = key[rot_pairs[q, 0]], rot_pairs[q, 1], rot_pairs[q, 2], rot_pairs[q, 3]
        arm0 = pos[p, 0] - pos[pivot, 0]
        arm1 = pos[p, 1] - pos[pivot, 1]
        arm2 = pos[p, 2] - pos[pivot, 2]
        out[q, 0] = axes[j, s, 1] * arm2 - axes[j, s, 2] * arm1
        out[q, 1] = axes[j, s, 2] * arm0 - axes[j, s, 0] * arm2
        out[q, 2] = axes[j, s, 0] * arm1 - axes[j, s, 1] * arm0
    for q in range(trans_pairs.shape[0]):
        f, a = trans_pairs[q, 1], trans_pairs[q, 2]
        for r in range(3):
            out[n_rot + q, r] = rot[f, r, a]


@numba.njit(cache=True)
def _positions(ch, key, parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans):
    B, n_j, n_slots = ch.shape[0], slot_channel.shape[0], slot_channel.shape[1]
    out = np.empty((B, key.shape[0], 3))
    rot, pos, axes = np.empty((n_j + 1, 3, 3)), np.empty((n_j + 1, 3)), np.empty((n_j, n_slots, 3))
    for w in range(B):
        world_frames(ch[w], parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans, rot, pos, axes, False)
        for k in range(key.shape[0]):
            for r in range(3):
                out[w, k, r] = pos[key[k], r]
    return out


@numba.njit(cache=True)
def _jacobian(ch, key, rot_pairs, trans_pairs, pair_out, n_out, parent, offsets, offset_frame, pre, slot_channel,
              slot_axis, trans):
    B, n_j, n_slots = ch.shape[0], slot_channel.shape[0], slot_channel.shape[1]
    out = np.empty((B, key.shape[0], 3))
    jac = np.zeros((B, key.shape[0], 3, n_out))
    rot, pos, axes = np.empty((n_j + 1, 3, 3)), np.empty((n_j + 1, 3)), np.empty((n_j, n_slots, 3))
    deriv = np.empty((pair_out.shape[0], 3))
    for w in range(B):
        world_frames(ch[w], parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans, rot, pos, axes, True)
        channel_derivatives(key, rot_pairs, trans_pairs, rot, pos, axes, deriv)
        for k in range(key.shape[0]):
            for r in range(3):
                out[w, k, r] = pos[key[k], r]
        for q in range(pair_out.shape[0]):
            for r in range(3):
                jac[w, pair_out[q, 0], r, pair_out[q, 1]] = deriv[q, r]
    return out, jac
