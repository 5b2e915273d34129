"""2D keypoint observations: the ``sgprob-observations/1`` JSON format, and synthetic observations.

:func:`read_observations` implements the format of ``shared/spec/formats.md`` and rejects anything
else with a :class:`~sgprob.errors.FormatError` that names the file and the offending field
(``frames[3][2]``, ``camera.K``, ...). :func:`simulate` makes observations from motion capture with a
known ground truth.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from .camera import Camera, _describe
from .errors import FormatError, InputError
from .results import TrackingResult

__all__ = [
    "OBSERVATIONS_FORMAT",
    "PAPER_KEYPOINTS",
    "Observations",
    "RootInit",
    "parse_observations",
    "read_observations",
    "simulate",
    "write_observations",
]

OBSERVATIONS_FORMAT = "sgprob-observations/1"

# The keypoint sets of the paper's experiments (Urtasun et al. 2005, §5), by joint name of the data sets'
# skeletons. Golf (CMU BVH, a joint names its ORIGIN): knees = LeftLeg/RightLeg, ankles =
# LeftFoot/RightFoot, head = Head_end (top of the head), hands = LeftHand/RightHand (where the hand
# starts). Walk (CMU ASF, a bone names its END point): ankles = ltibia/rtibia, knees = lfemur/rfemur,
# chest = thorax (base of the neck), head = head (top of the head), left shoulder = lclavicle, left
# elbow = lhumerus, left hand = lwrist: the lradius end is the wrist, the lwrist end is where the hand
# bones start (lhand and lthumb hang from it).
PAPER_KEYPOINTS: dict[str, tuple[str, ...]] = {
    "golf": ("LeftLeg", "RightLeg", "LeftFoot", "RightFoot", "Head_end", "LeftHand", "RightHand"),
    "walk": ("ltibia", "rtibia", "lfemur", "rfemur", "thorax", "head", "lclavicle", "lhumerus", "lwrist"),
}


@dataclass(frozen=True)
class RootInit:
    """Rough world pose of the root at frame 0: position (3,) metres, rotation vector (3,) radians."""

    root_position: np.ndarray
    root_rvec: np.ndarray

    def __post_init__(self):
        for name in ("root_position", "root_rvec"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise InputError(f"RootInit.{name} must be 3 finite numbers, got {getattr(self, name)!r}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)


@dataclass(eq=False)
class Observations:
    """Keypoint tracks of one monocular video.

    Attributes:
        fps: frames per second of the observations.
        image_size: (width, height) pixels.
        camera: the calibrated camera.
        keypoints: K joint names (see the spec for what each denotes).
        uv: (T, K, 2) pixel positions, NaN where a keypoint is missing.
        confidence: (T, K) in [0, 1], 0 exactly where a keypoint is missing.
        init: rough root pose at frame 0, or None.
    """

    fps: float
    image_size: tuple[int, int]
    camera: Camera
    keypoints: list[str]
    uv: np.ndarray
    confidence: np.ndarray
    init: RootInit | None = None

    def __post_init__(self):
        fps = float(self.fps)
        if not (math.isfinite(fps) and fps > 0):
            raise InputError(f"fps must be positive and finite, got {self.fps!r}")
        self.fps = fps
        if not isinstance(self.camera, Camera):
            raise InputError(f"camera must be a Camera, got {type(self.camera).__name__}")
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        if self.image_size != self.camera.image_size:
            raise InputError(f"image_size {self.image_size} differs from the camera's {self.camera.image_size}")
        self.keypoints = [str(k) for k in self.keypoints]
        if len(set(self.keypoints)) != len(self.keypoints):
            raise InputError(f"duplicate keypoint names in {self.keypoints}")
        K = len(self.keypoints)
        uv = np.array(self.uv, dtype=np.float64)
        conf = np.array(self.confidence, dtype=np.float64)
        if uv.ndim != 3 or uv.shape[1:] != (K, 2):
            raise InputError(f"uv must have shape (T, {K}, 2), got {uv.shape}")
        if conf.shape != uv.shape[:2]:
            raise InputError(f"confidence must have shape {uv.shape[:2]}, got {conf.shape}")
        if np.any(np.isinf(uv)) or not np.all(np.isfinite(conf)):
            raise InputError("uv may hold NaN for missing keypoints but no infinities; confidence must be finite")
        if np.any((conf < 0) | (conf > 1)):
            raise InputError("confidence must lie in [0, 1]")
        # One canonical "missing" state, so downstream code can test either array.
        missing = np.isnan(uv).any(axis=-1) | (conf == 0)
        uv[missing] = np.nan
        conf[missing] = 0.0
        self.uv = uv
        self.confidence = conf
        if self.init is not None and not isinstance(self.init, RootInit):
            raise InputError(f"init must be a RootInit or None, got {type(self.init).__name__}")

    @property
    def n_frames(self) -> int:
        return self.uv.shape[0]

    @property
    def missing(self) -> np.ndarray:
        """(T, K) bool, True where a keypoint is missing."""
        return self.confidence == 0

    def first_frames(self, n: int) -> Observations:
        """The first ``n`` frames (``init`` still describes frame 0)."""
        if not 1 <= n:
            raise InputError(f"need at least one frame, got {n}")
        return dataclasses.replace(self, uv=self.uv[:n], confidence=self.confidence[:n])


# ---------------------------------------------------------------------------------------- reading
def read_observations(path: str | PathLike, skeleton: Any = None) -> Observations:
    """Read an ``sgprob-observations/1`` file.

    Args:
        path: the JSON file.
        skeleton: optional object with ``names``; keypoints it does not have are rejected.
    Raises:
        FormatError naming the file, and the field or line/column, of the first problem.
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise FormatError(f"cannot read the file ({exc.strerror or exc})", path=path) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(f"not UTF-8 text (byte {exc.start})", path=path) from None
    try:
        # NaN/Infinity literals are accepted here and rejected later with the field that holds them.
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(f"invalid JSON: {exc.msg} (column {exc.colno})", path=path, line=exc.lineno) from None
    except RecursionError:
        raise FormatError("invalid JSON: nested too deeply", path=path) from None
    return parse_observations(doc, path=path, skeleton=skeleton)


