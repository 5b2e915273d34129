"""Fuzz tests: damaged observation documents and result files only ever raise FormatError."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sgprob.camera import Camera
from sgprob.errors import FormatError
from sgprob.observations import Observations, read_observations
from sgprob.results import TrackingResult, load_result

SETTINGS = settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
WORKDIR = Path(tempfile.mkdtemp(prefix="sgprob-fuzz-"))


class FakeSkeleton:
    names = ("root", "lfemur", "rfemur", "head", "lwrist")


def base_document(n_frames: int, n_keypoints: int) -> dict:
    cam = Camera.look_at([0.3, 1.0, 4.0], [0, 0.9, 0], focal=700.0, image_size=(640, 480))
    camera = cam.to_dict()
    camera.pop("image_size")
    camera["dist"] = [0.01, -0.002, 0.0, 0.0, 0.0]
    rng = np.random.default_rng(n_frames * 10 + n_keypoints)
    frames = []
    for _ in range(n_frames):
        frame = []
        for _ in range(n_keypoints):
            if rng.random() < 0.2:
                frame.append([None, None, 0])
            else:
                frame.append([float(rng.uniform(0, 640)), float(rng.uniform(0, 480)), float(rng.uniform(0, 1))])
        frames.append(frame)
    return {
        "format": "sgprob-observations/1",
        "fps": 30.0,
        "image_size": [640, 480],
        "camera": camera,
        "keypoints": list(FakeSkeleton.names[1: 1 + n_keypoints]),
        "frames": frames,
        "init": {"root_position": [0.0, 0.9, 0.0], "root_rvec": [0.0, 0.1, 0.0]},
    }


def all_paths(node, prefix=()):
    """Every path (tuple of keys/indices) to a node of a JSON document, the root included."""
    yield prefix
    if isinstance(node, dict):
        for key, value in node.items():
            yield from all_paths(value, prefix + (key,))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from all_paths(value, prefix + (i,))


def get(doc, path):
    for key in path:
        doc = doc[key]
    return doc


json_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 0.5, 1.5, 640, 1e308, -0.0, 10**400]),
    st.text(max_size=8),
    st.sampled_from(["sgprob-observations/1", "lfemur", "head", "NaN", "1.0", ""]),
)
json_values = st.recursive(
    json_scalars,
    lambda children: st.one_of(st.lists(children, max_size=4), st.dictionaries(st.text(max_size=5), children, max_size=3)),
    max_leaves=10,
)


@st.composite
def mutated_documents(draw):
    doc = base_document(draw(st.integers(1, 4)), draw(st.integers(1, 4)))
    for _ in range(draw(st.integers(1, 3))):
        paths = list(all_paths(doc))
        path = draw(st.sampled_from(paths))
        kind = draw(st.sampled_from(["drop", "replace", "ragged_short", "ragged_long", "wrap", "nonfinite"]))
        if not path:
            if kind == "replace":
                doc = draw(json_values)
            continue
        parent = get(doc, path[:-1])
        key = path[-1]
        if kind == "drop":
            del parent[key]
        elif kind == "replace":
            parent[key] = draw(json_values)
        elif kind == "nonfinite":
            parent[key] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        elif kind == "wrap":
            parent[key] = [parent[key]]
        else:
            node = parent[key]
            if isinstance(node, list):
                if kind == "ragged_short" and node:
                    node.pop(draw(st.integers(0, len(node) - 1)))
                else:
                    node.append(draw(json_values))
        if not isinstance(doc, (dict, list)):
            break
    text = json.dumps(doc, allow_nan=True)
    tail = draw(st.sampled_from(["none", "truncate", "garble", "none"]))
    if tail == "truncate":
        text = text[: draw(st.integers(0, len(text)))]
    elif tail == "garble":
        pos = draw(st.integers(0, len(text)))
        text = text[:pos] + draw(st.text(max_size=4)) + text[pos:]
    return text


@SETTINGS
@given(text=mutated_documents(), use_skeleton=st.booleans())
def test_read_observations_only_raises_format_error(text, use_skeleton):
    path = WORKDIR / "doc.json"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        obs = read_observations(path, skeleton=FakeSkeleton() if use_skeleton else None)
    except FormatError as exc:
        assert str(path) in str(exc)
        return
    assert isinstance(obs, Observations)
    T, K = obs.confidence.shape
    assert obs.uv.shape == (T, K, 2) and K == len(obs.keypoints) and T >= 1
    assert np.all((obs.confidence >= 0) & (obs.confidence <= 1))
    assert np.array_equal(np.isnan(obs.uv).any(-1), obs.confidence == 0)
    assert np.all(np.isfinite(obs.camera.K)) and obs.fps > 0


def _result_bytes() -> bytes:
    rng = np.random.default_rng(0)
    joints = rng.normal(size=(3, 2, 3))
    res = TrackingResult(
        joint_names=np.array(["root", "head"]), joints3d=joints, root=rng.normal(size=(3, 6)), backend="mcmc",
        prior="sgplvm", joints3d_q05=joints - 0.1, joints3d_q95=joints + 0.1, latent=rng.normal(size=(3, 2)),
        runtime_s=rng.random(3), extras={"ess": rng.random(3)},
    )
    return res.save(WORKDIR / "good.npz").read_bytes()


GOOD_RESULT = _result_bytes()


@SETTINGS
@given(
    edits=st.lists(
        st.tuples(st.sampled_from(["flip", "set", "delete", "insert"]), st.integers(0, len(GOOD_RESULT) - 1),
                  st.integers(0, 255)),
        min_size=1, max_size=6,
    ),
    cut=st.one_of(st.none(), st.integers(0, len(GOOD_RESULT))),
)
def test_load_result_only_raises_format_error(edits, cut):
    data = bytearray(GOOD_RESULT)
    for kind, pos, value in edits:
        pos = min(pos, len(data) - 1) if data else 0
        if kind == "flip" and data:
            data[pos] ^= 1 << (value % 8)
        elif kind == "set" and data:
            data[pos] = value
        elif kind == "delete" and data:
            del data[pos]
        else:
            data.insert(pos, value)
    if cut is not None:
        data = data[:cut]
    path = WORKDIR / "fuzz.npz"
    path.write_bytes(bytes(data))
    try:
        res = load_result(path)
    except FormatError:
        return
    assert res.joints3d.ndim == 3 and res.root.shape == (res.joints3d.shape[0], 6)
