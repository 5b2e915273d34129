"""Kinematic skeleton: joint tree, channels, vectorised forward kinematics and its analytic Jacobian.

Model (all readers translate their file conventions into it; see ARCHITECTURE.md):

- joints are in topological order (``parents[j] < j``, root first with parent −1);
- joint ``j`` owns a subset of the channels; its rotation channels are composed **outermost
  first** in ``rotation_order[j]``: ``M_j = R_{a1}(θ1) · R_{a2}(θ2) · …``;
- local rotation ``C_j · M_j · C_jᵀ`` (``C_j = pre_rotation[j]``, the ASF axis matrix, identity for
  BVH); world rotation ``R_j = R_parent · C_j M_j C_jᵀ`` (the root's parent rotation is the identity);
- positions: ``p_root = offset_root + t_root`` and
  ``p_j = p_parent + F_j · (offset_j + t_j)`` with ``F_j = R_j`` if ``offset_in_own_frame[j]``
  (ASF: a bone's end point turns with the bone) else ``R_parent`` (BVH: a joint's origin is fixed in
  the parent's frame); ``t_j`` holds the joint's translation channels (zero when it has none).

Units: metres and radians.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from sgprob.errors import FormatError, InputError

from .rotations import axis_index, euler_angles, euler_matrix

KINDS = ("tx", "ty", "tz", "rx", "ry", "rz")


@dataclass(frozen=True)
class Channel:
    """One column of a channel matrix: joint index and kind (``'tx'|'ty'|'tz'|'rx'|'ry'|'rz'``)."""

    joint: int
    kind: str

    @property
    def is_rotation(self) -> bool:
        return self.kind[0] == "r"

    @property
    def axis(self) -> int:
        return axis_index(self.kind[1])


def _matmul33(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Products of frames-last 3x3 stacks: ``(…, 3, 3, T) x (…, 3, 3, T)``."""
    return (
        A[..., :, 0, None, :] * B[..., None, 0, :, :]
        + A[..., :, 1, None, :] * B[..., None, 1, :, :]
        + A[..., :, 2, None, :] * B[..., None, 2, :, :]
    )


def _matvec3(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(…, 3, 3, T) x (…, 3, T|1) -> (…, 3, T)``."""
    return A[..., :, 0, :] * v[..., None, 0, :] + A[..., :, 1, :] * v[..., None, 1, :] + A[..., :, 2, :] * v[..., None, 2, :]


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over axis −2 of frames-last vectors ``(…, 3, T)``."""
    a0, a1, a2 = a[..., 0, :], a[..., 1, :], a[..., 2, :]
    b0, b1, b2 = b[..., 0, :], b[..., 1, :], b[..., 2, :]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-2)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