def _number(value, field: str, path, *, allow_null: bool = False) -> float:
    if value is None and allow_null:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FormatError(f"expected a number, got {_describe(value)}", path=path, field=field)
    try:
        out = float(value)
    except OverflowError:
        out = math.inf
    if not math.isfinite(out):
        raise FormatError(f"non-finite number {value!r} (use null for a missing value)", path=path, field=field)
    return out


def _vector(value, n: int, field: str, path) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        got = f"{len(value)} values" if isinstance(value, list) else _describe(value)
        raise FormatError(f"expected a list of {n} numbers, got {got}", path=path, field=field)
    return np.array([_number(v, f"{field}[{i}]", path) for i, v in enumerate(value)])


def _close_matches(name: str, names: Sequence[str]) -> str:
    import difflib

    close = difflib.get_close_matches(name, names, n=3)
    return f" (did you mean {', '.join(map(repr, close))}?)" if close else ""


def parse_observations(doc: Any, path: str | PathLike | None = None, skeleton: Any = None) -> Observations:
    """Validate an already-parsed JSON document (see :func:`read_observations`)."""
    if not isinstance(doc, Mapping):
        raise FormatError(f"the document must be a JSON object, got {_describe(doc)}", path=path)
    if "format" not in doc:
        raise FormatError(f"missing; expected {OBSERVATIONS_FORMAT!r}", path=path, field="format")
    if doc["format"] != OBSERVATIONS_FORMAT:
        raise FormatError(f"expected {OBSERVATIONS_FORMAT!r}, got {doc['format']!r:.60}", path=path, field="format")
    for key in ("fps", "image_size", "camera", "keypoints", "frames"):
        if key not in doc:
            raise FormatError("missing", path=path, field=key)

    fps = _number(doc["fps"], "fps", path)
    if fps <= 0:
        raise FormatError(f"must be positive, got {fps:g}", path=path, field="fps")

    size = doc["image_size"]
    if not isinstance(size, list) or len(size) != 2:
        raise FormatError("expected [width, height]", path=path, field="image_size")
    wh = [_number(v, f"image_size[{i}]", path) for i, v in enumerate(size)]
    if any(v != round(v) or v < 1 or v > 1e6 for v in wh):
        raise FormatError(f"expected two positive integers, got {size!r}", path=path, field="image_size")
    image_size = (int(wh[0]), int(wh[1]))

    camera = Camera.from_dict(doc["camera"], path=path, image_size=image_size)

    keypoints = doc["keypoints"]
    if not isinstance(keypoints, list) or not keypoints:
        raise FormatError("expected a non-empty list of joint names", path=path, field="keypoints")
    valid_names = None if skeleton is None else list(skeleton.names)
    seen: set[str] = set()
    for i, name in enumerate(keypoints):
        if not isinstance(name, str) or not name:
            raise FormatError(f"expected a joint name, got {_describe(name)}", path=path, field=f"keypoints[{i}]")
        if name in seen:
            raise FormatError(f"duplicate keypoint {name!r}", path=path, field=f"keypoints[{i}]")
        seen.add(name)
        if valid_names is not None and name not in valid_names:
            raise FormatError(
                f"unknown joint {name!r} for this skeleton{_close_matches(name, valid_names)}; "
                f"joints are {', '.join(valid_names)}",
                path=path,
                field=f"keypoints[{i}]",
            )
    K = len(keypoints)

    uv, confidence = _parse_frames(doc["frames"], K, path)

    init = None
    if doc.get("init") is not None:
        value = doc["init"]
        if not isinstance(value, Mapping):
            raise FormatError(f"expected an object or null, got {_describe(value)}", path=path, field="init")
        for key in ("root_position", "root_rvec"):
            if key not in value:
                raise FormatError("missing", path=path, field=f"init.{key}")
        init = RootInit(
            _vector(value["root_position"], 3, "init.root_position", path),
            _vector(value["root_rvec"], 3, "init.root_rvec", path),
        )
    return Observations(fps, image_size, camera, list(keypoints), uv, confidence, init)


