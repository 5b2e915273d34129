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

__all__ = ["KeypointKinematics", "rotation_derivative", "translation_derivative", "world_frames"]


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
        rot_joint = np.array([slot_of[int(chan[c])][0] for c in rot_cols], dtype=np.int64)
        # One row per (keypoint, rotation channel that moves it): the only nonzero rotation entries.
        self._rot = np.array([(k, slot_of[int(chan[c])][0], slot_of[int(chan[c])][1], c)
                              for r, c in enumerate(rot_cols) for k in range(len(self._key))
                              if ancestors[k, rot_joint[r]]], dtype=np.int64).reshape(-1, 4)
        trans_cols = [c for c, ci in enumerate(chan) if int(ci) in trans_of]
        self._trans_pairs = np.array([(k, trans_of[int(chan[c])][0], trans_of[int(chan[c])][1], c)
                                      for c in trans_cols for k in range(len(self._key))
                                      if ancestors[k, trans_of[int(chan[c])][0]]], dtype=np.int64).reshape(-1, 4)

    def _arrays(self):
        return (self._parent, self._offsets, self._offset_frame, self._pre, self._slot_channel, self._slot_axis,
                self._trans)

    @property
    def tables(self) -> tuple:
        """The arguments of the compiled kernels after the channels: ``(key, rotation pairs, translation
        pairs, n_out, parent, offsets, offset frames, pre-rotations, slot channels, slot axes,
        translations)``, for compiled terms built on :func:`world_frames` (``sgprob.image_term``)."""
        return (self._key, self._rot, self._trans_pairs, self.n_out) + self._arrays()

    def positions(self, channels) -> np.ndarray:
        """``channels (B, C)`` -> keypoint positions ``(B, K, 3)``."""
        ch = np.ascontiguousarray(channels, dtype=float)
        return _positions(ch, self._key, *self._arrays())

    def jacobian(self, channels) -> tuple[np.ndarray, np.ndarray]:
        """``channels (B, C)`` -> keypoint positions ``(B, K, 3)`` and their derivatives with respect to the
        differentiated channels ``(B, K, 3, n)``."""
        ch = np.ascontiguousarray(channels, dtype=float)
        return _jacobian(ch, *self.tables)


@numba.njit(cache=True)
def world_frames(ch, parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans, rot, pos, axes, want_axes):
    """One walker's world rotations ``rot (n_j + 1, 3, 3)`` (the last the identity), joint positions
    ``pos (n_j + 1, 3)`` (the last the origin) and, with ``want_axes``, every rotation slot's world axis
    ``axes (n_j, S, 3)``."""
    n_j, n_slots = slot_channel.shape
    rot[n_j] = 0.0
    for a in range(3):
        rot[n_j, a, a] = 1.0
    pos[n_j] = 0.0
    partial, local = np.empty((3, 3)), np.empty((3, 3))
    vec = np.empty(3)
    for i in range(n_j):
        p = parent[i]
        partial[:] = pre[i]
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
        vec[:] = offsets[i]
        for t in range(trans.shape[0]):
            if trans[t, 0] == i:
                vec[trans[t, 2]] += ch[trans[t, 1]]
        f = offset_frame[i]
        for r in range(3):
            pos[i, r] = pos[p, r] + rot[f, r, 0] * vec[0] + rot[f, r, 1] * vec[1] + rot[f, r, 2] * vec[2]


@numba.njit(cache=True)
def _positions(ch, key, parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans):
    B, n_j, n_slots = ch.shape[0], slot_channel.shape[0], slot_channel.shape[1]
    out = np.empty((B, key.shape[0], 3))
    rot, pos, axes = np.empty((n_j + 1, 3, 3)), np.empty((n_j + 1, 3)), np.empty((n_j, n_slots, 3))
    for w in range(B):
        world_frames(ch[w], parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans, rot, pos, axes, False)
        for k in range(key.shape[0]):
            out[w, k] = pos[key[k]]
    return out


@numba.njit(cache=True)
def _jacobian(ch, key, rot_pairs, trans_pairs, n_out, parent, offsets, offset_frame, pre, slot_channel, slot_axis,
              trans):
    B, n_j, n_slots = ch.shape[0], slot_channel.shape[0], slot_channel.shape[1]
    out = np.empty((B, key.shape[0], 3))
    jac = np.zeros((B, key.shape[0], 3, n_out))
    rot, pos, axes = np.empty((n_j + 1, 3, 3)), np.empty((n_j + 1, 3)), np.empty((n_j, n_slots, 3))
    for w in range(B):
        world_frames(ch[w], parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans, rot, pos, axes, True)
        for k in range(key.shape[0]):
            out[w, k] = pos[key[k]]
        for q in range(rot_pairs.shape[0]):
            k, col = rot_pairs[q, 0], rot_pairs[q, 3]
            rotation_derivative(rot_pairs[q], key, parent, offset_frame, pos, axes, jac[w, k, :, col])
        for q in range(trans_pairs.shape[0]):
            k, col = trans_pairs[q, 0], trans_pairs[q, 3]
            translation_derivative(trans_pairs[q], offset_frame, rot, jac[w, k, :, col])
    return out, jac


@numba.njit(cache=True)
def rotation_derivative(pair, key, parent, offset_frame, pos, axes, out):
    """``out (3,)``: the derivative of keypoint k's position with respect to a rotation channel, ``axis × (p_k −
    pivot)``, for a row ``pair = (k, joint, slot, column)`` of the rotation pairs (world frames from
    :func:`world_frames`)."""
    k, j, s = pair[0], pair[1], pair[2]
    # A joint whose offset is in its own frame turns about its parent's position.
    pivot = parent[j] if offset_frame[j] == j else j
    ax = axes[j, s]
    arm0 = pos[key[k], 0] - pos[pivot, 0]
    arm1 = pos[key[k], 1] - pos[pivot, 1]
    arm2 = pos[key[k], 2] - pos[pivot, 2]
    out[0] = ax[1] * arm2 - ax[2] * arm1
    out[1] = ax[2] * arm0 - ax[0] * arm2
    out[2] = ax[0] * arm1 - ax[1] * arm0


@numba.njit(cache=True)
def translation_derivative(pair, offset_frame, rot, out):
    """``out (3,)``: the derivative of a keypoint's position with respect to a translation channel, for a row
    ``pair = (k, joint, axis, column)`` of the translation pairs."""
    # A root translates along the world's axis, other joints along their offset frame's.
    f = offset_frame[pair[1]]
    for r in range(3):
        out[r] = rot[f, r, pair[2]]
