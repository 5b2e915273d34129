"""Readers against the real CMU data and against an independent reference implementation.

The reference below shares no code with sgprob: it parses the files its own (simplest) way and
runs forward kinematics frame by frame, joint by joint, with scipy's Rotation, following the
conventions of the CMU tools / AMCParser (ASF, AMC) and of the BVH format.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from sgprob.errors import InputError
from sgprob.mocap import load_motion, read_amc, read_asf, read_bvh, read_gpmat_mat

INCH = 0.0254


# ----------------------------------------------------------------------------- reference code
def ref_read_asf(path):
    lines = [l.split("#")[0].strip() for l in Path(path).read_text().splitlines()]
    asf = {"bones": {}, "children": {}, "length": 1.0, "deg": True}
    section, bone = None, None
    for l in lines:
        if not l:
            continue
        t = l.split()
        if t[0].startswith(":"):
            section = t[0]
            continue
        if section == ":units":
            if t[0] == "length":
                asf["length"] = float(t[1])
            if t[0] == "angle":
                asf["deg"] = t[1].startswith("deg")
        elif section == ":root":
            asf["root_" + t[0]] = t[1:]
        elif section == ":bonedata":
            if t[0] == "begin":
                bone = {"dof": []}
            elif t[0] == "end":
                asf["bones"][bone["name"]] = bone
            elif t[0] == "name":
                bone["name"] = t[1]
            elif t[0] == "direction":
                bone["direction"] = np.array(t[1:], float)
            elif t[0] == "length":
                bone["length"] = float(t[1])
            elif t[0] == "axis":
                bone["axis"] = (np.array(t[1:4], float), t[4])
            elif t[0] == "dof":
                bone["dof"] = t[1:]
        elif section == ":hierarchy" and t[0] not in ("begin", "end"):
            asf["children"][t[0]] = t[1:]
    return asf


def ref_read_amc(path):
    frames = []
    for l in Path(path).read_text().splitlines():
        t = l.split()
        if not t or t[0].startswith((":", "#")):
            continue
        if len(t) == 1:
            frames.append({})
        else:
            frames[-1][t[0]] = np.array(t[1:], float)
    return frames


def ref_fk_asf(asf, frame):
    """One frame -> {joint: position}: the AMCParser recipe, written out per joint."""
    scale = INCH / asf["length"]
    deg = asf["deg"]
    order = asf["root_order"]
    vals = frame["root"]
    pos = {"root": np.zeros(3)}
    rot_letters, rot_vals = "", []
    for k, v in zip(order, vals):
        if k[0].upper() == "T":
            pos["root"]["XYZ".index(k[1].upper())] += v * scale
        else:
            rot_letters += k[1].lower()
            rot_vals.append(v)
    pos["root"] += np.array(asf.get("root_position", [0, 0, 0]), float) * scale
    axis_order = asf.get("root_axis", ["XYZ"])[0].lower()
    C = R.from_euler(axis_order, np.array(asf.get("root_orientation", [0, 0, 0]), float), degrees=deg)
    world = {"root": C * R.from_euler(rot_letters, rot_vals, degrees=deg) * C.inv()}
    todo = ["root"]
    while todo:
        parent = todo.pop(0)
        for name in asf["children"].get(parent, []):
            b = asf["bones"][name]
            C = R.from_euler(b["axis"][1].lower(), b["axis"][0], degrees=deg)
            if b["dof"]:
                M = R.from_euler("".join(d[1] for d in b["dof"]), frame[name], degrees=deg)
            else:
                M = R.identity()
            world[name] = world[parent] * C * M * C.inv()
            pos[name] = pos[parent] + world[name].apply(b["length"] * scale * b["direction"])
            todo.append(name)
    return pos


def ref_read_bvh(path):
    """-> (joints: list of dict(name, parent, offset, channels)), frames (T, C), frame time."""
    with open(path, newline="") as f:
        text = f.read().replace("\r\n", "\n").replace("\r", "\n")
    head, motion = text.split("MOTION")
    tokens = head.replace("{", " { ").replace("}", " } ").split()
    joints, stack, i = [], [], 1
    while i < len(tokens):
        t = tokens[i]
        if t in ("ROOT", "JOINT"):
            joints.append({"name": tokens[i + 1], "parent": stack[-1] if stack else None, "channels": []})
            i += 2
        elif t == "End":
            joints.append({"name": joints[stack[-1]]["name"] + "_end", "parent": stack[-1], "channels": []})
            i += 2
        elif t == "{":
            stack.append(len(joints) - 1)
            i += 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            joints[stack[-1]]["offset"] = np.array(tokens[i + 1 : i + 4], float)
            i += 4
        elif t == "CHANNELS":
            n = int(tokens[i + 1])
            joints[stack[-1]]["channels"] = tokens[i + 2 : i + 2 + n]
            i += 2 + n
        else:
            raise AssertionError(t)
    lines = [l for l in motion.split("\n") if l.strip()]
    frame_time = float(lines[1].split(":")[1])
    frames = np.array([[float(x) for x in l.split()] for l in lines[2:]])
    return joints, frames, frame_time


def ref_fk_bvh(joints, frame, cm=0.01):
    """One frame -> {joint: position}; position channels replace the OFFSET component."""
    pos, world, k = {}, {}, 0
    for j in joints:
        offset = j["offset"] * cm
        rot_letters, rot_vals = "", []
        for ch in j["channels"]:
            v = frame[k]
            k += 1
            if ch.endswith("position"):
                offset["XYZ".index(ch[0])] = v * cm
            else:
                rot_letters += ch[0]
                rot_vals.append(v)
        local = R.from_euler(rot_letters, rot_vals, degrees=True) if rot_letters else R.identity()
        if j["parent"] is None:
            pos[j["name"]], world[j["name"]] = offset, local
        else:
            p = joints[j["parent"]]["name"]
            pos[j["name"]] = pos[p] + world[p].apply(offset)
            world[j["name"]] = world[p] * local
    return pos


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def asf35(cmu_dir):
    return read_asf(cmu_dir / "35" / "35.asf")


@pytest.fixture(scope="module")
def walk(cmu_dir, asf35):
    return read_amc(cmu_dir / "35" / "35_01.amc", asf35)


@pytest.fixture(scope="module")
def golf(cmu_dir):
    return read_bvh(cmu_dir / "golf" / "cmuGolf.bvh")


# ----------------------------------------------------------------------------- ASF / AMC
def test_asf_structure(asf35):
    sk = asf35
    assert sk.n_joints == 31 and sk.names[0] == "root"
    assert sk.n_channels == 62
    assert sk.length_unit == pytest.approx(INCH / 0.45)
    assert sk.channel_names[:7] == ("root.tx", "root.ty", "root.tz", "root.rx", "root.ry", "root.rz", "lfemur.rx")
    assert all(sk.parents[j] < j for j in range(1, sk.n_joints))
    assert sk.names[sk.parents[sk.index("ltibia")]] == "lfemur"
    # lfemur: length 7.41015 units along (0.34202, -0.939693, 0), limits in radians.
    np.testing.assert_allclose(sk.offsets[sk.index("lfemur")], 7.41015 * INCH / 0.45 * np.array([0.34202, -0.939693, 0]))
    np.testing.assert_allclose(sk.limits[sk.channel_index("lfemur.rx")], np.radians([-160.0, 20.0]))
    # ASF "dof rx ry rz" means Rz·Ry·Rx: stored outermost first.
    assert sk.rotation_order[sk.index("lfemur")] == "zyx"
    assert sk.rotation_order[0] == "zyx"


def test_amc_walk_basic(walk, asf35):
    assert walk.n_frames == 358 and walk.fps == 120.0
    # First root line of 35_01.amc: "root 4.40047 17.8934 -21.0986 -0.943965 -8.37963 -7.42612".
    np.testing.assert_allclose(walk.channels[0, :3], np.array([4.40047, 17.8934, -21.0986]) * INCH / 0.45)
    np.testing.assert_allclose(walk.channels[0, 3:6], np.radians([-0.943965, -8.37963, -7.42612]))
    i = asf35.channel_index("lfemur.rz")
    assert walk.channels[0, i] == pytest.approx(np.radians(-9.04925))


def test_asf_amc_matches_reference_fk(cmu_dir, walk):
    asf = ref_read_asf(cmu_dir / "35" / "35.asf")
    frames = ref_read_amc(cmu_dir / "35" / "35_01.amc")
    assert len(frames) == walk.n_frames
    P = walk.positions()
    sk = walk.skeleton
    for t in range(0, walk.n_frames, 7):
        ref = ref_fk_asf(asf, frames[t])
        assert set(ref) == set(sk.names)
        for name, p in ref.items():
            np.testing.assert_allclose(P[t, sk.index(name)], p, atol=1e-9, rtol=0)


def test_bone_lengths_constant(walk):
    P = walk.positions()
    sk = walk.skeleton
    for j in range(1, sk.n_joints):
        L = np.linalg.norm(P[:, j] - P[:, sk.parents[j]], axis=-1)
        np.testing.assert_allclose(L, np.linalg.norm(sk.offsets[j]), atol=1e-9)


def test_walk_heights_are_plausible(walk):
    """35_01 is a walk on a level floor: toes touch a common floor; the hip joints are at about
    0.9 m (the CMU root, between and above them, at about 1.0 m), the head top at about 1.65 m."""
    P = walk.positions()
    sk = walk.skeleton
    lmin = P[:, sk.index("ltoes"), 1].min()
    rmin = P[:, sk.index("rtoes"), 1].min()
    assert abs(lmin - rmin) < 0.03
    assert -0.03 < min(lmin, rmin) < 0.05
    root_h = P[:, 0, 1]
    assert 0.95 < np.median(root_h) < 1.05 and np.ptp(root_h) < 0.08
    # The hip joint centres (end points of lhipjoint/rhipjoint) are at about 0.9 m.
    for hip in ("lhipjoint", "rhipjoint"):
        assert 0.85 < np.median(P[:, sk.index(hip), 1]) < 0.95
    assert 1.55 < P[:, sk.index("head"), 1].max() < 1.75
    # Walking along z: the root travels more than 3 m but stays within a few cm sideways.
    assert np.ptp(P[:, 0, 2]) > 3.0 and np.ptp(P[:, 0, 0]) < 0.15


def test_gpmat_first_trial_equals_amc(cmu_dir, asf35, walk):
    mats = read_gpmat_mat(cmu_dir / "35" / "cmu35WalkJog.mat", asf35)
    assert len(mats) == 31
    assert [m.n_frames for m in mats[:3]] == [90, 102, 107]
    first = mats[0]
    assert first.fps == 30.0 and first.source.endswith("#35_01")
    np.testing.assert_array_equal(first.channels, walk.channels[::4])
    np.testing.assert_allclose(first.positions(), walk.positions()[::4], atol=1e-12, rtol=0)
    same = read_gpmat_mat(cmu_dir / "35" / "cmu35WalkJog.mat", asf35, trial="35_01")
    np.testing.assert_array_equal(same.channels, first.channels)
    test = read_gpmat_mat(cmu_dir / "35" / "cmu35WalkJog.mat", asf35, trial="35_29")
    assert test.n_frames == 125
    assert read_gpmat_mat(cmu_dir / "35" / "cmu35WalkJog.mat", asf35, trial=30).source.endswith("#35_34")


def test_load_motion_and_frames(cmu_dir, walk):
    m = load_motion(asf=cmu_dir / "35" / "35.asf", amc=cmu_dir / "35" / "35_01.amc")
    np.testing.assert_array_equal(m.channels, walk.channels)
    sub = m.frames(10, 50, 4)
    assert sub.n_frames == 10 and sub.fps == 30.0
    np.testing.assert_array_equal(sub.channels, walk.channels[10:50:4])
    big = m.with_skeleton(m.skeleton.scaled(1.1))
    np.testing.assert_array_equal(big.channels, m.channels)
    assert big.skeleton.offsets[2, 1] == pytest.approx(1.1 * m.skeleton.offsets[2, 1])
    with pytest.raises(InputError):
        m.with_skeleton(read_bvh(cmu_dir / "golf" / "cmuGolf.bvh").skeleton)
    with pytest.raises(InputError):
        m.frames(400, 500)
    with pytest.raises(InputError):
        m.frames(step=0)


# ----------------------------------------------------------------------------- BVH
def test_golf_bvh(cmu_dir, golf):
    raw = (cmu_dir / "golf" / "cmuGolf.bvh").read_bytes()
    assert b"\r\n" in raw  # the file really is CRLF
    sk = golf.skeleton
    assert golf.n_frames == 401 and golf.fps == 120.0
    ends = [n for n in sk.names if n.endswith("_end")]
    assert sk.n_joints - len(ends) == 59 and "Head_end" in ends
    assert sk.n_channels == 180
    assert sk.rotation_order[sk.index("LeftLeg")] == "zxy"
    P = golf.positions()
    hips = P[:, sk.index("Hips"), 1]
    assert 0.8 < hips.min() and hips.max() < 0.95
    assert 1.5 < P[:, sk.index("Head_end"), 1].min() and P[:, sk.index("Head_end"), 1].max() < 1.75
    for foot in ("LeftFoot", "RightFoot"):
        assert 0.0 < P[:, sk.index(foot), 1].min() < 0.15
    # Root position channels are the world position (the file's root OFFSET is not added).
    np.testing.assert_allclose(P[0, 0], np.array([1.50927, 87.5239, -33.0071]) * 0.01)


def test_golf_matches_reference_fk(cmu_dir, golf):
    joints, frames, frame_time = ref_read_bvh(cmu_dir / "golf" / "cmuGolf.bvh")
    assert frames.shape == (401, 180) and frame_time == pytest.approx(1 / 120, rel=1e-5)
    P = golf.positions()
    sk = golf.skeleton
    for t in range(0, 401, 25):
        ref = ref_fk_bvh(joints, frames[t])
        assert set(ref) == set(sk.names)
        for name, p in ref.items():
            np.testing.assert_allclose(P[t, sk.index(name)], p, atol=1e-9, rtol=0)


def test_golf_lf_and_crlf_identical(cmu_dir, golf, tmp_path):
    text = (cmu_dir / "golf" / "cmuGolf.bvh").read_bytes().replace(b"\r\n", b"\n")
    p = tmp_path / "lf.bvh"
    p.write_bytes(text)
    lf = read_bvh(p)
    np.testing.assert_array_equal(lf.channels, golf.channels)
    assert lf.skeleton == golf.skeleton


SYNTH_BVH = """HIERARCHY
ROOT Pelvis
{
  OFFSET 5 90 -3
  CHANNELS 6 Xposition Yposition Zposition Yrotation Zrotation Xrotation
  JOINT Chest
  {
    OFFSET 0 20 1
    CHANNELS 3 Xrotation Yrotation Zrotation
    JOINT Head
    {
      OFFSET 1 25 -2
      CHANNELS 3 Yrotation Zrotation Xrotation
      End Site
      {
        OFFSET 0 12 3
      }
    }
    JOINT Arm
    {
      OFFSET 15 18 0
      CHANNELS 2 Zrotation Yrotation
      JOINT Hand
      {
        OFFSET 25 -4 3
        CHANNELS 4 Yposition Zrotation Xrotation Yrotation
        End Site
        {
          OFFSET 8 0 1
        }
      }
    }
  }
  JOINT Leg
  {
    OFFSET -9 -4 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 4
    }
  }
}
MOTION
"""


def synth_bvh_text(n_frames=6, seed=0, newline="\n"):
    rng = np.random.default_rng(seed)
    C = 6 + 3 + 3 + 2 + 4 + 3
    data = rng.uniform(-170, 170, (n_frames, C))
    data[:, :3] = rng.uniform(-50, 50, (n_frames, 3))
    data[:, 14] = rng.uniform(-30, 30, n_frames)  # Hand Yposition
    body = SYNTH_BVH + f"Frames: {n_frames}\nFrame Time: 0.0333333\n"
    body += "".join(" ".join(f"{v:.6f}" for v in row) + "\n" for row in data)
    return body.replace("\n", newline)


@pytest.mark.parametrize("newline", ["\n", "\r\n", "\r"])
def test_synthetic_bvh_nonstandard_orders_match_reference(tmp_path, newline):
    p = tmp_path / "synth.bvh"
    p.write_bytes(synth_bvh_text(newline=newline).encode())
    m = read_bvh(p)
    sk = m.skeleton
    assert m.fps == 30.0
    assert sk.names == ("Pelvis", "Chest", "Head", "Head_end", "Arm", "Hand", "Hand_end", "Leg", "Leg_end")
    assert sk.rotation_order[:3] == ("yzx", "xyz", "yzx")
    joints, frames, _ = ref_read_bvh(p)
    P = m.positions()
    for t in range(m.n_frames):
        ref = ref_fk_bvh(joints, frames[t])
        for name, pos in ref.items():
            np.testing.assert_allclose(P[t, sk.index(name)], pos, atol=1e-9, rtol=0)


SYNTH_ASF = """:version 1.10
:name synth
:units
  mass 1.0
  length 0.5
  angle deg
