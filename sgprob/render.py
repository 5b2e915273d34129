"""Rendering of tracked (or true) 3D poses into the camera image: MP4 videos and PNG strips.

Each frame shows the skeleton projected through the observation camera over the observed 2D
keypoints and, next to it, the same pose seen from a second viewpoint (the camera rotated 90°
about the vertical axis through the subject's centre), which exposes depth errors that the
main view cannot show. Two styles:

- ``'skeleton'``: one line per bone (between a joint and its parent) and a dot per joint.
- ``'volumetric'``: an ellipsoid or cylinder around every bone, drawn as the filled convex hull
  of its projected surface samples in painter's order (farthest first), like the paper's Figs 1, 6, 7.

Posterior uncertainty is drawn faintly: every posterior sample's skeleton when ``samples3d``
``(T, S, J, 3)`` is given (or stored in the result), otherwise the projection of each joint's
5-95 % box when the result has ``joints3d_q05``/``joints3d_q95``.

Images are BGR ``uint8`` (OpenCV order). World units metres; the vertical axis is world +y
(as in the CMU data and :meth:`sgprob.camera.Camera.look_at`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sgprob.errors import InputError
from sgprob.plots import result_arrays

__all__ = ["bone_radii", "render_frame", "render_video", "rotated_camera"]

_BACKGROUND = (245, 245, 245)
_MARKER = (40, 170, 40)  # observed keypoints, green
_SIDE_COLOURS = {"left": (200, 110, 40), "right": (50, 60, 210), "centre": (110, 110, 110)}  # BGR
_VIDEO_EXT = {".mp4", ".avi", ".mov", ".m4v"}
_IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp"}
_MIN_BONE = 0.01  # metres; shorter bones (zero-offset BVH joints, thumbs) get no volume


def _side(name: str) -> str:
    low = name.lower()
    if low.startswith("left") or (low.startswith("l") and not low.startswith(("lower",))):
        return "left"
    if low.startswith("right") or (low.startswith("r") and low != "root"):
        return "right"
    return "centre"


def bone_radii(skeleton: Any, lengths: np.ndarray) -> np.ndarray:
    """Default radius (m) of the volume around the bone ending at each joint, shape ``(J,)``.

    Proportional to the bone's length, clipped to limb-like sizes, with the torso and head thicker;
    0 for the root and for bones shorter than 1 cm.
    """
    names = [str(n) for n in skeleton.names]
    r = np.clip(0.16 * lengths, 0.02, 0.065)
    for j, name in enumerate(names):
        low = name.lower()
        if any(k in low for k in ("back", "thorax", "spine", "chest")):
            r[j] = 0.11
        elif low.startswith("head"):
            r[j] = 0.085
        elif "hipjoint" in low or low in ("leftupleg", "rightupleg"):
            r[j] = 0.075
    r[np.asarray(skeleton.parents) < 0] = 0.0
    r[lengths < _MIN_BONE] = 0.0
    return r


def rotated_camera(camera: Any, center: np.ndarray, angle: float = np.pi / 2, up: Sequence[float] = (0.0, 1.0, 0.0)):
    """The camera moved on a circle about the vertical axis through ``center`` (metres) by ``angle`` radians.

    A world point ``X`` is seen by the new camera as the old camera sees ``Q^T (X - c) + c``, with
    ``Q`` the rotation by ``angle`` about ``up`` (so the new camera keeps its distance to the subject).
    """
    R, _ = cv2.Rodrigues(np.asarray(camera.rvec, dtype=float).reshape(3, 1))
    axis = np.asarray(up, dtype=float)
    Q, _ = cv2.Rodrigues((axis / np.linalg.norm(axis) * angle).reshape(3, 1))
    c = np.asarray(center, dtype=float).reshape(3)
    R2 = R @ Q.T
    t2 = np.asarray(camera.tvec, dtype=float).reshape(3) + R @ (c - Q.T @ c)
    rvec2, _ = cv2.Rodrigues(R2)
    return type(camera)(K=np.asarray(camera.K, dtype=float), rvec=rvec2.reshape(3), tvec=t2,
                        dist=np.asarray(camera.dist, dtype=float), image_size=tuple(camera.image_size))


def _depth(camera: Any, points: np.ndarray) -> np.ndarray:
    """Camera-frame z (m) of points ``(..., 3)``."""
    R, _ = cv2.Rodrigues(np.asarray(camera.rvec, dtype=float).reshape(3, 1))
    return points @ R[2] + float(np.asarray(camera.tvec, dtype=float).reshape(3)[2])


def _project(camera: Any, points: np.ndarray) -> np.ndarray:
    shape = points.shape[:-1]
    return np.asarray(camera.project(points.reshape(-1, 3)), dtype=float).reshape(*shape, 2)


def _bone_surface(p: np.ndarray, c: np.ndarray, radius: np.ndarray, shape: str, n_around: int = 12) -> np.ndarray:
    """Surface samples ``(..., S, 3)`` of an ellipsoid/cylinder around the segments ``p -> c`` ``(..., 3)``."""
    axis = c - p
    length = np.linalg.norm(axis, axis=-1, keepdims=True)
    a = axis / np.maximum(length, 1e-9)
    # Any vector not parallel to the bone gives a perpendicular basis.
    helper = np.where(np.abs(a[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    u = np.cross(a, helper)
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
    v = np.cross(a, u)
    phi = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    ring = np.cos(phi)[:, None, None] * u[None] + np.sin(phi)[:, None, None] * v[None]  # (n, ..., 3)
    ring = np.moveaxis(ring, 0, -2)  # (..., n, 3)
    r = radius[..., None, None]
    if shape == "cylinder":
        # The convex hull of the two end circles is exactly the projected cylinder.
        pts = np.concatenate([p[..., None, :] + r * ring, c[..., None, :] + r * ring], axis=-2)
    else:
        theta = np.linspace(0.0, np.pi, 7)
        mid = 0.5 * (p + c)
        along = (0.5 * length[..., None] * a[..., None, :]) * np.cos(theta)[:, None]  # (..., 7, 3)
        pts = (mid[..., None, None, :] + along[..., :, None, :]
               + r[..., None] * np.sin(theta)[:, None, None] * ring[..., None, :, :])
        pts = pts.reshape(*pts.shape[:-3], -1, 3)
    return pts


def _int_pts(uv: np.ndarray) -> np.ndarray:
    return np.round(np.clip(uv, -1e5, 1e5)).astype(np.int32)


def _draw_view(img: np.ndarray, skeleton: Any, camera: Any, joints: np.ndarray, *, style: str, shape: str,
               radii: np.ndarray, samples: np.ndarray | None, q05: np.ndarray | None, q95: np.ndarray | None,
               uv_obs: np.ndarray | None, label: str) -> np.ndarray:
    """Draw one frame of one view into ``img`` (H, W, 3) BGR in place; ``joints`` (J, 3)."""
    parents = np.asarray(skeleton.parents)
    names = [str(n) for n in skeleton.names]
    colours = [_SIDE_COLOURS[_side(n)] for n in names]
    bones = np.flatnonzero(parents >= 0)
    depth = _depth(camera, joints)
    uv = _project(camera, joints)
    in_front = depth > 1e-3
    if style == "volumetric":
        live = bones[radii[bones] > 0]
        p, c = joints[parents[live]], joints[live]
        surf = _bone_surface(p, c, radii[live], shape)  # (B, S, 3)
        surf_uv = _project(camera, surf)
        surf_depth = _depth(camera, surf)
        mean_depth = surf_depth.mean(axis=1)
        drawable = np.all(surf_depth > 1e-3, axis=1)  # False for NaN joints (failed frames) too
        near, far = (float(mean_depth[drawable].min()), float(mean_depth[drawable].max())) if drawable.any() else (0, 1)
        for b in np.argsort(-mean_depth):  # painter's order: farthest first
            if not drawable[b]:
                continue
            hull = cv2.convexHull(_int_pts(surf_uv[b]))
            # Nearer volumes are drawn brighter, so overlapping limbs stay distinguishable.
            shade = 1.0 - 0.35 * (mean_depth[b] - near) / max(far - near, 1e-6)
            colour = tuple(int(min(255, ch * shade + 60 * (1 - shade))) for ch in colours[live[b]])
            cv2.fillConvexPoly(img, hull, colour, lineType=cv2.LINE_AA)
            cv2.polylines(img, [hull], True, (60, 60, 60), 1, lineType=cv2.LINE_AA)
    else:
        for j in bones:
            if in_front[j] and in_front[parents[j]]:
                cv2.line(img, tuple(_int_pts(uv[parents[j]])), tuple(_int_pts(uv[j])), colours[j], 3, cv2.LINE_AA)
        for j in np.flatnonzero(in_front):
            cv2.circle(img, tuple(_int_pts(uv[j])), 3, (30, 30, 30), -1, cv2.LINE_AA)
    if samples is not None or (q05 is not None and q95 is not None):
        overlay = img.copy()
        if samples is not None:
            s_uv = _project(camera, samples)  # (S, J, 2)
            s_front = _depth(camera, samples) > 1e-3
            # All sample bones as one polylines call: (S * B, 2 ends, 2) segments in front of the camera.
            seg = np.stack([s_uv[:, parents[bones]], s_uv[:, bones]], axis=2).reshape(-1, 2, 2)
            ok = (s_front[:, parents[bones]] & s_front[:, bones]).reshape(-1)
            cv2.polylines(overlay, list(_int_pts(seg[ok])), False, (150, 90, 160), 1, cv2.LINE_AA)
        else:
            # Projected 5-95 % box of each joint: the 8 corners' convex hull.
            corners = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3)
            box = np.where(corners[None] == 0, q05[:, None, :], q95[:, None, :])  # (J, 8, 3)
            box_uv = _project(camera, box)
            box_front = np.all(_depth(camera, box) > 1e-3, axis=1)
            for j in np.flatnonzero(box_front):
                cv2.fillConvexPoly(overlay, cv2.convexHull(_int_pts(box_uv[j])), (150, 90, 160), cv2.LINE_AA)
        cv2.addWeighted(overlay, 0.35, img, 0.65, 0.0, dst=img)
    if uv_obs is not None:
        for k in np.flatnonzero(np.all(np.isfinite(uv_obs), axis=1)):
            cv2.drawMarker(img, tuple(_int_pts(uv_obs[k])), _MARKER, cv2.MARKER_TILTED_CROSS, 10, 2, cv2.LINE_AA)
    cv2.putText(img, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def render_frame(skeleton: Any, camera: Any, joints: np.ndarray, *, uv_obs: np.ndarray | None = None,
                 style: str = "skeleton", shape: str = "ellipsoid", samples: np.ndarray | None = None,
                 q05: np.ndarray | None = None, q95: np.ndarray | None = None, second_camera: Any = None,
                 radii: np.ndarray | None = None, label: str = "") -> np.ndarray:
    """One rendered frame, BGR ``uint8`` of shape ``(h, w, 3)`` or ``(h, 2w, 3)`` with ``second_camera``.

    ``joints`` (J, 3) metres in the skeleton's joint order; ``uv_obs`` (K, 2) pixels (NaN = missing,
    not drawn; only on the main view); ``samples`` (S, J, 3) posterior samples; ``q05``/``q95`` (J, 3).
    """
    _check_style(style, shape)
    joints = np.asarray(joints, dtype=float)
    J = len(skeleton.names)
    if joints.shape != (J, 3):
        raise InputError(f"joints must be ({J}, 3) for this skeleton, got {joints.shape}")
    if radii is None:
        lengths = _bone_lengths(skeleton, joints[None])
        radii = bone_radii(skeleton, lengths)
    views = []
    for cam, obs, tag in ((camera, uv_obs, "camera"), (second_camera, None, "view +90 deg")):
        if cam is None:
            continue
        w, h = (int(s) for s in cam.image_size)
        img = np.full((h, w, 3), _BACKGROUND, dtype=np.uint8)
        _draw_view(img, skeleton, cam, joints, style=style, shape=shape, radii=radii, samples=samples,
                   q05=q05, q95=q95, uv_obs=obs, label=f"{label} {tag}".strip())
        views.append(img)
    if len(views) == 2 and views[0].shape[0] != views[1].shape[0]:
        raise InputError("the second camera must have the same image height as the first")
    return np.concatenate(views, axis=1)


def _check_style(style: str, shape: str) -> None:
    if style not in ("skeleton", "volumetric"):
        raise InputError(f"style must be 'skeleton' or 'volumetric', got {style!r}")
    if shape not in ("ellipsoid", "cylinder"):
        raise InputError(f"shape must be 'ellipsoid' or 'cylinder', got {shape!r}")


def _bone_lengths(skeleton: Any, joints: np.ndarray) -> np.ndarray:
    """Median length (m) of the bone ending at each joint over the frames of ``joints`` (T, J, 3); 0 for the root."""
    parents = np.asarray(skeleton.parents)
    safe = np.where(parents >= 0, parents, np.arange(parents.size))
    with np.errstate(all="ignore"):
        lengths = np.nanmedian(np.linalg.norm(joints - joints[:, safe], axis=-1), axis=0)
    return np.nan_to_num(lengths, nan=0.0)


def _joint_arrays(result_or_joints3d: Any, skeleton: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    if isinstance(result_or_joints3d, (np.ndarray, list, tuple)):
        res: dict[str, np.ndarray] = {}
        joints = np.asarray(result_or_joints3d, dtype=float)
    else:
        res = result_arrays(result_or_joints3d)
        if "joints3d" not in res:
            raise InputError("the result has no joints3d to render")
        joints = np.asarray(res["joints3d"], dtype=float)
        if "joint_names" in res:
            got = [str(n) for n in res["joint_names"]]
            want = [str(n) for n in skeleton.names]
            if got != want:
                raise InputError("the result's joint_names do not match the skeleton's joints")
    if joints.ndim == 2:
        joints = joints[None]
    J = len(skeleton.names)
    if joints.ndim != 3 or joints.shape[1:] != (J, 3):
        raise InputError(f"joints3d must be (T, {J}, 3) for this skeleton, got {joints.shape}")
    if np.any(np.isinf(joints)) or not np.isfinite(joints).any():
        raise InputError("joints3d must be finite (NaN marks a failed frame) and not all NaN")
    return joints, res


def render_video(skeleton: Any, camera: Any, result_or_joints3d: Any, observations: Any = None,
                 out: str | os.PathLike = "render.mp4", style: str = "skeleton",
                 samples3d: np.ndarray | None = None, second_view: bool = True, fps: float | None = None, *,
                 shape: str = "ellipsoid", frames: Sequence[int] | None = None, strip_frames: int = 5,
                 max_samples: int = 30, scale: float = 1.0, radii: Mapping[str, float] | None = None) -> Path:
    """Render a tracked sequence to an MP4 video (``out`` ending ``.mp4``/``.avi``) or a PNG strip (``.png``).

    Parameters
    ----------
    skeleton : Skeleton (``names``, ``parents``); the joints of ``result_or_joints3d`` are in its order.
    camera : Camera of the observations (``project``, ``rvec``, ``tvec``, ``K``, ``dist``, ``image_size``).
    result_or_joints3d : ``(T, J, 3)`` metres, or a result (path, ``TrackingResult`` or mapping) whose
        ``joints3d`` is drawn and whose ``joints3d_q05``/``q95``/``samples3d`` give the uncertainty.
    observations : Observations (``uv (T, K, 2)``, NaN = missing) drawn as green crosses on the main view.
    style : ``'skeleton'`` or ``'volumetric'`` (``shape`` ``'ellipsoid'`` or ``'cylinder'`` per bone).
    samples3d : ``(T, S, J, 3)`` posterior samples, drawn faintly (at most ``max_samples`` per frame).
    second_view : add the view from the camera rotated 90° about the vertical through the subject's centre.
    fps : video frame rate (default: the observations' fps, else 30).
    frames : frame indices to draw (default: all for a video, ``strip_frames`` evenly spaced for a strip).
    scale : resize factor applied to the output images.
    radii : per-joint-name override of the bone radius (m) of the volumetric style.

    A strip puts the chosen frames side by side (main view on top, second view below). Returns ``out``.
    """
    _check_style(style, shape)
    out = Path(out)
    ext = out.suffix.lower()
    if ext not in _VIDEO_EXT | _IMAGE_EXT:
        raise InputError(f"out must end with one of {sorted(_VIDEO_EXT | _IMAGE_EXT)}, got {out.name!r}")
    joints, res = _joint_arrays(result_or_joints3d, skeleton)
    T, J, _ = joints.shape
    q05, q95 = res.get("joints3d_q05"), res.get("joints3d_q95")
    if samples3d is None:
        samples3d = res.get("samples3d")
    if samples3d is not None:
        samples3d = np.asarray(samples3d, dtype=float)
        if samples3d.ndim != 4 or samples3d.shape[0] != T or samples3d.shape[2:] != (J, 3):
            raise InputError(f"samples3d must be ({T}, S, {J}, 3), got {samples3d.shape}")
        # Evenly thinned, so the drawing cost stays bounded for thousands of samples.
        keep = np.linspace(0, samples3d.shape[1] - 1, min(max_samples, samples3d.shape[1])).astype(int)
        samples3d = samples3d[:, keep]
    for name, q in (("joints3d_q05", q05), ("joints3d_q95", q95)):
        if q is not None and np.shape(q) != joints.shape:
            raise InputError(f"{name} must have the shape of joints3d {joints.shape}, got {np.shape(q)}")
    uv = None
    if observations is not None:
        uv = np.asarray(observations.uv, dtype=float)
        if uv.shape[0] != T:
            raise InputError(f"the observations have {uv.shape[0]} frames, the poses {T}")
        if fps is None:
            fps = float(observations.fps)
    fps = 30.0 if fps is None else float(fps)
    if fps <= 0:
        raise InputError(f"fps must be positive, got {fps}")
    if frames is None:
        frames = range(T) if ext in _VIDEO_EXT else np.unique(np.linspace(0, T - 1, min(strip_frames, T)).astype(int))
    frames = [int(f) for f in frames]
    if not frames or min(frames) < 0 or max(frames) >= T:
        raise InputError(f"frames must be non-empty indices in 0..{T - 1}")

    radius = bone_radii(skeleton, _bone_lengths(skeleton, joints))
    if radii:
        names = [str(n) for n in skeleton.names]
        for name, r in radii.items():
            if name not in names:
                raise InputError(f"radii names unknown joint {name!r}")
            radius[names.index(name)] = float(r)
    second = rotated_camera(camera, np.nanmean(joints.reshape(-1, 3), axis=0)) if second_view else None

    def frame_image(t: int, both: bool) -> np.ndarray:
        img = render_frame(skeleton, camera, joints[t], uv_obs=None if uv is None else uv[t], style=style,
                           shape=shape, samples=None if samples3d is None else samples3d[t],
                           q05=None if q05 is None else q05[t], q95=None if q95 is None else q95[t],
                           second_camera=second if both else None, radii=radius, label=f"t={t}")
        if scale != 1.0:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        return img

    if not out.parent.is_dir():
        # As every verb's --out: the folder must exist (OpenCV would only say that it could not write).
        raise InputError(f"{out}: no such directory {out.parent}")
    if ext in _IMAGE_EXT:
        panels = []
        for t in frames:
            img = frame_image(t, second_view)
            if second_view:
                half = img.shape[1] // 2
                img = np.concatenate([img[:, :half], img[:, half:]], axis=0)
            panels.append(img)
        if not cv2.imwrite(str(out), np.concatenate(panels, axis=1)):
            raise InputError(f"could not write image {out}")
        return out
    first = frame_image(frames[0], second_view)
    h, w = first.shape[:2]
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise InputError(f"could not open a video writer for {out}")
    try:
        writer.write(first)
        for t in frames[1:]:
            writer.write(frame_image(t, second_view))
    finally:
        writer.release()
    return out
