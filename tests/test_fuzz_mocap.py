"""Property-based robustness of the mocap readers: mutated valid files either parse into a usable
Motion/Skeleton or raise FormatError - never any other exception."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from test_mocap_readers import SYNTH_ASF, synth_amc_text, synth_bvh_text

from sgprob.errors import FormatError
from sgprob.mocap import read_amc, read_asf, read_bvh

AMC = synth_amc_text(n_frames=3)
BVH = synth_bvh_text(n_frames=3)
SPECIAL = ["", "0", "-1", "2", "3", "1e308", "-1e308", "1e-300", "1e-320", "nan", "inf", "x", "{", "}", "(", ")", "(1 2)",
           "begin", "end", "root", "ROOT", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "MOTION",
           "Frames:", "Frame", "Time:", ":hierarchy", ":bonedata", ":root", ":DEGREES", "dof", "limits",
           "axis", "rx", "Xrotation", "Xposition", "\t", "\r", "é", "\ufffd"]

FUZZ = settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def mutated(draw, text: str) -> bytes:
    """Apply 1-4 random edits (line delete/duplicate/swap/insert, token replacement, truncation,
    random bytes) to a valid file."""
    vocab = sorted(set(text.split()))
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["delete", "duplicate", "swap", "token", "insert", "truncate", "bytes"]))
        if not lines:
            lines = [""]
        i = draw(st.integers(0, len(lines) - 1))
        if op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "token":
            toks = lines[i].split() or [""]
            k = draw(st.integers(0, len(toks) - 1))
            toks[k] = draw(st.sampled_from(SPECIAL + vocab) | st.text(max_size=6))
            lines[i] = "  " + " ".join(toks)
        elif op == "insert":
            lines.insert(i, draw(st.sampled_from(lines) | st.text(max_size=30)))
        elif op == "truncate":
            joined = "\n".join(lines)
            cut = draw(st.integers(0, len(joined)))
            lines = joined[:cut].split("\n")
    data = ("\n".join(lines) + "\n").encode("utf-8", errors="surrogatepass")
    if draw(st.booleans()):
        pos = draw(st.integers(0, len(data)))
        data = data[:pos] + draw(st.binary(min_size=1, max_size=8)) + data[pos:]
    return data


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz_mocap")


@pytest.fixture(scope="module")
def synth_skeleton(fuzz_dir):
    (fuzz_dir / "ok.asf").write_text(SYNTH_ASF)
    return read_asf(fuzz_dir / "ok.asf")


def _use(motion_or_skeleton):
    """A successful parse must give something forward kinematics accepts."""
    with np.errstate(all="ignore"):
        if hasattr(motion_or_skeleton, "channels") and hasattr(motion_or_skeleton, "positions"):
            assert np.all(np.isfinite(motion_or_skeleton.channels))
            motion_or_skeleton.positions()
            motion_or_skeleton.skeleton.jacobian(motion_or_skeleton.channels[0])
        else:
            motion_or_skeleton.forward(np.zeros(motion_or_skeleton.n_channels))


@FUZZ
@given(data=mutated(SYNTH_ASF))
def test_fuzz_asf(fuzz_dir, data):
    path = fuzz_dir / "m.asf"
    path.write_bytes(data)
    try:
        sk = read_asf(path)
    except FormatError as e:
        assert e.path == str(path)
        event("FormatError")
        return
    event("parsed")
    _use(sk)


@FUZZ
@given(data=mutated(AMC))
def test_fuzz_amc(fuzz_dir, synth_skeleton, data):
    path = fuzz_dir / "m.amc"
    path.write_bytes(data)
    try:
        m = read_amc(path, synth_skeleton)
    except FormatError as e:
        assert e.path == str(path)
        event("FormatError")
        return
    event("parsed")
    _use(m)


@FUZZ
@given(data=mutated(BVH))
def test_fuzz_bvh(fuzz_dir, data):
    path = fuzz_dir / "m.bvh"
    path.write_bytes(data)
    try:
        m = read_bvh(path)
    except FormatError as e:
        assert e.path == str(path)
        event("FormatError")
        return
    event("parsed")
    _use(m)