def _parse_frames(frames, K: int, path) -> tuple[np.ndarray, np.ndarray]:
    """``frames`` -> uv (T, K, 2) with NaN where missing, confidence (T, K)."""
    if not isinstance(frames, list) or not frames:
        raise FormatError("expected a non-empty list of frames", path=path, field="frames")
    T = len(frames)
    uv = np.full((T, K, 2), np.nan)
    conf = np.zeros((T, K))
    for t, frame in enumerate(frames):
        if not isinstance(frame, list):
            raise FormatError(f"expected a list of {K} [u, v, c] entries, got {_describe(frame)}",
                              path=path, field=f"frames[{t}]")
        if len(frame) != K:
            raise FormatError(f"has {len(frame)} entries, expected one per keypoint ({K})",
                              path=path, field=f"frames[{t}]")
        for k, entry in enumerate(frame):
            where = f"frames[{t}][{k}]"
            if not isinstance(entry, list) or len(entry) != 3:
                got = f"{len(entry)} values" if isinstance(entry, list) else _describe(entry)
                raise FormatError(f"expected [u, v, c], got {got}", path=path, field=where)
            u = _number(entry[0], where + "[0]", path, allow_null=True)
            v = _number(entry[1], where + "[1]", path, allow_null=True)
            c = _number(entry[2], where + "[2]", path)
            if not 0.0 <= c <= 1.0:
                raise FormatError(f"confidence {c:g} outside [0, 1]", path=path, field=where + "[2]")
            if c > 0 and not (math.isnan(u) or math.isnan(v)):
                uv[t, k] = (u, v)
                conf[t, k] = c
    return uv, conf


# ---------------------------------------------------------------------------------------- writing
def write_observations(obs: Observations, path: str | PathLike) -> Path:
    """Write ``obs`` as ``sgprob-observations/1`` JSON (one frame per line); missing -> ``[null, null, 0]``."""
    header = {
        "format": OBSERVATIONS_FORMAT,
        "fps": obs.fps,
        "image_size": list(obs.image_size),
        "camera": {k: v for k, v in obs.camera.to_dict().items() if k != "image_size"},
        "keypoints": list(obs.keypoints),
    }
    lines = ["{"]
    lines += [f"  {json.dumps(k)}: {json.dumps(v)}," for k, v in header.items()]
    if obs.init is not None:
        init = {"root_position": obs.init.root_position.tolist(), "root_rvec": obs.init.root_rvec.tolist()}
        lines.append(f'  "init": {json.dumps(init)},')
    lines.append('  "frames": [')
    # Python's float repr is the shortest string that reads back to the same double.
    missing = obs.missing.tolist()
    uv = obs.uv.tolist()
    conf = obs.confidence.tolist()
    frame_lines = [
        "    ["
        + ", ".join(
            "[null, null, 0]" if gone else f"[{u!r}, {v!r}, {c!r}]"
            for gone, (u, v), c in zip(missing[t], uv[t], conf[t])
        )
        + "]"
        for t in range(obs.n_frames)
    ]
    lines.append(",\n".join(frame_lines))
    lines += ["  ]", "}"]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


