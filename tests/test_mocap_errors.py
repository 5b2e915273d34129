"""Malformed ASF / AMC / BVH / GPmat input: a FormatError naming the file and the line."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io
from test_mocap_readers import SYNTH_ASF, synth_amc_text, synth_bvh_text

from sgprob.errors import DataNotFoundError, FormatError, InputError
from sgprob.mocap import read_amc, read_asf, read_bvh, read_gpmat_mat

AMC = synth_amc_text(n_frames=3)
BVH = synth_bvh_text(n_frames=3)


def replace(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def set_line(text: str, line: int, new: str | None) -> str:
    lines = text.splitlines()
    if new is None:
        del lines[line - 1]
    else:
        lines[line - 1] = new
    return "\n".join(lines) + "\n"


def check(reader, tmp_path, text, line, match, name="f"):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(FormatError, match=match) as info:
        reader(path)
    err = info.value
    assert err.path == str(path)
    assert err.line == line
    assert str(err).startswith(f"{path}:{line}: ")
    return err


ASF_CASES = {
    "missing hierarchy": (SYNTH_ASF.split(":hierarchy")[0], 45, "missing :hierarchy"),
    "undefined parent": (replace(SYNTH_ASF, "    neck head\n", "    nek head\n"), 50, "undefined bone 'nek'.*neck"),
    "undefined child": (replace(SYNTH_ASF, "    spine neck\n", "    spine necks\n"), 49, "undefined bone 'necks'"),
    "cycle": (replace(SYNTH_ASF, "    spine neck\n", "    head neck\n"), 49, "cycle"),
    "two parents": (replace(SYNTH_ASF, "    spine neck\n", "    spine neck\n    leg neck\n"), 50, "two parents"),
    "unattached bone": (replace(SYNTH_ASF, "    neck head\n", ""), 28, "'head' is not attached"),
    "non-numeric direction": (replace(SYNTH_ASF, "direction 0 1 0", "direction 0 one 0"), 16, "expected a number, got 'one'"),
    "short direction": (replace(SYNTH_ASF, "direction 0 1 0", "direction 0 1"), 16, "expected 3 values, got 2"),
    "nan length": (replace(SYNTH_ASF, "length 4\n", "length nan\n"), 17, "finite"),
    "negative length": (replace(SYNTH_ASF, "length 4\n", "length -4\n"), 17, ">= 0"),
    "bad dof": (replace(SYNTH_ASF, "dof rx rz", "dof rx rw"), 44, "unsupported dof 'rw'"),
    "limits count": (replace(SYNTH_ASF, "            (-40.5 40)\n", ""), 35, "2 dofs but 1 limits"),
    "bad limits": (replace(SYNTH_ASF, "(-40.5 40)", "(-40.5 x)"), 36, "expected a number"),
    "bad axis order": (replace(SYNTH_ASF, "axis 0 30 0 XYZ", "axis 0 30 0 XYY"), 43, "permutation of XYZ"),
    "missing axis": (replace(SYNTH_ASF, "     axis 0 0 0 XYZ\n", ""), 26, "has no axis"),
    "duplicate bone": (replace(SYNTH_ASF, "name leg", "name neck"), 38, "defined twice"),
    "truncated in bone": (SYNTH_ASF[: SYNTH_ASF.index("     dof rx rz")], 43, "file ends inside the bone started at line 38"),
    "truncated hierarchy": (SYNTH_ASF[: SYNTH_ASF.index("  end\n", SYNTH_ASF.index(":hierarchy"))], 50, "missing 'end'"),
    "bad root order": (replace(SYNTH_ASF, "order RZ TX TY RX TZ RY", "order RZ TX TY RX TZ RQ"), 8, "root order"),
    "unknown section": (replace(SYNTH_ASF, ":bonedata", ":bonedatas"), 12, "unknown section"),
    "bad units": (replace(SYNTH_ASF, "length 0.5", "length 0"), 5, "positive"),
    "text before section": ("hello\n" + SYNTH_ASF, 1, "before the first"),
}


@pytest.mark.parametrize("case", sorted(ASF_CASES))
def test_bad_asf(case, tmp_path):
    text, line, match = ASF_CASES[case]
    check(read_asf, tmp_path, text, line, match, "bad.asf")


def test_valid_samples_parse(tmp_path):
    (tmp_path / "s.asf").write_text(SYNTH_ASF)
    sk = read_asf(tmp_path / "s.asf")
    (tmp_path / "s.amc").write_text(AMC)
    assert read_amc(tmp_path / "s.amc", sk).n_frames == 3
    (tmp_path / "s.bvh").write_text(BVH)
    assert read_bvh(tmp_path / "s.bvh").n_frames == 3


@pytest.fixture
def synth_skeleton(tmp_path):
    (tmp_path / "s.asf").write_text(SYNTH_ASF)
    return read_asf(tmp_path / "s.asf")


AMC_LINES = AMC.splitlines()
AMC_CASES = {
    "unknown bone": (set_line(AMC, 5, "lge 1 2"), 5, "unknown bone 'lge'.*leg"),
    "too few values": (set_line(AMC, 5, "leg 1"), 5, "bone 'leg'.*expected 2 values, got 1"),
    "too many values": (set_line(AMC, 4, AMC_LINES[3] + " 7"), 4, "expected 6 values, got 7"),
    "non-numeric": (set_line(AMC, 6, "head 1 abc"), 6, "expected a number, got 'abc'"),
    "infinite": (set_line(AMC, 6, "head 1 inf"), 6, "finite"),
    "missing bone": (set_line(AMC, 6, None), 7, "frame 1 .*missing bones: head"),
    "duplicate bone": (set_line(AMC, 6, "leg 1 2"), 6, "given twice"),
    "skipped frame": (set_line(AMC, 8, "3"), 8, "frame number 3 follows frame 1"),
    "data before frame": (set_line(AMC, 3, "root 1 2 3 4 5 6"), 3, "before the first frame"),
    # str.isdigit() accepts superscript digits, which int() rejects (found by hypothesis).
    "superscript frame number": (set_line(AMC, 3, "\u00b9"), 3, "before the first frame"),
    "no frames": (":FULLY-SPECIFIED\n:DEGREES\n", 2, "no frames"),
    "truncated frame": ("\n".join(AMC_LINES[:10]) + "\n", 10, "frame 2 .*missing bones: head, spine"),
    "keyword after data": (set_line(AMC, 8, ":RADIANS"), 8, "after frame data"),
    "unknown keyword": (set_line(AMC, 1, ":FOO"), 1, "unknown AMC keyword"),
}


@pytest.mark.parametrize("case", sorted(AMC_CASES))
def test_bad_amc(case, tmp_path, synth_skeleton):
    text, line, match = AMC_CASES[case]
    check(lambda p: read_amc(p, synth_skeleton), tmp_path, text, line, match, "bad.amc")


BVH_CASES = {
    "missing MOTION": (BVH.split("MOTION")[0], 43, "missing MOTION"),
    "frame too short": (set_line(BVH, 48, " ".join(BVH.splitlines()[47].split()[:-1])), 48, "frame 1: expected 21 values, got 20"),
    "frame non-numeric": (set_line(BVH, 47, BVH.splitlines()[46].replace(" ", " x", 1)), 47, "frame 0: expected a number, got 'x"),
    "fewer frames": (set_line(BVH, 49, None), 48, "'Frames: 3' but 2 frame lines"),
    "more frames": (BVH + BVH.splitlines()[-1] + "\n", 50, "'Frames: 3' but 4 frame lines"),
    "bad frame count": (set_line(BVH, 45, "Frames: three"), 45, "frame count must be an integer"),
    "zero frame time": (set_line(BVH, 46, "Frame Time: 0"), 46, "Frame Time must be positive"),
    "denormal frame time": (set_line(BVH, 46, "Frame Time: 1e-320"), 46, "Frame Time must be positive"),
    "channel count": (set_line(BVH, 22, "      CHANNELS 3 Zrotation Yrotation"), 23, "unknown channel 'JOINT'"),
    "unknown channel": (set_line(BVH, 9, "    CHANNELS 3 Xrotation Yrotation Wrotation"), 9, "unknown channel 'Wrotation'"),
    "repeated channel": (set_line(BVH, 9, "    CHANNELS 3 Xrotation Yrotation Xrotation"), 9, "repeated"),
    "missing offset": (set_line(BVH, 8, None), 8, "expected 'OFFSET'"),
    "bad offset": (set_line(BVH, 8, "    OFFSET 0 2o 1"), 8, "OFFSET of 'Chest'"),
    "unbalanced braces": (set_line(BVH, 43, None), 43, "hierarchy ends early"),
    "duplicate joint": (set_line(BVH, 34, "  JOINT Arm"), 34, "used twice"),
    "two roots": (BVH.replace("MOTION", "ROOT B\n{\n OFFSET 0 0 0\n}\nMOTION"), 44, "only one ROOT"),
    "no hierarchy keyword": (set_line(BVH, 1, "HIERARCHIE"), 1, "expected 'HIERARCHY'"),
    "bad channel count": (set_line(BVH, 9, "    CHANNELS 9 Xrotation Yrotation Zrotation"), 9, "0..6"),
    "channels twice": (set_line(BVH, 10, "    CHANNELS 1 Xposition"), 10, "CHANNELS must come once"),
}


@pytest.mark.parametrize("case", sorted(BVH_CASES))
def test_bad_bvh(case, tmp_path):
    text, line, match = BVH_CASES[case]
    check(read_bvh, tmp_path, text, line, match, "bad.bvh")


def test_amc_overflow_after_units(tmp_path):
    (tmp_path / "t.asf").write_text(replace(SYNTH_ASF, "length 0.5", "length 1e-300"))
    sk = read_asf(tmp_path / "t.asf")
    path = tmp_path / "t.amc"
    path.write_text(set_line(AMC, 4, "root 0 1e10 0 0 0 0"))  # TX (order RZ TX TY RX TZ RY)
    with pytest.raises(FormatError, match="overflow"):
        read_amc(path, sk)


def test_missing_files(tmp_path, synth_skeleton):
    with pytest.raises(DataNotFoundError):
        read_asf(tmp_path / "nope.asf")
    with pytest.raises(DataNotFoundError):
        read_amc(tmp_path / "nope.amc", synth_skeleton)
    with pytest.raises(DataNotFoundError):
        read_bvh(tmp_path / "nope.bvh")
    with pytest.raises(DataNotFoundError):
        read_gpmat_mat(tmp_path / "nope.mat", synth_skeleton)


def test_binary_garbage(tmp_path):
    p = tmp_path / "g.bvh"
    p.write_bytes(b"\x00\x01\x02HIERARCHY")
    with pytest.raises(FormatError, match="binary"):
        read_bvh(p)
    p.write_bytes(b"\xff\xfe :units\n")
    with pytest.raises(FormatError):
        read_asf(p)


def test_amc_needs_a_skeleton(tmp_path):
    (tmp_path / "s.amc").write_text(AMC)
    with pytest.raises(InputError):
        read_amc(tmp_path / "s.amc", "not a skeleton")


def test_bad_gpmat(tmp_path, synth_skeleton):
    C = synth_skeleton.n_channels
    p = tmp_path / "g.mat"
    p.write_bytes(b"not a mat file")
    with pytest.raises(FormatError, match="MATLAB"):
        read_gpmat_mat(p, synth_skeleton)
    scipy.io.savemat(p, {"Y": np.zeros((4, C + 1)), "lbls": np.ones((4, 1))})
    with pytest.raises(FormatError, match="field 'Y'"):
        read_gpmat_mat(p, synth_skeleton)
    scipy.io.savemat(p, {"Y": np.zeros((4, C)), "lbls": np.array([[1, 0], [0, 1], [1, 0], [0, 1]])})
    with pytest.raises(FormatError, match="not contiguous"):
        read_gpmat_mat(p, synth_skeleton)
    scipy.io.savemat(p, {"Y": np.zeros((4, C))})
    with pytest.raises(FormatError, match="lbls"):
        read_gpmat_mat(p, synth_skeleton)
    scipy.io.savemat(p, {"Y": np.ones((4, C)), "lbls": np.array([[1, 0], [1, 0], [0, 1], [0, 1]])})
    motions = read_gpmat_mat(p, synth_skeleton)
    assert [m.n_frames for m in motions] == [2, 2] and motions[1].source.endswith("#train_1")
    with pytest.raises(InputError, match="out of range"):
        read_gpmat_mat(p, synth_skeleton, trial=2)
    with pytest.raises(InputError, match="unknown trial"):
        read_gpmat_mat(p, synth_skeleton, trial="35_01")
