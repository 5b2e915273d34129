"""Pinhole camera with OpenCV's conventions and distortion model.

A world point ``X`` (metres) maps to camera coordinates ``Xc = R(rvec) X + tvec`` (camera axes: x right,
y down, z forward), to normalised coordinates ``(x, y) = (Xc0, Xc1) / Xc2``, through the distortion
``dist = (k1, k2, p1, p2[, k3[, k4, k5, k6]])`` and finally to pixels with ``K``:
``u = fx x'' + cx``, ``v = fy y'' + cy`` - exactly what ``cv2.projectPoints`` computes. Like OpenCV,
the model has no skew (``K[0, 1]`` must be 0) and a point with ``Xc2 == 0`` is divided by 1.

The CMU world frame is y-up, so :meth:`Camera.look_at` and :meth:`Camera.preset` default to
``up = (0, 1, 0)``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from os import PathLike
from typing import Any

import cv2
import numba
import numpy as np

from .errors import FormatError, InputError

__all__ = ["DEFAULT_HIP_NAMES", "Camera"]

#: (left, right) hip joint names tried, in order, when ``Camera.preset`` is given a skeleton but no hips.
DEFAULT_HIP_NAMES: tuple[tuple[str, str], ...] = (
    ("lhipjoint", "rhipjoint"),  # ASF: end point of the hip bone = the hip joint centre
    ("LeftUpLeg", "RightUpLeg"),  # BVH (MotionBuilder rigs such as cmuGolf.bvh)
    ("LHipJoint", "RHipJoint"),  # BVH conversions of the CMU ASF skeletons
)

_DIST_LENGTHS = (4, 5, 8)
# Minimum depth (m) of any subject point in front of a preset camera; keeps projections well-conditioned.
_MIN_DEPTH = 0.5
# Horizontal root displacement (m) below which a motion counts as "in place" for the 'side' preset.
_MIN_TRAVEL = 0.2


def _check_camera_arrays(K, rvec, tvec, dist, image_size, fail: Callable[[str, str], Exception]):
    """Convert and validate camera parameters; ``fail(field, message)`` builds the exception to raise."""

    def as_float(value, name, shape_ok, shape_text):
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            raise fail(name, f"expected {shape_text} numbers") from None
        if not shape_ok(arr.shape):
            raise fail(name, f"expected {shape_text} numbers, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise fail(name, "contains non-finite numbers")
        return arr

    K = as_float(K, "K", lambda s: s == (3, 3), "a 3x3 matrix of")
    if K[0, 1] != 0.0 or K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
        raise fail("K", "must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (OpenCV's model has no skew)")
    # Relative test: K is upper triangular, so it is invertible iff fx and fy are non-zero.
    if abs(K[0, 0]) < 1e-9 * max(1.0, abs(K[0, 2])) or abs(K[1, 1]) < 1e-9 * max(1.0, abs(K[1, 2])):
        raise fail("K", f"is not invertible (fx={K[0, 0]:g}, fy={K[1, 1]:g})")
    rvec = as_float(rvec, "rvec", lambda s: s == (3,), "3")
    tvec = as_float(tvec, "tvec", lambda s: s == (3,), "3")
    dist = as_float(dist, "dist", lambda s: len(s) == 1 and s[0] in _DIST_LENGTHS, "4, 5 or 8")
    if dist.shape[0] == 4:
        dist = np.concatenate([dist, [0.0]])
    try:
        size = np.array(image_size, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise fail("image_size", "expected [width, height] in pixels") from None
    if size.shape != (2,) or not np.all(np.isfinite(size)) or np.any(size != np.round(size)) or np.any(size < 1):
        raise fail("image_size", f"expected two positive integers [width, height], got {image_size!r}")
    if np.any(size > 1e6):
        raise fail("image_size", f"implausibly large image size {image_size!r}")
    return K, rvec, tvec, dist, (int(size[0]), int(size[1]))


@dataclass(frozen=True, eq=False)
class Camera:
    """Calibrated pinhole camera (OpenCV model).

    Attributes:
        K: (3, 3) intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, pixels.
        rvec: (3,) rotation vector (radians) of the world-to-camera rotation.
        tvec: (3,) translation (metres): ``Xc = R X + tvec``.
        dist: (5,) or (8,) distortion coefficients ``k1, k2, p1, p2, k3[, k4, k5, k6]``; 4 are padded to 5.
        image_size: ``(width, height)`` in pixels.
    """

    K: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    dist: np.ndarray = None  # type: ignore[assignment]
    image_size: tuple[int, int] = (640, 480)

    def __post_init__(self):
        dist = np.zeros(5) if self.dist is None else self.dist
        K, rvec, tvec, dist, size = _check_camera_arrays(
            self.K, self.rvec, self.tvec, dist, self.image_size, lambda f, m: InputError(f"camera.{f}: {m}")
        )
        for name, arr in (("K", K), ("rvec", rvec), ("tvec", tvec), ("dist", dist)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "image_size", size)
        R, _ = cv2.Rodrigues(rvec)
        R.setflags(write=False)
        object.__setattr__(self, "_R", R)
        coefficients = np.zeros(8)
        coefficients[: dist.shape[0]] = dist
        projection = np.r_[R.ravel(), self.tvec, K[0, 0], K[1, 1], K[0, 2], K[1, 2], coefficients,
                           float(np.any(coefficients))]
        object.__setattr__(self, "_projection", tuple(float(v) for v in projection))

    @property
    def R(self) -> np.ndarray:
        """(3, 3) world-to-camera rotation matrix."""
        return self._R

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates (metres)."""
        return -self._R.T @ self.tvec

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.image_size == other.image_size
            and self.dist.shape == other.dist.shape
            and all(np.array_equal(getattr(self, n), getattr(other, n)) for n in ("K", "rvec", "tvec", "dist"))
        )

    __hash__ = None  # type: ignore[assignment]

    # ------------------------------------------------------------------ projection
    @staticmethod
    def _points(points) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim < 1 or pts.shape[-1] != 3:
            raise InputError(f"points must have shape (..., 3), got {pts.shape}")
        return pts

    def project(self, points) -> np.ndarray:
        """Project world points (metres) to pixels as ``cv2.projectPoints`` does (a test checks it to 1e-9 px).

        Args:
            points: (..., 3) world coordinates.
        Returns:
            (..., 2) pixel coordinates ``(u, v)``.
        """
        pts = self._points(points)
        uv, _ = _project(np.ascontiguousarray(pts.reshape(-1, 3)), self.projection_parameters, False)
        return uv.reshape(pts.shape[:-1] + (2,))

    def project_jacobian(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Project world points and differentiate the pixels with respect to the points, analytically.

        Args:
            points: (..., 3) world coordinates, metres.
        Returns:
            uv (..., 2) pixels (equal to :meth:`project`), and J (..., 2, 3) with
            ``J[..., i, k] = d uv_i / d X_k`` in pixels per metre.
        """
        pts = self._points(points)
        uv, jac = _project(np.ascontiguousarray(pts.reshape(-1, 3)), self.projection_parameters, True)
        return uv.reshape(pts.shape[:-1] + (2,)), jac.reshape(pts.shape[:-1] + (2, 3))

    @property
    def projection_parameters(self) -> tuple[float, ...]:
        """25 numbers for compiled code that projects points itself (:func:`project_point`): R row by row (9),
        tvec (3), fx, fy, cx, cy, the 8 distortion coefficients and 1.0 if any is non-zero (else 0.0)."""
        return self._projection

    # ------------------------------------------------------------------ construction
    @classmethod
    def look_at(
        cls,
        eye,
        target,
        up=(0.0, 1.0, 0.0),
        focal: float = 800.0,
        image_size: tuple[int, int] = (640, 480),
    ) -> Camera:
        """Camera at ``eye`` (metres) looking at ``target``, image x axis horizontal with respect to ``up``.

        The principal point is the image centre, there is no distortion and ``fx = fy = focal`` (pixels).
        """
        eye = np.asarray(eye, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        up = np.asarray(up, dtype=np.float64)
        if eye.shape != (3,) or target.shape != (3,) or up.shape != (3,):
            raise InputError("look_at: eye, target and up must be 3-vectors")
        if not (np.all(np.isfinite(eye)) and np.all(np.isfinite(target)) and np.all(np.isfinite(up))):
            raise InputError("look_at: eye, target and up must be finite")
        if not np.isfinite(focal) or focal <= 0:
            raise InputError(f"look_at: focal must be a positive number of pixels, got {focal!r}")
        forward = target - eye
        norm = np.linalg.norm(forward)
        if norm < 1e-12:
            raise InputError("look_at: eye and target coincide")
        z_axis = forward / norm
        x_axis = np.cross(z_axis, up)  # image right; y down follows as z × x
        if np.linalg.norm(x_axis) < 1e-9 * max(1.0, np.linalg.norm(up)):
            raise InputError("look_at: the viewing direction is parallel to 'up'")
        x_axis /= np.linalg.norm(x_axis)
        y_axis = np.cross(z_axis, x_axis)
        R = np.stack([x_axis, y_axis, z_axis])
        rvec, _ = cv2.Rodrigues(R)
        w, h = image_size
        K = np.array([[focal, 0.0, w / 2.0], [0.0, focal, h / 2.0], [0.0, 0.0, 1.0]])
        return cls(K=K, rvec=rvec.ravel(), tvec=-R @ eye, dist=np.zeros(5), image_size=image_size)

    @classmethod
    def preset(
        cls,
        name: str,
        positions,
        skeleton: Any = None,
        *,
        left_hip: int | str | None = None,
        right_hip: int | str | None = None,
        root: int | str = 0,
        image_size: tuple[int, int] = (640, 480),
        focal: float | None = None,
        margin: float = 0.1,
        up=(0.0, 1.0, 0.0),
        azimuth_deg: float = 0.0,
    ) -> Camera:
        """A camera that frames a whole motion, from the front ('face') or from the side ('side').

        The camera looks horizontally from the mean root height towards the subject; its distance is the
        smallest one at which every joint of every frame projects inside the image, at least
        ``margin * width`` (``margin * height``) pixels from the borders.

        - 'face': the viewing axis is the mean over frames of the horizontal direction ``up × (right hip -
          left hip)``, i.e. the direction the pelvis faces; the camera stands in front of the subject.
        - 'side': the viewing axis is horizontal and perpendicular to the direction of travel (root
          displacement from the first to the last frame); the camera stands on the subject's left of
          travel. If the root moves less than 0.2 m the hip line is used instead (camera on the left).

        Args:
            name: 'face' or 'side'.
            positions: (T, J, 3) joint positions, metres, world frame ((J, 3): one frame).
            skeleton: optional object with ``names`` to resolve joint names; with it the hips default to
                the first pair of :data:`DEFAULT_HIP_NAMES` present.
            left_hip, right_hip: joint indices or names (names need ``skeleton``).
            root: index or name of the root joint (default 0).
            image_size: (width, height) pixels.
            focal: focal length in pixels; default ``1.25 * width``.
            margin: free border as a fraction of the image size, in [0, 0.5).
            up: world up direction.
            azimuth_deg: extra rotation of the viewpoint about ``up`` through the subject, degrees
                (counter-clockwise seen from above; 90 turns 'face' into a view from the subject's left).
        """
        if name not in ("face", "side"):
            raise InputError(f"unknown camera preset {name!r}; expected 'face' or 'side'")
        P = np.asarray(positions, dtype=np.float64)
        if P.ndim == 2:
            P = P[None]
        if P.ndim != 3 or P.shape[-1] != 3 or P.shape[0] == 0 or P.shape[1] == 0:
            raise InputError(f"positions must have shape (T, J, 3), got {np.shape(positions)}")
        if not np.all(np.isfinite(P)):
            raise InputError("positions contain non-finite values")
        if not (0.0 <= margin < 0.5):
            raise InputError(f"margin must be in [0, 0.5), got {margin!r}")
        w, h = image_size
        f = 1.25 * w if focal is None else float(focal)
        if not np.isfinite(f) or f <= 0:
            raise InputError(f"focal must be a positive number of pixels, got {focal!r}")
        up = np.asarray(up, dtype=np.float64)
        if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) == 0:
            raise InputError("up must be a non-zero finite 3-vector")
        up = up / np.linalg.norm(up)

        names = None if skeleton is None else list(skeleton.names)

        def resolve(joint, what):
            if isinstance(joint, str):
                if names is None:
                    raise InputError(f"{what} given by name ({joint!r}) needs the skeleton")
                if joint not in names:
                    raise InputError(f"{what}: unknown joint {joint!r}; joints are {', '.join(names)}")
                return names.index(joint)
            idx = int(joint)
            if not 0 <= idx < P.shape[1]:
                raise InputError(f"{what}: joint index {idx} out of range for {P.shape[1]} joints")
            return idx

        if (left_hip is None) != (right_hip is None):
            raise InputError("give both left_hip and right_hip, or neither")
        if left_hip is None and names is not None:
            for left_name, right_name in DEFAULT_HIP_NAMES:
                if left_name in names and right_name in names:
                    left_hip, right_hip = left_name, right_name
                    break
        hips = None if left_hip is None else (resolve(left_hip, "left_hip"), resolve(right_hip, "right_hip"))
        root_idx = resolve(root, "root")

        def horizontal(v):
            return v - (v @ up)[..., None] * up

        def mean_direction(vectors):
            """Mean of the per-frame horizontal unit vectors, normalised; None when they cancel out."""
            hv = horizontal(vectors)
            norms = np.linalg.norm(hv, axis=-1)
            ok = norms > 1e-9
            if not np.any(ok):
                return None
            mean = (hv[ok] / norms[ok, None]).mean(axis=0)
            # A subject that turns around has no single facing; demand a clear majority direction.
            return mean / np.linalg.norm(mean) if np.linalg.norm(mean) > 0.1 else None

        travel = horizontal(P[-1, root_idx] - P[0, root_idx])
        moves = np.linalg.norm(travel) >= _MIN_TRAVEL
        if name == "face":
            if hips is None:
                raise InputError("the 'face' preset needs the hip joints (left_hip=, right_hip= or a skeleton)")
            axis = mean_direction(np.cross(up, P[:, hips[1]] - P[:, hips[0]]))
            if axis is None and moves:
                axis = travel / np.linalg.norm(travel)
            if axis is None:
                raise InputError("cannot tell which way the subject faces (hip line degenerate or turning)")
        else:
            if moves:
                axis = np.cross(up, travel)
                axis /= np.linalg.norm(axis)
            elif hips is not None:
                axis = mean_direction(P[:, hips[0]] - P[:, hips[1]])
                if axis is None:
                    raise InputError("cannot find a side direction: no travel and a degenerate hip line")
            else:
                raise InputError("the subject barely moves; the 'side' preset then needs left_hip/right_hip")

        if azimuth_deg:
            if not np.isfinite(azimuth_deg):
                raise InputError(f"azimuth_deg must be finite, got {azimuth_deg!r}")
            a = np.deg2rad(azimuth_deg)
            axis = np.cos(a) * axis + np.sin(a) * np.cross(up, axis)  # Rodrigues; axis is perpendicular to up

        # Camera axes for a camera at c + dist * axis looking along -axis (OpenCV: x right, y down).
        z_axis = -axis
        x_axis = np.cross(z_axis, up)
        x_axis /= np.linalg.norm(x_axis)
        y_axis = np.cross(z_axis, x_axis)
        flat = P.reshape(-1, 3)
        height = P[:, root_idx] @ up
        along_x = flat @ x_axis
        along_a = flat @ axis
        # Reference point: horizontally centred on the cloud's extent, at the mean root height.
        centre = (
            0.5 * (along_x.min() + along_x.max()) * x_axis
            + 0.5 * (along_a.min() + along_a.max()) * axis
            + height.mean() * up
        )
        rel = flat - centre
        x = rel @ x_axis
        y = rel @ y_axis
        depth_offset = rel @ axis  # a point's depth is dist - depth_offset
        half_w = w * (0.5 - margin)
        half_h = h * (0.5 - margin)
        needed = np.maximum(f * np.abs(x) / max(half_w, 1e-12), f * np.abs(y) / max(half_h, 1e-12))
        dist = float(np.max(np.maximum(needed, _MIN_DEPTH) + depth_offset))
        return cls.look_at(centre + dist * axis, centre, up=up, focal=f, image_size=image_size)

    def body_pose(self, points, uv, start=None) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The world pose of a rigid body seen in the image (perspective-n-point, ``cv2.solvePnP``).

        Args:
            points: (N, 3) points of the body in its own frame, metres, N >= 4 (not all on a line).
            uv: (N, 2) their pixel positions.
            start: None for the global least-squares pose (SQPnP, then Levenberg-Marquardt); or a world pose
                ``(rvec (3,), position (3,))`` to refine locally (Levenberg-Marquardt from it, the
                ``SOLVEPNP_ITERATIVE`` solver with it as the extrinsic guess; ~0.1 ms for 7 points).
        Returns:
            ``(rvec (3,), position (3,), rms)``: the body maps to the world as ``X = R(rvec) p + position``,
            and ``rms`` is the root-mean-square reprojection error in pixels; None when OpenCV finds no
            pose with every point in front of the camera.
        """
        p = np.ascontiguousarray(self._points(points).reshape(-1, 3))
        q = np.ascontiguousarray(np.asarray(uv, dtype=np.float64).reshape(-1, 2))
        if len(p) < 4 or len(q) != len(p):
            raise InputError(f"need >= 4 points and as many pixels, got {len(p)} and {len(q)}")
        try:
            if start is None:
                # SQPnP finds the global least-squares pose without a start; LM then polishes it.
                ok, rvec, tvec = cv2.solvePnP(p, q, self.K, self.dist, flags=cv2.SOLVEPNP_SQPNP)
                if ok:
                    rvec, tvec = cv2.solvePnPRefineLM(p, q, self.K, self.dist, rvec, tvec)
            else:
                world_rvec, position = (np.asarray(v, dtype=np.float64).reshape(3) for v in start)
                rvec = cv2.Rodrigues(self._R @ cv2.Rodrigues(world_rvec)[0])[0]
                tvec = (self._R @ position + self.tvec).reshape(3, 1)
                ok, rvec, tvec = cv2.solvePnP(p, q, self.K, self.dist, rvec, tvec, useExtrinsicGuess=True,
                                              flags=cv2.SOLVEPNP_ITERATIVE)
        except cv2.error:
            return None
        if not ok:
            return None
        body_to_camera, _ = cv2.Rodrigues(rvec)
        if np.any((p @ body_to_camera.T + tvec.ravel())[:, 2] <= 0):
            return None
        R = self._R.T @ body_to_camera
        position = self._R.T @ (tvec.ravel() - self.tvec)
        rms = float(np.sqrt(np.mean(np.sum((self.project(p @ R.T + position) - q) ** 2, axis=1))))
        return cv2.Rodrigues(R)[0].ravel(), position, rms

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``K``, ``rvec``, ``tvec``, ``dist`` (as in the observation format) and ``image_size``."""
        return {
            "K": self.K.tolist(),
            "rvec": self.rvec.tolist(),
            "tvec": self.tvec.tolist(),
            "dist": self.dist.tolist(),
            "image_size": list(self.image_size),
        }

    @classmethod
    def from_dict(
        cls,
        d: Mapping[str, Any],
        path: str | PathLike | None = None,
        *,
        image_size: Sequence[int] | None = None,
        field: str = "camera",
    ) -> Camera:
        """Build a camera from a parsed JSON object, raising FormatError naming the bad field.

        ``image_size`` comes from ``d['image_size']`` or the argument (the observation format keeps it at the
        top level); ``dist`` is optional (no distortion).
        """

        def fail(name, message):
            return FormatError(message, path=path, field=f"{field}.{name}" if name else field)

        if not isinstance(d, Mapping):
            raise fail("", f"expected an object, got {type(d).__name__}")
        for key in ("K", "rvec", "tvec"):
            if key not in d:
                raise fail(key, "missing")
        for key in ("K", "rvec", "tvec", "dist"):
            if key in d:
                _reject_non_numbers(d[key], lambda sub, m, key=key: fail(key + sub, m))
        size = d.get("image_size", image_size)
        if size is None:
            raise fail("image_size", "missing")
        if "image_size" in d and image_size is not None and d["image_size"] != list(image_size):
            raise fail("image_size", f"{d['image_size']!r} disagrees with the image size {list(image_size)!r}")
        if isinstance(size, (list, tuple)):
            _reject_non_numbers(size, lambda sub, m: fail("image_size" + sub, m))
        dist = d.get("dist", [0.0] * 5)
        K, rvec, tvec, dist, size = _check_camera_arrays(d["K"], d["rvec"], d["tvec"], dist, size, fail)
        return cls(K=K, rvec=rvec, tvec=tvec, dist=dist, image_size=size)


def _reject_non_numbers(value, fail: Callable[[str, str], Exception], sub: str = "") -> None:
    """Raise ``fail(subfield, message)`` at the first leaf of nested lists that is not a real number.

    JSON booleans are Python ints and strings would be parsed by numpy, so both are rejected here.
    """
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _reject_non_numbers(item, fail, f"{sub}[{i}]")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(sub, f"expected a number, got {_describe(value)}")


def _describe(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return f"the string {value[:30]!r}"
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return "a list"
    return type(value).__name__


@numba.njit(cache=True, inline="always")
def project_point(camera, x_w, y_w, z_w, want_jac):
    """Pixels ``(u, v)`` of the world point ``(x_w, y_w, z_w)`` and, with ``want_jac``, ``d(u, v) / d point`` (pixels
    per metre; zeros otherwise), as ``(u, v, j00, j01, j02, j10, j11, j12)``, with OpenCV's model: a point at camera
    depth 0 is divided by 1. ``camera`` is :attr:`Camera.projection_parameters`.

    Compiled and called point by point, so that compiled terms of the posterior (``sgprob.image_term``) project
    with the same code as :meth:`Camera.project`. Numbers in, numbers out, inlined into its caller: array
    arguments would have their reference counts changed at every call, and a call between compiled functions
    costs several times the arithmetic (4.4x for a batch of points, measured).
    """
    xc = camera[0] * x_w + camera[1] * y_w + camera[2] * z_w + camera[9]
    yc = camera[3] * x_w + camera[4] * y_w + camera[5] * z_w + camera[10]
    zc = camera[6] * x_w + camera[7] * y_w + camera[8] * z_w + camera[11]
    inv_z = 1.0 / zc if zc != 0.0 else 1.0
    x, y = xc * inv_z, yc * inv_z
    fx, fy, cx, cy = camera[12], camera[13], camera[14], camera[15]
    if camera[24] == 0.0:
        u, v = fx * x + cx, fy * y + cy
        a00, a01, a10, a11 = fx, 0.0, 0.0, fy
    else:
        k1, k2, p1, p2, k3, k4, k5, k6 = camera[16:24]
        r2 = x * x + y * y
        num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        rad = num / den
        u = fx * (x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)) + cx
        v = fy * (y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y) + cy
        # d(pixels) / d(x, y)
        drad = ((k1 + r2 * (2 * k2 + 3 * k3 * r2)) * den - num * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / (den * den)
        a00 = fx * (rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x)
        a01 = fx * (2 * x * y * drad + 2 * p1 * x + 2 * p2 * y)
        a10 = fy * (2 * x * y * drad + 2 * p1 * x + 2 * p2 * y)
        a11 = fy * (rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x)
    if not want_jac:
        return u, v, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    # d(x, y) / d(camera point) is [[1/z, 0, −x/z], [0, 1/z, −y/z]] (0 in the last column at z = 0), then R.
    bx = -x * inv_z if zc != 0.0 else 0.0
    by = -y * inv_z if zc != 0.0 else 0.0
    m00, m01, m02 = a00 * inv_z, a01 * inv_z, a00 * bx + a01 * by
    m10, m11, m12 = a10 * inv_z, a11 * inv_z, a10 * bx + a11 * by
    return (u, v,
            m00 * camera[0] + m01 * camera[3] + m02 * camera[6],
            m00 * camera[1] + m01 * camera[4] + m02 * camera[7],
            m00 * camera[2] + m01 * camera[5] + m02 * camera[8],
            m10 * camera[0] + m11 * camera[3] + m12 * camera[6],
            m10 * camera[1] + m11 * camera[4] + m12 * camera[7],
            m10 * camera[2] + m11 * camera[5] + m12 * camera[8])


@numba.njit(cache=True)
def _project(points, camera, want_jac):
    n_points = points.shape[0]
    uv = np.empty((n_points, 2))
    jac = np.empty((n_points if want_jac else 0, 2, 3))
    for n in range(n_points):
        u, v, j00, j01, j02, j10, j11, j12 = project_point(camera, points[n, 0], points[n, 1], points[n, 2], want_jac)
        uv[n, 0], uv[n, 1] = u, v
        if want_jac:
            jac[n, 0, 0], jac[n, 0, 1], jac[n, 0, 2] = j00, j01, j02
            jac[n, 1, 0], jac[n, 1, 1], jac[n, 1, 2] = j10, j11, j12
    return uv, jac