# ---------------------------------------------------------------------------------------- simulation
def simulate(
    motion,
    keypoints: Sequence[str],
    camera: str | Camera = "face",
    noise: float = 3.0,
    dropout: float = 0.0,
    rng: np.random.Generator | int | None = None,
    start: int = 0,
    stop: int | None = None,
    step: int = 4,
    layout: Any = None,
    image_size: tuple[int, int] = (640, 480),
    azimuth_deg: float = 0.0,
) -> tuple[Observations, TrackingResult]:
    """Synthetic observations of a motion, and the ground truth in the result-file layout.

    Args:
        motion: a :class:`sgprob.mocap.Motion`; frames ``start:stop:step`` are used.
        keypoints: joint names to observe.
        camera: 'face', 'side' (:meth:`Camera.preset` on the selected frames) or a Camera.
        noise: standard deviation of the Gaussian pixel noise.
        dropout: probability that a keypoint is missing in a frame (independently).
        rng: seed or Generator for the noise and the dropout.
        layout: optional PoseLayout; when given the truth carries ``pose`` (T, D) = y.
        image_size: (width, height) for a preset camera.
        azimuth_deg: extra azimuth of a preset camera about the vertical (see :meth:`Camera.preset`).
    Returns:
        (observations, truth): ``truth`` has backend 'truth', prior 'none', every joint in
        ``joints3d``, ``root`` (T, 6) = root position and rotation vector, and the extras ``channels``
        (T, C, the full channel matrix) and ``frame_index`` (T,, indices into ``motion``).
    """
    if not (math.isfinite(noise) and noise >= 0):
        raise InputError(f"noise must be a non-negative number of pixels, got {noise!r}")
    if not (0.0 <= dropout <= 1.0):
        raise InputError(f"dropout must be a probability in [0, 1], got {dropout!r}")
    rng = np.random.default_rng(rng)
    skeleton = motion.skeleton
    names = list(skeleton.names)
    keypoints = [str(k) for k in keypoints]
    if not keypoints:
        raise InputError("give at least one keypoint")
    unknown = [k for k in keypoints if k not in names]
    if unknown:
        raise InputError(f"unknown keypoint(s) {', '.join(unknown)}; joints of this skeleton are {', '.join(names)}")
    if len(set(keypoints)) != len(keypoints):
        raise InputError(f"duplicate keypoints in {keypoints}")
    frame_index = np.arange(motion.n_frames)[slice(start, stop, step)] if step > 0 else np.array([], int)
    if step <= 0 or frame_index.size == 0:
        raise InputError(f"frames {start}:{stop}:{step} select no frame of the {motion.n_frames}-frame motion")
    channels = np.asarray(motion.channels)[frame_index]
    positions = skeleton.forward(channels)

    if isinstance(camera, str):
        camera = Camera.preset(camera, positions, skeleton, image_size=image_size, azimuth_deg=azimuth_deg)
    elif not isinstance(camera, Camera):
        raise InputError(f"camera must be 'face', 'side' or a Camera, got {type(camera).__name__}")
    elif azimuth_deg:
        raise InputError("azimuth_deg applies to a preset camera ('face'/'side'), not to a given Camera")

    kp_index = np.array([names.index(k) for k in keypoints])
    uv = camera.project(positions[:, kp_index])
    uv = uv + rng.normal(0.0, noise, size=uv.shape) if noise > 0 else uv
    dropped = rng.random(uv.shape[:2]) < dropout
    uv[dropped] = np.nan
    confidence = np.where(dropped, 0.0, 1.0)

    root_position, root_rvec = skeleton.root_pose_from_channels(channels[:, skeleton.root_channel_index])
    obs = Observations(
        fps=motion.fps / step,
        image_size=camera.image_size,
        camera=camera,
        keypoints=keypoints,
        uv=uv,
        confidence=confidence,
        init=RootInit(root_position[0], root_rvec[0]),
    )
    truth = TrackingResult(
        joint_names=np.array(names, dtype=np.str_),
        joints3d=positions,
        root=np.concatenate([root_position, root_rvec], axis=1),
        backend="truth",
        prior="none",
        pose=None if layout is None else layout.split(channels)[1],
        extras={"channels": channels, "frame_index": frame_index},
    )
    return obs, truth