:root
   order RZ TX TY RX TZ RY
   axis ZYX
   position 1 2 3
   orientation 10 -20 30
:bonedata
  begin
     id 1
     name spine
     direction 0 1 0
     length 4
     axis 5 10 -15 ZXY
     dof rz ry rx
  end
  begin
     id 2
     name neck
     direction 0.1 0.99 0
     length 2
     axis 0 0 0 XYZ
  end
  begin
     id 3
     name head
     direction 0 0.8 0.6
     length 1.5
     axis 20 0 -10 YXZ
     dof ry rx
     limits (-30 30)
            (-40.5 40)
  end
  begin
     id 4
     name leg
     direction 0.2 -0.9 0.1
     length 8
     axis 0 30 0 XYZ
     dof rx rz
  end
:hierarchy
  begin
    root spine leg
    spine neck
    neck head
  end
"""


def synth_amc_text(n_frames=5, seed=1):
    rng = np.random.default_rng(seed)
    out = ":FULLY-SPECIFIED\n:DEGREES\n"
    for t in range(1, n_frames + 1):
        v = rng.uniform(-120, 120, 12)
        out += f"{t}\nroot {' '.join(f'{x:.5f}' for x in v[:6])}\n"
        out += f"leg {v[6]:.5f} {v[7]:.5f}\nhead {v[8]:.5f} {v[9]:.5f}\nspine {v[10]:.5f} {v[11]:.5f} {v[0]:.5f}\n"
    return out


def test_synthetic_asf_orders_match_reference(tmp_path):
    (tmp_path / "s.asf").write_text(SYNTH_ASF)
    (tmp_path / "s.amc").write_text(synth_amc_text())
    m = load_motion(asf=tmp_path / "s.asf", amc=tmp_path / "s.amc")
    sk = m.skeleton
    assert sk.names == ("root", "spine", "neck", "head", "leg")
    assert sk.rotation_order == ("yxz", "xyz", "", "xy", "zx")
    asf = ref_read_asf(tmp_path / "s.asf")
    frames = ref_read_amc(tmp_path / "s.amc")
    P = m.positions()
    for t, frame in enumerate(frames):
        for name, pos in ref_fk_asf(asf, frame).items():
            np.testing.assert_allclose(P[t, sk.index(name)], pos, atol=1e-9, rtol=0)


def test_amc_radians_header(tmp_path):
    (tmp_path / "s.asf").write_text(SYNTH_ASF)
    deg = synth_amc_text()
    (tmp_path / "d.amc").write_text(deg)
    rad_lines = []
    for line in deg.splitlines():
        t = line.split()
        if line == ":DEGREES":
            rad_lines.append(":RADIANS")
        elif len(t) > 1:
            vals = [float(x) for x in t[1:]]
            if t[0] == "root":  # order RZ TX TY RX TZ RY: translations at 1, 2, 4
                vals = [v if k in (1, 2, 4) else np.radians(v) for k, v in enumerate(vals)]
            else:
                vals = list(np.radians(vals))
            rad_lines.append(t[0] + " " + " ".join(repr(float(v)) for v in vals))
        else:
            rad_lines.append(line)
    (tmp_path / "r.amc").write_text("\n".join(rad_lines) + "\n")
    sk = read_asf(tmp_path / "s.asf")
    np.testing.assert_allclose(read_amc(tmp_path / "r.amc", sk).channels, read_amc(tmp_path / "d.amc", sk).channels, atol=1e-12)
