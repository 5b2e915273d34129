"""Import 2D keypoints from common detectors into :class:`~sgprob.observations.Observations`.

Two formats are read:

- COCO-17 keypoint *results* JSON (what COCO-style detectors such as Detectron2, MMPose or
  OpenPifPaf write): a list of ``{"image_id", "category_id", "keypoints": [x, y, v] * 17, "score"}``.
  A COCO annotation file (an object with an ``"annotations"`` list) is accepted too.
- OpenPose BODY_25 per-frame JSON files: a directory of ``*_keypoints.json``, each
  ``{"people": [{"pose_keypoints_2d": [x, y, c] * 25, ...}, ...]}``.

Neither format records the camera or the frame rate, so the caller supplies both. Each detector
keypoint is renamed to a joint of the model's skeleton by a mapping; the defaults for the CMU ASF
skeleton (a bone names its END point) and the CMU BVH skeletons (a joint names its ORIGIN) are the
tables ``COCO_TO_ASF``, ``COCO_TO_BVH``, ``BODY25_TO_ASF`` and ``BODY25_TO_BVH`` (also in
``docs/importers.md``). Keypoints without a sensible joint (eyes, ears, heels, small toes) are left out.

Command line::

    python -m sgprob.importers coco RESULTS.json --camera CAMERA.json --fps 30 [--skeleton asf|bvh] --out OBS.json
    python -m sgprob.importers openpose DIR --camera CAMERA.json --fps 30 [--skeleton asf|bvh] --out OBS.json

where ``CAMERA.json`` holds ``{"K", "rvec", "tvec", "dist", "image_size"}`` as in the observation format.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sgprob.errors import FormatError, InputError, SgprobError

__all__ = [
    "BODY25_NAMES",
    "BODY25_TO_ASF",
    "BODY25_TO_BVH",
    "COCO17_NAMES",
    "COCO_TO_ASF",
    "COCO_TO_BVH",
    "default_mapping",
    "import_keypoints",
    "main",
    "read_coco_keypoints",
    "read_openpose_dir",
]

#: COCO-17 keypoint order of the ``keypoints`` arrays.
COCO17_NAMES: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle",
)

#: OpenPose BODY_25 keypoint order of ``pose_keypoints_2d``.
BODY25_NAMES: tuple[str, ...] = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist", "MidHip",
    "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar",
    "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel",
)

# CMU ASF: bone B names its end point. lclavicle ends at the shoulder, lhumerus at the elbow, lradius at
# the wrist, lhipjoint at the hip, lfemur at the knee, ltibia at the ankle, ltoes at the toe tip, thorax
# at the base of the neck, head at the top of the head (the nose is the nearest detected point).
COCO_TO_ASF: dict[str, str] = {
    "nose": "head",
    "left_shoulder": "lclavicle", "right_shoulder": "rclavicle",
    "left_elbow": "lhumerus", "right_elbow": "rhumerus",
    "left_wrist": "lradius", "right_wrist": "rradius",
    "left_hip": "lhipjoint", "right_hip": "rhipjoint",
    "left_knee": "lfemur", "right_knee": "rfemur",
    "left_ankle": "ltibia", "right_ankle": "rtibia",
}

# CMU BVH: joint J names its origin. LeftArm starts at the shoulder, LeftForeArm at the elbow, LeftHand at
# the wrist, LeftUpLeg at the hip, LeftLeg at the knee, LeftFoot at the ankle, Head at the base of the head.
COCO_TO_BVH: dict[str, str] = {
    "nose": "Head",
    "left_shoulder": "LeftArm", "right_shoulder": "RightArm",
    "left_elbow": "LeftForeArm", "right_elbow": "RightForeArm",
    "left_wrist": "LeftHand", "right_wrist": "RightHand",
    "left_hip": "LeftUpLeg", "right_hip": "RightUpLeg",
    "left_knee": "LeftLeg", "right_knee": "RightLeg",
    "left_ankle": "LeftFoot", "right_ankle": "RightFoot",
}

BODY25_TO_ASF: dict[str, str] = {
    "Nose": "head", "Neck": "thorax", "MidHip": "root",
    "LShoulder": "lclavicle", "RShoulder": "rclavicle",
    "LElbow": "lhumerus", "RElbow": "rhumerus",
    "LWrist": "lradius", "RWrist": "rradius",
    "LHip": "lhipjoint", "RHip": "rhipjoint",
    "LKnee": "lfemur", "RKnee": "rfemur",
    "LAnkle": "ltibia", "RAnkle": "rtibia",
    "LBigToe": "ltoes", "RBigToe": "rtoes",
}

# BVH rigs differ below the ankle (LeftToeBase vs a LeftFoot end site), so toes are not mapped.
BODY25_TO_BVH: dict[str, str] = {
    "Nose": "Head", "Neck": "Neck", "MidHip": "Hips",
    "LShoulder": "LeftArm", "RShoulder": "RightArm",
    "LElbow": "LeftForeArm", "RElbow": "RightForeArm",
    "LWrist": "LeftHand", "RWrist": "RightHand",
    "LHip": "LeftUpLeg", "RHip": "RightUpLeg",
    "LKnee": "LeftLeg", "RKnee": "RightLeg",
    "LAnkle": "LeftFoot", "RAnkle": "RightFoot",
}

_DEFAULTS = {
    ("coco", "asf"): COCO_TO_ASF, ("coco", "bvh"): COCO_TO_BVH,
    ("body25", "asf"): BODY25_TO_ASF, ("body25", "bvh"): BODY25_TO_BVH,
}


def default_mapping(source: str, skeleton: str) -> dict[str, str]:
    """The default keypoint-to-joint table for ``source`` 'coco'|'body25' and ``skeleton`` 'asf'|'bvh' (a copy)."""
    try:
        return dict(_DEFAULTS[(source, skeleton)])
    except KeyError:
        raise InputError(f"no default mapping for source {source!r} and skeleton {skeleton!r}; "
                         "sources are 'coco', 'body25' and skeletons 'asf', 'bvh'") from None


def _resolve_mapping(source: str, names: Sequence[str], mapping: str | Mapping[str, str],
                     skeleton: Any) -> tuple[list[int], list[str]]:
    """Detector keypoint indices and the joint names they become, in detector order."""
    table = default_mapping(source, mapping) if isinstance(mapping, str) else dict(mapping)
    unknown = [k for k in table if k not in names]
    if unknown:
        raise InputError(f"mapping names unknown {source} keypoints {unknown}; they are {', '.join(names)}")
    targets = list(table.values())
    dupes = sorted({t for t in targets if targets.count(t) > 1})
    if dupes:
        raise InputError(f"mapping sends several keypoints to the same joint(s) {dupes}")
    if not table:
        raise InputError("mapping is empty")
    if skeleton is not None:
        joint_names = {str(n) for n in skeleton.names}
        absent = [t for t in targets if t not in joint_names]
        if absent:
            raise InputError(f"mapping targets joints the skeleton lacks: {absent}")
    idx = [i for i, n in enumerate(names) if n in table]
    return idx, [table[names[i]] for i in idx]


def _load_json(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh, parse_constant=lambda c: math.nan)
    except FileNotFoundError:
        raise FormatError("no such file", path=path) from None
    except IsADirectoryError:
        raise FormatError("is a directory, expected a JSON file", path=path) from None
    except UnicodeDecodeError as exc:
        raise FormatError(f"not UTF-8 text ({exc.reason})", path=path) from None
    except json.JSONDecodeError as exc:
        raise FormatError(f"invalid JSON: {exc.msg}", path=path, line=exc.lineno) from None


def _triplets(value: Any, n: int, path: Path, field: str) -> np.ndarray:
    """A flat ``[x, y, c] * n`` list as an (n, 3) float array, or FormatError naming ``field``."""
    if not isinstance(value, list):
        raise FormatError(f"expected a list of {3 * n} numbers, got {type(value).__name__}", path=path, field=field)
    if len(value) != 3 * n:
        raise FormatError(f"expected {3 * n} numbers ({n} keypoints x [x, y, c]), got {len(value)}",
                          path=path, field=field)
    for i, item in enumerate(value):
        if isinstance(item, bool) or not isinstance(item, (int, float)):
            raise FormatError(f"entry {i} is not a number ({item!r})", path=path, field=field)
    arr = np.asarray(value, dtype=float).reshape(n, 3)
    if not np.all(np.isfinite(arr)):
        raise FormatError("contains non-finite numbers", path=path, field=field)
    return arr


def _make_observations(uv: np.ndarray, conf: np.ndarray, keypoints: list[str], camera: Any, fps: float,
                       image_size: Sequence[int] | None, init: Any):
    from sgprob.camera import Camera
    from sgprob.observations import Observations

    if isinstance(camera, Mapping):
        camera = Camera.from_dict(camera, image_size=image_size)
    if not isinstance(camera, Camera):
        raise InputError(f"camera must be a Camera or a camera dict, got {type(camera).__name__}")
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise InputError(f"fps must be a number, got {fps!r}") from None
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be positive, got {fps}")
    size = tuple(camera.image_size) if image_size is None else tuple(int(s) for s in image_size)
    return Observations(fps=fps, image_size=size, camera=camera, keypoints=keypoints, uv=uv,
                        confidence=conf, init=init)


def read_coco_keypoints(path: str | os.PathLike, camera: Any, fps: float, *, mapping: str | Mapping[str, str] = "asf",
                        skeleton: Any = None, category_id: int = 1, use_score: bool = False,
                        image_ids: Sequence[int] | None = None, image_size: Sequence[int] | None = None,
                        init: Any = None):
    """Read a COCO-17 keypoint results JSON into Observations (one person per image).

    Args:
        path: the results file (a list of detections) or a COCO annotation file (``{"annotations": [...]}``).
        camera: :class:`~sgprob.camera.Camera` (or its dict) of the images; fps: frames per second.
        mapping: 'asf' (``COCO_TO_ASF``), 'bvh' (``COCO_TO_BVH``) or a dict ``{coco name: joint name}``.
        skeleton: optional Skeleton; every mapped joint must exist in it.
        category_id: detections of other categories are ignored (1 = person).
        use_score: confidence of a visible keypoint is the detection ``score`` (clipped to [0, 1])
            instead of 1.0.
        image_ids: the frames, in order (default: every image id with a detection, ascending). Images
            listed here without a detection become frames with every keypoint missing.
        image_size: (w, h) pixels, default the camera's; init: optional RootInit.

    Per image the detection with the highest ``score`` is kept (annotation files without scores: the one
    with most labelled keypoints). Keypoints with ``v == 0`` are missing (NaN, confidence 0).
    """
    path = Path(path)
    doc = _load_json(path)
    if isinstance(doc, Mapping):
        if "annotations" not in doc:
            raise FormatError("expected a list of detections or an object with 'annotations'", path=path)
        doc, prefix = doc["annotations"], "annotations"
    else:
        prefix = ""
    if not isinstance(doc, list):
        raise FormatError(f"expected a list of detections, got {type(doc).__name__}", path=path, field=prefix or None)
    idx, joints = _resolve_mapping("coco", COCO17_NAMES, mapping, skeleton)
    best: dict[int, tuple[float, np.ndarray, float]] = {}
    for i, det in enumerate(doc):
        where = f"{prefix}[{i}]"
        if not isinstance(det, Mapping):
            raise FormatError(f"expected an object, got {type(det).__name__}", path=path, field=where)
        for key in ("image_id", "keypoints"):
            if key not in det:
                raise FormatError("missing", path=path, field=f"{where}.{key}")
        image_id = det["image_id"]
        if isinstance(image_id, bool) or not isinstance(image_id, int):
            raise FormatError(f"expected an integer, got {image_id!r}", path=path, field=f"{where}.image_id")
        cat = det.get("category_id", category_id)
        if isinstance(cat, bool) or not isinstance(cat, int):
            raise FormatError(f"expected an integer, got {cat!r}", path=path, field=f"{where}.category_id")
        if cat != category_id:
            continue
        kp = _triplets(det["keypoints"], 17, path, f"{where}.keypoints")
        score = det.get("score")
        if score is None:
            if prefix != "annotations":
                raise FormatError("missing (a results file needs a score per detection)", path=path,
                                  field=f"{where}.score")
            rank = float(np.count_nonzero(kp[:, 2] > 0))
            score = 1.0
        else:
            if isinstance(score, bool) or not isinstance(score, (int, float)) or not math.isfinite(score):
                raise FormatError(f"expected a finite number, got {score!r}", path=path, field=f"{where}.score")
            rank = float(score)
        if image_id not in best or rank > best[image_id][0]:
            best[image_id] = (rank, kp, float(score))
    if image_ids is None:
        if not best:
            raise FormatError(f"no detections of category {category_id}", path=path)
        frame_ids = sorted(best)
    else:
        frame_ids = [int(i) for i in image_ids]
        if not frame_ids:
            raise InputError("image_ids is empty")
        extra = sorted(set(best) - set(frame_ids))
        if extra:
            raise InputError(f"detections for image ids not in image_ids: {extra[:10]}")
    T, K = len(frame_ids), len(idx)
    uv = np.full((T, K, 2), np.nan)
    conf = np.zeros((T, K))
    for t, image_id in enumerate(frame_ids):
        if image_id not in best:
            continue
        _, kp, score = best[image_id]
        sel = kp[idx]
        seen = sel[:, 2] > 0
        uv[t, seen] = sel[seen, :2]
        conf[t, seen] = min(max(score, 0.0), 1.0) if use_score else 1.0
    return _make_observations(uv, conf, joints, camera, fps, image_size, init)


def _natural_key(p: Path) -> list:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]


def read_openpose_dir(path: str | os.PathLike, camera: Any, fps: float, *, mapping: str | Mapping[str, str] = "asf",
                      skeleton: Any = None, image_size: Sequence[int] | None = None, init: Any = None):
    """Read a directory of OpenPose BODY_25 ``*_keypoints.json`` files (one per frame) into Observations.

    Files are ordered by name with numbers compared numerically (``frame_2`` before ``frame_10``). In each
    file the person with the largest summed keypoint confidence is kept; a file with no people is a frame
    with every keypoint missing. Keypoints with ``c == 0`` are missing; otherwise the confidence is ``c``
    clipped to [0, 1]. ``mapping`` is 'asf' (``BODY25_TO_ASF``), 'bvh' (``BODY25_TO_BVH``) or a dict
    ``{BODY_25 name: joint name}``; other arguments as in :func:`read_coco_keypoints`.
    """
    path = Path(path)
    if not path.is_dir():
        raise FormatError("expected a directory of OpenPose *_keypoints.json files", path=path)
    files = sorted(path.glob("*_keypoints.json"), key=_natural_key)
    if not files:
        raise FormatError("contains no *_keypoints.json files", path=path)
    idx, joints = _resolve_mapping("body25", BODY25_NAMES, mapping, skeleton)
    T, K = len(files), len(idx)
    uv = np.full((T, K, 2), np.nan)
    conf = np.zeros((T, K))
    for t, f in enumerate(files):
        doc = _load_json(f)
        if not isinstance(doc, Mapping) or "people" not in doc:
            raise FormatError("expected an object with a 'people' list", path=f, field="people")
        people = doc["people"]
        if not isinstance(people, list):
            raise FormatError(f"expected a list, got {type(people).__name__}", path=f, field="people")
        best = None
        for i, person in enumerate(people):
            where = f"people[{i}].pose_keypoints_2d"
            if not isinstance(person, Mapping) or "pose_keypoints_2d" not in person:
                raise FormatError("missing", path=f, field=where)
            kp = _triplets(person["pose_keypoints_2d"], 25, f, where)
            if best is None or kp[:, 2].sum() > best[:, 2].sum():
                best = kp
        if best is None:
            continue
        sel = best[idx]
        seen = sel[:, 2] > 0
        uv[t, seen] = sel[seen, :2]
        conf[t, seen] = np.clip(sel[seen, 2], 0.0, 1.0)
    return _make_observations(uv, conf, joints, camera, fps, image_size, init)


def import_keypoints(path: str | os.PathLike, kind: str, camera: Any, fps: float, *,
                     skeleton: str | Mapping[str, str] = "asf", image_size: Sequence[int] | None = None,
                     **options: Any):
    """Read ``kind`` 'coco' (:func:`read_coco_keypoints`) or 'openpose' (:func:`read_openpose_dir`).

    ``skeleton`` selects the joint naming: 'asf', 'bvh' or an explicit ``{detector name: joint name}``
    mapping; further ``options`` go to the reader.
    """
    readers = {"coco": read_coco_keypoints, "openpose": read_openpose_dir}
    if kind not in readers:
        raise InputError(f"unknown keypoint format {kind!r}; expected 'coco' or 'openpose'")
    return readers[kind](path, camera, fps, mapping=skeleton, image_size=image_size, **options)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sgprob.importers {coco,openpose} INPUT --camera CAMERA.json --fps FPS --out OBS.json``."""
    parser = argparse.ArgumentParser(prog="python -m sgprob.importers",
                                     description="Convert COCO-17 or OpenPose BODY_25 keypoints to observations.")
    parser.add_argument("source", choices=("coco", "openpose"))
    parser.add_argument("input", help="COCO results JSON file, or OpenPose output directory")
    parser.add_argument("--camera", required=True, help="camera JSON: K, rvec, tvec, dist, image_size")
    parser.add_argument("--fps", required=True, type=float)
    parser.add_argument("--skeleton", choices=("asf", "bvh"), default="asf", help="default joint mapping")
    parser.add_argument("--use-score", action="store_true", help="COCO: confidence = detection score")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    try:
        from sgprob.camera import Camera
        from sgprob.observations import write_observations

        cam = Camera.from_dict(_load_json(Path(args.camera)), path=args.camera)
        options = {"use_score": True} if args.use_score and args.source == "coco" else {}
        obs = import_keypoints(args.input, args.source, cam, args.fps, skeleton=args.skeleton, **options)
        write_observations(obs, args.out)
    except SgprobError as exc:
        print(f"sgprob: error: {exc}", file=sys.stderr)
        return 2
    seen = np.isfinite(obs.uv[..., 0])
    print(f"wrote {args.out}: {obs.uv.shape[0]} frames, {obs.uv.shape[1]} keypoints, {seen.mean():.0%} observed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
