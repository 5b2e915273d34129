"""The reprojection term's value and gradient with respect to the channels, compiled in one pass per walker.

The tracking posterior's image term (:class:`~sgprob.densities.ReprojectionLikelihood`) chains the keypoint
kinematics, the projection and the per-keypoint noise density. Formed as numpy arrays, the chain stores a
``(B, K, 3, n)`` kinematic Jacobian and a ``(B, K, 2, 3)`` projection Jacobian and contracts them, at a
per-call cost that dominated the gradient of a 16-walker batch (0.45 of 1.07 ms). Here each walker's world
frames come from :func:`~sgprob.mocap.keypoints.world_frames`, each keypoint is projected by
:func:`~sgprob.camera.project_point`, and the derivative of the log density with respect to the keypoint's
position, ``(2 w r)ᵀ dP/dp (3,)``, is pulled back at once onto the channels that move it (the (keypoint,
channel) derivatives of :func:`~sgprob.mocap.keypoints.channel_derivatives`); the pixels' Jacobian is formed
only when asked for (the Gauss-Newton curvature of the MAP search). Tests check the result against the numpy
chain of :meth:`KeypointKinematics.jacobian` and :meth:`Camera.project_jacobian`, and against finite
differences.
"""

from __future__ import annotations

import numba
import numpy as np

from .camera import project_point
from .mocap.keypoints import channel_derivatives, world_frames

__all__ = ["reprojection"]


def reprojection(kinematics, camera, channels, uv, confidence, sigma: float, nu: float | None, want_grad: bool,
                 want_jacobian: bool = False):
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
        want_jacobian: also the pixels' Jacobian (for a Gauss-Newton curvature; implies ``want_grad``).
    Returns:
        ``value (B,)``, ``grad (B, n)`` with respect to the kinematics' differentiated channels, the weights
        ``w = −d logp / d|r|²`` per keypoint ``(B, K)``, and with ``want_jacobian`` the projected keypoints'
        Jacobian ``d P(p_k) / d channels (B, K, 2, n)`` (otherwise an empty array).
    """
    ch = np.ascontiguousarray(channels, dtype=float)
    return _reprojection(ch, np.ascontiguousarray(uv, dtype=float), np.ascontiguousarray(confidence, dtype=float),
                         float(sigma) ** 2, 0.0 if nu is None else float(nu), bool(want_grad or want_jacobian),
                         bool(want_jacobian), camera.projection_parameters, *kinematics.tables)


@numba.njit(cache=True)
def _reprojection(ch, uv, confidence, s2, nu, want_grad, want_jacobian, camera, key, rot_pairs, trans_pairs,
                  pair_out, n_out, parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans):
    B, K = ch.shape[0], key.shape[0]
    n_j, n_slots = slot_channel.shape
    value = np.zeros(B)
    grad = np.zeros((B, n_out if want_grad else 0))
    weight = np.empty((B, K))
    pixel_jac = np.zeros((B if want_jacobian else 0, K, 2, n_out))
    rot, pos, axes = np.empty((n_j + 1, 3, 3)), np.empty((n_j + 1, 3)), np.empty((n_j, n_slots, 3))
    jac, d_pos = np.empty((K, 2, 3)), np.empty((K, 3))
    deriv = np.empty((pair_out.shape[0], 3))
    for w in range(B):
        world_frames(ch[w], parent, offsets, offset_frame, pre, slot_channel, slot_axis, trans, rot, pos, axes,
                     want_grad)
        for k in range(K):
            p = key[k]
            u, v, jac[k, 0, 0], jac[k, 0, 1], jac[k, 0, 2], jac[k, 1, 0], jac[k, 1, 1], jac[k, 1, 2] = project_point(
                camera, pos[p, 0], pos[p, 1], pos[p, 2], want_grad)
            r0, r1 = uv[k, 0] - u, uv[k, 1] - v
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
        channel_derivatives(key, rot_pairs, trans_pairs, rot, pos, axes, deriv)
        for q in range(pair_out.shape[0]):
            k, col = pair_out[q, 0], pair_out[q, 1]
            grad[w, col] += d_pos[k, 0] * deriv[q, 0] + d_pos[k, 1] * deriv[q, 1] + d_pos[k, 2] * deriv[q, 2]
            if want_jacobian:
                for i in range(2):
                    pixel_jac[w, k, i, col] = jac[k, i, 0] * deriv[q, 0] + jac[k, i, 1] * deriv[q, 1] \
                        + jac[k, i, 2] * deriv[q, 2]
    return value, grad, weight, pixel_jac
