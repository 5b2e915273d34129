"""The reprojection term's value and gradient with respect to the channels, compiled in one pass per walker.

The tracking posterior's image term (:class:`~sgprob.densities.ReprojectionLikelihood`) chains the keypoint
kinematics, the projection and the per-keypoint noise density. Formed as numpy arrays, the chain stores a
``(B, K, 3, n)`` kinematic Jacobian and a ``(B, K, 2, 3)`` projection Jacobian and contracts them, at a
per-call cost that dominated the gradient of a 16-walker batch (0.45 of 1.07 ms). Here each walker's world
frames come from :func:`~sgprob.mocap.keypoints.world_frames`, each keypoint is projected by
:func:`~sgprob.camera.project_point`, and the derivative of the log density with respect to the keypoint's
position, ``(2 w r)ᵀ dP/dp (3,)``, is pulled back at once onto the channels that move it: no Jacobian is
stored. Tests check the result against the numpy chain of :meth:`KeypointKinematics.jacobian` and
:meth:`Camera.project_jacobian`, and against finite differences.
"""

from __future__ import annotations

import numba
import numpy as np

from .camera import project_point
from .mocap.keypoints import rotation_derivative, translation_derivative, world_frames

__all__ = ["reprojection"]


def reprojection(kinematics, camera, channels, uv, confidence, sigma: float, nu: float | None, want_grad: bool):
    """Reprojection log density of keypoints, per walker, and its gradient.

    Args:
        kinematics: the :class:`~sgprob.mocap.keypoints.KeypointKinematics` of the K observed keypoints.
        camera: the :class:`~sgprob.camera.Camera`.
        channels: ``(B, C)`` skeleton channels.
        uv, confidence: ``(K, 2)`` observed pixels and ``(K,)`` confidences (all finite, confidence > 0).
        sigma: pixel noise standard deviation (px).
        nu: ``None`` for the Gaussian ``−c |r|² / (2σ²)``, or the Student-t degrees of freedom, for
            ``−c (ν+2)/2 · log(1 + |r|² / (ν σ²))`` (``r = u − P(p)``, ``c`` the confidence).
        want_grad: also the gradient (otherwise an empty ``(B, 0)`` array).
    Returns:
        ``value (B,)``, ``grad (B, n)`` with respect to the kinematics' differentiated channels, and the
        weights ``w = −d logp / d|r|²`` per keypoint, ``(B, K)``.
    """
    ch = np.ascontiguousarray(channels, dtype=float)
    return _reprojection(ch, np.ascontiguousarray(uv, dtype=float), np.ascontiguousarray(confidence, dtype=float),
                         float(sigma) ** 2, 0.0 if nu is None else float(nu), bool(want_grad),
                         *camera.projection_arrays, *kinematics.tables)


@numba.njit(cache=True)
def _reprojection(ch, uv, confidence, s2, nu, want_grad, R, t, intrinsics, dist, distorted,
                  key, rot_pairs, trans_pairs, n_out, parent, offsets, offset_frame, pre, slot_channel, slot_axis,
                  trans):
    B, K = ch.shape[0], key.shape[0]
    n_j, n_slots = slot_channel.shape
    value = np.zeros(B)
    grad = np.zeros((B, n_out if want_grad else 0))
    weight = np.empty((B, K))
    rot, pos, axes = np.empty((n_j + 1, 3, 3)), np.empty((n_j + 1, 3)), np.empty((n_j, n_slots, 3))
    points, projected, jac = np.empty((K, 3)), np.empty((K, 2)), np.empty((K, 2, 3))
    d_pos, d_channel = np.empty((K, 3)), np.empty(3)
    for w in range(B):
        world_frames(ch[w], parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans, rot, pos, axes,
                     want_grad)
        for k in range(K):
            points[k] = pos[key[k]]
            project_point(points, k, R, t, intrinsics, dist, distorted, projected, jac, want_grad)
            r0, r1 = uv[k, 0] - projected[k, 0], uv[k, 1] - projected[k, 1]
            sq = r0 * r0 + r1 * r1
            c = confidence[k]
            if nu == 0.0:
                value[w] -= c * sq / (2 * s2)
                weight[w, k] = c / (2 * s2)
            else:
                value[w] -= c * (nu + 2) / 2 * np.log1p(sq / (nu * s2))
                weight[w, k] = c * (nu + 2) / (2 * (nu * s2 + sq))
            if want_grad:
                # d logp / d p_k = (2 w r)ᵀ dP/dp
                for a in range(3):
                    d_pos[k, a] = 2 * weight[w, k] * (r0 * jac[k, 0, a] + r1 * jac[k, 1, a])
        if not want_grad:
            continue
        for q in range(rot_pairs.shape[0]):
            k = rot_pairs[q, 0]
            rotation_derivative(rot_pairs[q], key, parent, offset_frame, pos, axes, d_channel)
            grad[w, rot_pairs[q, 3]] += d_pos[k, 0] * d_channel[0] + d_pos[k, 1] * d_channel[1] \
                + d_pos[k, 2] * d_channel[2]
        for q in range(trans_pairs.shape[0]):
            k = trans_pairs[q, 0]
            translation_derivative(trans_pairs[q], offset_frame, rot, d_channel)
            grad[w, trans_pairs[q, 3]] += d_pos[k, 0] * d_channel[0] + d_pos[k, 1] * d_channel[1] \
                + d_pos[k, 2] * d_channel[2]
    return value, grad, weight
