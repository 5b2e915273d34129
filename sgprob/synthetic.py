"""A procedural golf swing, the embedded default motion of ``sgprob demo``.

When no CMU data is available the demo still needs a motion to learn a prior from and to track.
This module makes one: a 19-joint BVH skeleton named like the CMU golf BVH (``Hips``, ``LeftLeg``,
``RightHand``, ``Head_end``, ...) performing a right-handed swing with the same timing as
``cmuGolf.bvh`` (120 fps, address until frame 80, top of the backswing near 220, impact near 283,
finish near 400). The shipped file ``data/synthetic_golf.bvh`` is written by::

    python -m sgprob.synthetic data/synthetic_golf.bvh

and a test checks that the shipped file is exactly what this code writes.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

FPS = 120.0
N_FRAMES = 401

# (name, parent, offset in cm). Rest pose: T-pose, y up, the golfer faces +z, so their left is +x.
_JOINTS = [
    ("Hips", None, (0.0, 95.0, 0.0)),
    ("RightUpLeg", "Hips", (-9.0, -2.0, 0.0)),
    ("RightLeg", "RightUpLeg", (0.0, -43.0, 0.0)),
    ("RightFoot", "RightLeg", (0.0, -42.0, 0.0)),
    ("LeftUpLeg", "Hips", (9.0, -2.0, 0.0)),
    ("LeftLeg", "LeftUpLeg", (0.0, -43.0, 0.0)),
    ("LeftFoot", "LeftLeg", (0.0, -42.0, 0.0)),
    ("Spine", "Hips", (0.0, 10.0, 0.0)),
    ("Spine1", "Spine", (0.0, 16.0, 0.0)),
    ("Neck", "Spine1", (0.0, 22.0, 0.0)),
    ("Head", "Neck", (0.0, 9.0, 0.0)),
    ("RightShoulder", "Spine1", (-3.0, 18.0, 0.0)),
    ("RightArm", "RightShoulder", (-15.0, 0.0, 0.0)),
    ("RightForeArm", "RightArm", (-28.0, 0.0, 0.0)),
    ("RightHand", "RightForeArm", (-25.0, 0.0, 0.0)),
    ("LeftShoulder", "Spine1", (3.0, 18.0, 0.0)),
    ("LeftArm", "LeftShoulder", (15.0, 0.0, 0.0)),
    ("LeftForeArm", "LeftArm", (28.0, 0.0, 0.0)),
    ("LeftHand", "LeftForeArm", (25.0, 0.0, 0.0)),
]
_END_SITES = {
    "RightFoot": (0.0, -6.0, 14.0),
    "LeftFoot": (0.0, -6.0, 14.0),
    "Head": (0.0, 18.0, 0.0),
    "RightHand": (-9.0, 0.0, 0.0),
    "LeftHand": (9.0, 0.0, 0.0),
}
_ORDER = "ZXY"  # as in cmuGolf.bvh: Zrotation Xrotation Yrotation


def _smooth(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _phase(frames: np.ndarray, keys: list[tuple[float, float]]) -> np.ndarray:
    """Piecewise smoothstep through (frame, value) keys: zero velocity at every key."""
    out = np.full(frames.shape, keys[0][1])
    for (f0, v0), (f1, v1) in itertools.pairwise(keys):
        inside = (frames >= f0) & (frames <= f1)
        out[inside] = v0 + (v1 - v0) * _smooth((frames[inside] - f0) / (f1 - f0))
    out[frames > keys[-1][0]] = keys[-1][1]
    return out


def _arm_angles(rest: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """ZXY Euler angles (degrees, (T,3)) of the shortest rotation taking ``rest`` onto ``direction`` (T,3)."""
    rest = rest / np.linalg.norm(rest)
    direction = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    axis = np.cross(rest, direction)
    sin = np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.arctan2(sin[:, 0], direction @ rest)
    rotvec = axis / np.maximum(sin, 1e-12) * angle[:, None]
    return Rotation.from_rotvec(rotvec).as_euler(_ORDER, degrees=True)


def swing_channels(n_frames: int = N_FRAMES) -> np.ndarray:
    """Channel matrix (T, 6 + 3·18) of the swing: root position in cm, then ZXY angles in degrees."""
    t = np.arange(n_frames, dtype=float)
    # Shoulder turn (degrees about the vertical, negative towards the golfer's right) and arm elevation through the swing.
    turn = _phase(t, [(0, 0), (80, 0), (220, -95), (283, 0), (400, 105)])
    lift = _phase(t, [(0, 0), (80, 0), (220, 80), (283, 5), (400, 90)])
    waggle = 3.0 * np.sin(2 * np.pi * t / 40.0) * (t < 70)
    knee = 28.0 + _phase(t, [(0, 0), (220, 3), (283, -3), (400, -6)])

    angles = {name: np.zeros((n_frames, 3)) for name, _, _ in _JOINTS}  # columns Z, X, Y

    def set_angle(name: str, axis: str, values) -> None:
        angles[name][:, "ZXY".index(axis)] = values

    set_angle("Spine", "X", 28.0)
    set_angle("Spine", "Y", 0.6 * turn)
    set_angle("Spine1", "Y", 0.4 * turn)
    set_angle("Neck", "Y", -0.85 * turn)
    set_angle("Neck", "X", -10.0)
    set_angle("Head", "X", 15.0)
    for side in ("Left", "Right"):
        # The pelvis does not turn (the spine does), so the flexed legs keep the feet planted.
        set_angle(f"{side}UpLeg", "X", -0.7 * knee)
        set_angle(f"{side}Leg", "X", knee)
        set_angle(f"{side}Foot", "X", -0.3 * knee)

    # Both arms point from the shoulders towards the grip, in front of the chest; the swing raises the
    # grip in the plane of the arms and turns it about the chest's vertical axis.
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        address = np.array([-0.22 * sign, -0.84, 0.5])
        elevation = Rotation.from_euler("x", -np.radians(lift + waggle)[:, None])
        around = Rotation.from_euler("y", np.radians(0.4 * turn)[:, None])
        direction = (around * elevation).apply(address)
        angles[f"{side}Arm"][:] = _arm_angles(np.array([sign, 0.0, 0.0]), direction)
        set_angle(f"{side}ForeArm", "Y", -8.0 * sign)

    hip_height = _JOINTS[0][2][1] - 0.08 * (knee - 28.0) - 6.0
    root = np.column_stack([np.zeros(n_frames), hip_height, np.zeros(n_frames)])
    return np.hstack([root] + [angles[name] for name, _, _ in _JOINTS])


def bvh_text(channels: np.ndarray, fps: float = FPS) -> str:
    """The BVH document (LF line endings) of the synthetic skeleton with the given channel matrix."""
    children: dict[str | None, list[int]] = {}
    for index, (_, parent, _) in enumerate(_JOINTS):
        children.setdefault(parent, []).append(index)
    lines = ["HIERARCHY"]

    def emit(index: int, depth: int) -> None:
        name, parent, offset = _JOINTS[index]
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if parent is None else 'JOINT'} {name}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {offset[0]:.4f} {offset[1]:.4f} {offset[2]:.4f}")
        rotations = "Zrotation Xrotation Yrotation"
        if parent is None:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {rotations}")
        else:
            lines.append(f"{pad}  CHANNELS 3 {rotations}")
        for child in children.get(name, []):
            emit(child, depth + 1)
        if name in _END_SITES:
            end = _END_SITES[name]
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET {end[0]:.4f} {end[1]:.4f} {end[2]:.4f}")
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {len(channels)}", f"Frame Time: {1.0 / fps:.8f}"]
    lines += [" ".join(f"{value:.5f}" for value in row) for row in channels]
    return "\n".join(lines) + "\n"


def write_swing(path: str | Path) -> Path:
    """Write the synthetic golf swing as BVH to ``path`` and return the path."""
    path = Path(path)
    path.write_text(bvh_text(swing_channels()))
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Write the synthetic golf swing (BVH).")
    parser.add_argument("out", type=Path)
    print(write_swing(parser.parse_args(argv).out))


if __name__ == "__main__":
    main()