class Skeleton:
    """An immutable kinematic tree with named joints and an ordered list of channels.

    Parameters
    ----------
    names : sequence of str, (J,)
        Unique joint names (see shared/spec/formats.md for what each name denotes).
    parents : (J,) int
        Parent index, −1 for the root (joint 0 only); ``parents[j] < j``.
    offsets : (J, 3) float, metres
        ASF: ``length · direction`` of the bone (world rest frame); BVH: the joint's OFFSET.
    offset_in_own_frame : (J,) bool
    pre_rotation : (J, 3, 3) float
        Rotation matrices ``C_j``.
    channels : sequence of Channel or (joint, kind) pairs, (C,)
        In the column order of the channel matrix. A joint has at most one channel per kind.
    rotation_order : sequence of str, (J,), optional
        Per joint, its rotation axes outermost first (e.g. ``"zyx"``); must be a permutation of the
        joint's rotation-channel axes. Default: the order in which they appear in ``channels``.
    limits : (C, 2) float, optional
        Lower/upper limit per channel (radians or metres; ±inf when unknown). Informational.
    length_unit, angle_unit : float
        Metres per file length unit and radians per file angle unit of the source file (used by
        :func:`read_amc` and the GPmat reader to convert channel values).
    """

    def __init__(
        self,
        names,
        parents,
        offsets,
        offset_in_own_frame,
        pre_rotation,
        channels,
        rotation_order=None,
        limits=None,
        length_unit: float = 1.0,
        angle_unit: float = 1.0,
    ):
        names = tuple(str(n) for n in names)
        J = len(names)
        if J == 0:
            raise InputError("a skeleton needs at least one joint")
        if len(set(names)) != J:
            dup = sorted({n for n in names if names.count(n) > 1})
            raise InputError(f"duplicate joint names: {dup}")
        parents = np.asarray(parents)
        if parents.shape != (J,) or not np.issubdtype(parents.dtype, np.integer):
            raise InputError(f"parents must be an integer array of shape ({J},), got {parents.shape}")
        parents = parents.astype(np.int64)
        if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, J)):
            raise InputError("parents must be topological: parents[0] == -1 and 0 <= parents[j] < j")
        offsets = np.asarray(offsets, dtype=float)
        if offsets.shape != (J, 3):
            raise InputError(f"offsets must have shape ({J}, 3), got {offsets.shape}")
        if not np.all(np.isfinite(offsets)):
            raise InputError("offsets must be finite (NaN or inf found)")
        own = np.asarray(offset_in_own_frame)
        if own.shape != (J,):
            raise InputError(f"offset_in_own_frame must have shape ({J},), got {own.shape}")
        own = own.astype(bool)
        pre = np.asarray(pre_rotation, dtype=float)
        if pre.shape != (J, 3, 3):
            raise InputError(f"pre_rotation must have shape ({J}, 3, 3), got {pre.shape}")
        if not np.all(np.isfinite(pre)):
            raise InputError("pre_rotation must be finite (NaN or inf found)")
        if not np.allclose(pre @ np.swapaxes(pre, 1, 2), np.eye(3), atol=1e-6) or not np.allclose(
            np.linalg.det(pre), 1.0, atol=1e-6
        ):
            raise InputError("pre_rotation must hold rotation matrices")

        chans = []
        for c in channels:
            joint, kind = (c.joint, c.kind) if isinstance(c, Channel) else c
            kind = str(kind).lower()
            if kind not in KINDS:
                raise InputError(f"unknown channel kind {kind!r}; expected one of {KINDS}")
            if not (0 <= int(joint) < J):
                raise InputError(f"channel joint index {joint} out of range 0..{J - 1}")
            chans.append(Channel(int(joint), kind))
        if len(set(chans)) != len(chans):
            raise InputError("a joint has the same channel kind twice")
        chans = tuple(chans)
        C = len(chans)

        per_joint_rot = [[] for _ in range(J)]
        per_joint_trans = [[] for _ in range(J)]
        for ci, ch in enumerate(chans):
            (per_joint_rot if ch.is_rotation else per_joint_trans)[ch.joint].append(ci)
        if rotation_order is None:
            rotation_order = ["".join(chans[ci].kind[1] for ci in per_joint_rot[j]) for j in range(J)]
        rotation_order = tuple(str(o).lower() for o in rotation_order)
        if len(rotation_order) != J:
            raise InputError(f"rotation_order must have {J} entries, got {len(rotation_order)}")
        for j in range(J):
            have = sorted(chans[ci].kind[1] for ci in per_joint_rot[j])
            if sorted(rotation_order[j]) != have:
                raise InputError(
                    f"rotation_order {rotation_order[j]!r} of joint {names[j]!r} does not match its "
                    f"rotation channels {have}"
                )

        if limits is None:
            limits = np.tile([-np.inf, np.inf], (C, 1))
        limits = np.asarray(limits, dtype=float).reshape(-1, 2) if C else np.zeros((0, 2))
        if limits.shape != (C, 2) or np.any(np.isnan(limits)):
            raise InputError(f"limits must have shape ({C}, 2) without NaN")
        for name, v in (("length_unit", length_unit), ("angle_unit", angle_unit)):
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive finite number, got {v}")

        self._names = names
        self._name_index = {n: i for i, n in enumerate(names)}
        self._parents = _readonly(parents)
        self._offsets = _readonly(offsets)
        self._own = _readonly(own)
        self._pre = _readonly(pre)
        self._channels = chans
        self._rotation_order = rotation_order
        self._limits = _readonly(limits)
        self.length_unit = float(length_unit)
        self.angle_unit = float(angle_unit)

        self._precompute()

    def _precompute(self) -> None:
        """Constants that let forward()/jacobian() work on all frames and joints at once: the
        local-rotation coefficient matrices, tree levels, translation and pivot indices."""
        J, chans = self.n_joints, self._channels
        parents, own, pre = self._parents, self._own, self._pre
        kind_to_ci = [{} for _ in range(J)]
        for ci, c in enumerate(chans):
            kind_to_ci[c.joint][c.kind] = ci
        # An elementary rotation is R_a(θ) = P_a + cosθ·Q_a + sinθ·K_a (P = e eᵀ, Q = I − P,
        # K = [e]x), so C·M·Cᵀ with M a product of three of them (padded with identities) is linear
        # in the 27 monomials b1[m1]·b2[m2]·b3[m3] of b_k = (1, cos θ_k, sin θ_k). Precompute the
        # coefficient matrices once; forward() then needs a few batched matmuls for all local
        # rotations, and the parent-frame axis of slot k (C·R_1…R_{k−1}·e_{a_k}) likewise.
        eye = np.eye(3)
        factor = {None: (eye, np.zeros((3, 3)), np.zeros((3, 3)))}
        for a in range(3):
            e = eye[a]
            K = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
            factor[a] = (np.outer(e, e), eye - np.outer(e, e), K)
        slot_channel = np.zeros((J, 3), dtype=np.int64)  # only the first len(order) slots are used
        basis = np.zeros((J, 27, 9))
        axis_basis = np.zeros((J, 27, 9))
        for j in range(J):
            axes = [axis_index(a) for a in self._rotation_order[j]]
            for k, a in enumerate(self._rotation_order[j]):
                slot_channel[j, k] = kind_to_ci[j]["r" + a]
            padded = axes + [None] * (3 - len(axes))
            F0, F1, F2 = (np.array(factor[a]) for a in padded)  # (3 terms, 3, 3) each
            Cj = pre[j] if axes else eye
            prod = F0[:, None, None] @ F1[None, :, None] @ F2[None, None, :]  # (3, 3, 3, 3, 3)
            basis[j] = (Cj @ prod @ Cj.T).reshape(27, 9)
            # Slot k's axis only involves monomials of the slots before it (the rest index 0).
            for k, a in enumerate(axes):
                if k == 0:
                    axis_basis[j, 0, 0:3] = Cj @ eye[a]
                elif k == 1:
                    axis_basis[j, [0, 9, 18], 3:6] = (Cj @ F0)[:, :, a]
                else:
                    ax = (Cj @ F0[:, None] @ F1[None, :])[..., a]  # (3, 3, 3)
                    axis_basis[j, [9 * m1 + 3 * m2 for m1 in range(3) for m2 in range(3)], 6:9] = ax.reshape(9, 3)
        # Joints grouped by their number r of rotation slots, keeping only the 3**r monomials
        # that can be non-zero (padded slots contribute their constant term only); coefficient
        # matrices transposed for frames-last products (n, 9, 3**r) @ monomials (n, 3**r, T).
        n_slots = np.array([len(o) for o in self._rotation_order])
        self._no_rot = np.flatnonzero(n_slots == 0)
        self._slot_groups = []
        for r in (1, 2, 3):
            jj = np.flatnonzero(n_slots == r)
            if jj.size == 0:
                continue
            sel = [9 * m1 + 3 * m2 + m3 for m1 in range(3) for m2 in range(3 if r >= 2 else 1)
                   for m3 in range(3 if r >= 3 else 1)]
            self._slot_groups.append((
                r, jj, slot_channel[jj, :r],
                np.ascontiguousarray(basis[jj][:, sel].transpose(0, 2, 1)),
                np.ascontiguousarray(axis_basis[jj][:, sel].transpose(0, 2, 1)),
            ))
        self._chan_slot = np.zeros(len(chans), dtype=np.int64)
        for j in range(J):
            for k, a in enumerate(self._rotation_order[j]):
                self._chan_slot[kind_to_ci[j]["r" + a]] = k

        depth = np.zeros(J, dtype=np.int64)
        for j in range(1, J):
            depth[j] = depth[parents[j]] + 1
        self._levels = [
            (idx, parents[idx]) for d in range(1, int(depth.max()) + 1) for idx in [np.flatnonzero(depth == d)]
        ]
        # Matrix applied to each joint's offset: its own rotation (ASF) or its parent's (BVH).
        self._frame_of = np.where(own, np.arange(J), np.maximum(parents, 0))
        self._frame_of[0] = 0
        trans = [(ci, c.joint, c.axis) for ci, c in enumerate(chans) if not c.is_rotation]
        self._trans_c = np.array([t[0] for t in trans], dtype=np.int64)
        self._trans_j = np.array([t[1] for t in trans], dtype=np.int64)
        self._trans_a = np.array([t[2] for t in trans], dtype=np.int64)

        # Jacobian helpers: per channel, the joint whose rotation carries its axis (parent; the
        # root's parent frame is the world), the pivot joint, and which joints it moves.
        cj = np.array([c.joint for c in chans], dtype=np.int64)
        self._chan_joint = cj
        self._is_rot = np.array([c.is_rotation for c in chans], dtype=bool)
        self._chan_parent = np.maximum(parents[cj], 0)
        self._chan_at_root = cj == 0
        self._pivot = np.where(own[cj] & (cj != 0), np.maximum(parents[cj], 0), cj)
        members = [[j] for j in range(J)]
        for j in range(J - 1, 0, -1):
            members[parents[j]].extend(members[j])
        self._members = [np.array(sorted(m)) for m in members]
        mask = np.zeros((J, len(chans)))
        for ci, c in enumerate(chans):
            mask[self._members[c.joint], ci] = 1.0
        self._mask = mask

    # ------------------------------------------------------------------ attributes
    names = property(lambda self: self._names, doc="Joint names, tuple of J str.")
    parents = property(lambda self: self._parents, doc="(J,) int, −1 for the root.")
    offsets = property(lambda self: self._offsets, doc="(J, 3) metres.")
    offset_in_own_frame = property(lambda self: self._own, doc="(J,) bool.")
    pre_rotation = property(lambda self: self._pre, doc="(J, 3, 3) axis matrices C_j.")
    channels = property(lambda self: self._channels, doc="Tuple of C Channel, channel-matrix order.")
    rotation_order = property(lambda self: self._rotation_order, doc="(J,) str, axes outermost first.")
    limits = property(lambda self: self._limits, doc="(C, 2) channel limits (±inf when unknown).")

    @property
    def n_joints(self) -> int:
        return len(self._names)

    @property
    def n_channels(self) -> int:
        return len(self._channels)

    @property
    def channel_names(self) -> tuple[str, ...]:
        """``"<joint>.<kind>"`` per channel, e.g. ``"lfemur.rx"``."""
        return tuple(f"{self._names[c.joint]}.{c.kind}" for c in self._channels)

    def index(self, name: str) -> int:
        """Index of joint ``name``; InputError naming close matches when unknown."""
        try:
            return self._name_index[name]
        except (KeyError, TypeError):
            close = difflib.get_close_matches(str(name), self._names, n=5, cutoff=0.5)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise InputError(
                f"unknown joint {name!r} (skeleton has {self.n_joints} joints: "
                f"{', '.join(self._names[:8])}{', ...' if self.n_joints > 8 else ''}){hint}"
            ) from None

    def indices(self, names) -> np.ndarray:
        """``(K,)`` int indices of several joints (InputError on the first unknown one)."""
        return np.array([self.index(n) for n in names], dtype=np.int64)

    def channel_index(self, name: str) -> int:
        """Index of channel ``"<joint>.<kind>"`` in the channel matrix."""
        names = self.channel_names
        try:
            return names.index(name)
        except ValueError:
            close = difflib.get_close_matches(str(name), names, n=5, cutoff=0.5)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise InputError(f"unknown channel {name!r}{hint}") from None

    def subtree(self, j: int) -> np.ndarray:
        """Indices of joint ``j`` and all its descendants."""
        return self._members[j].copy()

    # ------------------------------------------------------------------ kinematics
    def _as_channels(self, channels) -> tuple[np.ndarray, bool]:
        try:
            ch = np.asarray(channels, dtype=float)
        except (TypeError, ValueError):
            raise InputError("channels must be a numeric array") from None
        single = ch.ndim == 1
        if single:
            ch = ch[None]
        if ch.ndim != 2 or ch.shape[1] != self.n_channels:
            raise InputError(
                f"channels must have shape (T, {self.n_channels}) or ({self.n_channels},), got {np.shape(channels)}"
            )
        return ch, single

    def _kinematics(self, ch: np.ndarray, want_axes: bool):
        """Frames-last kinematics: positions (J,3,T), world rotations (J,3,3,T) and, with
        ``want_axes``, the world axis of every rotation channel (C,3,T) (rows of translation
        channels are meaningless).

        Vectorised over frames and joints: all local rotations ``C M Cᵀ`` come from batched
        matmuls of trigonometric monomials with precomputed coefficients, then they are composed
        down the tree one depth level at a time. Frames are the innermost axis so that every
        elementwise 3x3 product runs over long contiguous rows.
        """
        T, J = ch.shape[0], self.n_joints
        chT = np.ascontiguousarray(ch.T)
        local = np.empty((J, 3, 3, T))
        local[self._no_rot] = np.eye(3)[:, :, None]
        slot_axes = np.empty((J, 3, 3, T)) if want_axes else None
        for r, jj, sc, basis_t, axis_basis_t in self._slot_groups:
            ang = chT[sc]  # (n, r, T)
            b = np.empty((len(jj), r, 3, T))
            b[:, :, 0] = 1.0
            b[:, :, 1] = np.cos(ang)
            b[:, :, 2] = np.sin(ang)
            mono = b[:, 0]
            for k in range(1, r):
                mono = (mono[:, :, None, :] * b[:, k, None, :, :]).reshape(len(jj), -1, T)
            local[jj] = (basis_t @ mono).reshape(-1, 3, 3, T)
            if want_axes:
                slot_axes[jj] = (axis_basis_t @ mono).reshape(-1, 3, 3, T)

        rot = np.empty((J, 3, 3, T))
        rot[0] = local[0]
        for idx, par in self._levels:
            rot[idx] = _matmul33(rot[par], local[idx])

        if self._trans_c.size:
            v = np.repeat(self._offsets[:, :, None], T, axis=2)
            v[self._trans_j, self._trans_a] += ch[:, self._trans_c].T
        else:
            v = self._offsets[:, :, None]
        step = _matvec3(rot[self._frame_of], v)
        step[0] = v[0]
        pos = np.empty((J, 3, T))
        pos[0] = step[0]
        for idx, par in self._levels:
            pos[idx] = pos[par] + step[idx]

        axes = None
        if want_axes:
            u = slot_axes[self._chan_joint, self._chan_slot]  # (C, 3, T), in the parent frame
            axes = _matvec3(rot[self._chan_parent], u)
            axes[self._chan_at_root] = u[self._chan_at_root]
        return pos, rot, axes

    def forward(self, channels, rotations: bool = False):
        """Forward kinematics.

        ``channels`` ``(T, C)`` or ``(C,)`` (radians, metres) -> joint positions ``(T, J, 3)`` metres
        (``(J, 3)`` for a single frame) and, with ``rotations=True``, also the world rotations
        ``(T, J, 3, 3)``.
        """
        ch, single = self._as_channels(channels)
        pos, rot, _ = self._kinematics(ch, want_axes=False)
        pos = np.ascontiguousarray(pos.transpose(2, 0, 1))
        if rotations:
            rot = np.ascontiguousarray(rot.transpose(3, 0, 1, 2))
            return (pos[0], rot[0]) if single else (pos, rot)
        return pos[0] if single else pos

    def jacobian(self, channels):
        """Positions and their analytic derivatives with respect to the channels.

        ``channels`` ``(T, C)`` or ``(C,)`` -> ``positions (T, J, 3)`` and
        ``dpos_dchannels (T, J, 3, C)`` (metres per radian / metres per metre); single-frame input
        drops the leading axis. A rotation channel of joint ``i`` turns its subtree about its world
        axis ``w`` through the pivot ``p_parent(i)`` (offset in own frame) or ``p_i``:
        ``dp_j = w × (p_j − pivot)``; a translation channel moves the subtree along the matching
        axis of the frame its offset lives in.
        """
        ch, single = self._as_channels(channels)
        pos, rot, w = self._kinematics(ch, want_axes=True)
        T, J, C = ch.shape[0], self.n_joints, self.n_channels
        rotc = self._is_rot
        # q: the part independent of p_j, such that dp_j/dθ_c = w_c × p_j − q_c.
        q = np.empty((C, 3, T))
        q[rotc] = _cross3(w[rotc], pos[self._pivot[rotc]])
        if self._trans_c.size:
            tc, tj, ta = self._trans_c, self._trans_j, self._trans_a
            col = rot[self._frame_of[tj], :, ta]  # (n, 3, T): the frame's axis column
            col[tj == 0] = np.eye(3)[ta[tj == 0]][:, :, None]
            q[tc] = -col
            w[tc] = 0.0
        # X[t, b, a, c] = [w_c]x[a, b], so that (positions (T, J, 3) @ X (T, 3, 3C)) lays out every
        # w_c × p_j directly as (T, J, 3, C).
        wt = w.transpose(2, 1, 0)  # (T, 3, C)
        X = np.zeros((T, 3, 3, C))
        X[:, 1, 0], X[:, 2, 0] = -wt[:, 2], wt[:, 1]
        X[:, 0, 1], X[:, 2, 1] = wt[:, 2], -wt[:, 0]
        X[:, 0, 2], X[:, 1, 2] = -wt[:, 1], wt[:, 0]
        pos = np.ascontiguousarray(pos.transpose(2, 0, 1))
        jac = (pos @ X.reshape(T, 3, 3 * C)).reshape(T, J, 3, C)
        jac -= q.transpose(2, 1, 0)[:, None]
        jac *= self._mask[None, :, None, :]
        if single:
            return pos[0], jac[0]
        return pos, jac

    # ------------------------------------------------------------------ root pose <-> channels
    @property
    def root_channel_index(self) -> np.ndarray:
        """``(6,)`` indices of the root's channels (three translations, three rotations), in
        channel-matrix order. InputError if the root does not have exactly those six."""
        idx = [ci for ci, c in enumerate(self._channels) if c.joint == 0]
        kinds = sorted(self._channels[ci].kind for ci in idx)
        if kinds != sorted(KINDS):
            raise InputError(f"the root must have the six channels tx ty tz rx ry rz, it has {kinds}")
        return np.array(idx, dtype=np.int64)

    def root_channels_from_pose(self, position, rvec) -> np.ndarray:
        """World root position ``(…, 3)`` metres and orientation as a rotation vector ``(…, 3)``
        -> the root's six channel values ``(…, 6)`` in :attr:`root_channel_index` order.

        Euler angles follow the root's own rotation order (first/last in (-π, π]).
        """
        idx = self.root_channel_index
        position = np.asarray(position, dtype=float)
        rvec = np.asarray(rvec, dtype=float)
        if position.shape[-1:] != (3,) or rvec.shape[-1:] != (3,):
            raise InputError(f"position and rvec must end in 3, got {position.shape} and {rvec.shape}")
        shape = np.broadcast_shapes(position.shape, rvec.shape)[:-1]
        R = Rotation.from_rotvec(np.broadcast_to(rvec, shape + (3,)).reshape(-1, 3).copy()).as_matrix()
        Cr = self._pre[0]
        M = Cr.T @ R @ Cr
        order = self._rotation_order[0]
        ang = euler_angles(order, M)
        t = np.broadcast_to(position, shape + (3,)).reshape(-1, 3) - self._offsets[0]
        G = np.empty((len(ang), 6))
        for k, ci in enumerate(idx):
            c = self._channels[ci]
            G[:, k] = ang[:, order.index(c.kind[1])] if c.is_rotation else t[:, c.axis]
        return G.reshape(shape + (6,))

    def root_frame_from_channels(self, G):
        """Root channels ``(…, 6)`` (:attr:`root_channel_index` order) -> world position ``(…, 3)``
        metres and rotation matrix ``(…, 3, 3)`` of the root's frame."""
        idx = self.root_channel_index
        G = np.asarray(G, dtype=float)
        if G.shape[-1:] != (6,):
            raise InputError(f"root channels must end in 6, got {G.shape}")
        flat = G.reshape(-1, 6)
        order = self._rotation_order[0]
        ang = np.empty((len(flat), 3))
        pos = np.repeat(self._offsets[0][None], len(flat), axis=0)
        for k, ci in enumerate(idx):
            c = self._channels[ci]
            if c.is_rotation:
                ang[:, order.index(c.kind[1])] = flat[:, k]
            else:
                pos[:, c.axis] += flat[:, k]
        Cr = self._pre[0]
        R = Cr @ euler_matrix(order, ang) @ Cr.T
        return pos.reshape(G.shape[:-1] + (3,)), R.reshape(G.shape[:-1] + (3, 3))

    def root_pose_from_channels(self, G):
        """Root channels ``(…, 6)`` (:attr:`root_channel_index` order) -> world position ``(…, 3)``
        metres and rotation vector ``(…, 3)`` radians."""
        pos, R = self.root_frame_from_channels(G)
        rvec = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec()
        return pos, rvec.reshape(pos.shape)

    @property
    def root_translation_axis(self) -> np.ndarray:
        """``(6,)``: the world axis (0-2) along which each root channel (:attr:`root_channel_index` order)
        moves the root, −1 for the rotation channels; the root's position is linear in those channels."""
        return np.array([-1 if self._channels[ci].is_rotation else self._channels[ci].axis
                         for ci in self.root_channel_index])

    # ------------------------------------------------------------------ variants and I/O
    def scaled(self, factor: float) -> Skeleton:
        """A copy with every offset (bone length) and the file length unit multiplied by ``factor``."""
        f = float(factor)
        if not (np.isfinite(f) and f > 0):
            raise InputError(f"scale factor must be positive and finite, got {factor}")
        return Skeleton(
            self._names, self._parents, self._offsets * f, self._own, self._pre, self._channels,
            self._rotation_order, self._limits, self.length_unit * f, self.angle_unit,
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (unicode as ``np.str_``) for ``numpy.savez``; inverse of :meth:`from_arrays`."""
        return {
            "names": np.array(self._names, dtype=np.str_),
            "parents": np.array(self._parents),
            "offsets": np.array(self._offsets),
            "offset_in_own_frame": np.array(self._own),
            "pre_rotation": np.array(self._pre),
            "channel_joint": np.array([c.joint for c in self._channels], dtype=np.int64),
            "channel_kind": np.array([c.kind for c in self._channels], dtype=np.str_),
            "rotation_order": np.array(self._rotation_order, dtype=np.str_),
            "limits": np.array(self._limits),
            "length_unit": np.array(self.length_unit),
            "angle_unit": np.array(self.angle_unit),
        }

    @classmethod
    def from_arrays(cls, arrays, path=None) -> Skeleton:
        """Rebuild a skeleton from :meth:`to_arrays` output (e.g. an NPZ); FormatError if invalid."""
        keys = ("names", "parents", "offsets", "offset_in_own_frame", "pre_rotation",
                "channel_joint", "channel_kind", "rotation_order", "limits", "length_unit", "angle_unit")
        for k in keys:
            if k not in arrays:
                raise FormatError("missing skeleton array", path=path, field=k)
        try:
            cj = np.asarray(arrays["channel_joint"])
            ck = np.asarray(arrays["channel_kind"])
            if cj.ndim != 1 or ck.shape != cj.shape:
                raise InputError("channel_joint and channel_kind must be 1-D of equal length")
            ro = np.asarray(arrays["rotation_order"])
            return cls(
                [str(n) for n in np.asarray(arrays["names"]).reshape(-1)],
                np.asarray(arrays["parents"]),
                arrays["offsets"],
                arrays["offset_in_own_frame"],
                arrays["pre_rotation"],
                [(int(j), str(k)) for j, k in zip(cj, ck)],
                [str(o) for o in ro.reshape(-1)],
                arrays["limits"],
                float(np.asarray(arrays["length_unit"])),
                float(np.asarray(arrays["angle_unit"])),
            )
        except (InputError, ValueError, TypeError) as e:
            raise FormatError(f"invalid skeleton arrays: {e}", path=path) from None

    def __eq__(self, other) -> bool:
        if not isinstance(other, Skeleton):
            return NotImplemented
        a, b = self.to_arrays(), other.to_arrays()
        return all(a[k].shape == b[k].shape and np.array_equal(a[k], b[k]) for k in a)

    __hash__ = None

    def __repr__(self) -> str:
        return f"Skeleton({self.n_joints} joints, {self.n_channels} channels, root={self._names[0]!r})"
