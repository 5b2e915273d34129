"""Acclaim ASF skeleton and AMC motion readers (the CMU mocap dialect).

Conventions (as in the CMU tools and the widely used AMCParser):

- ``:units length L``: one file length unit is ``1/L`` inch, i.e. ``(1/L) · 0.0254`` metres.
  ``angle deg|rad`` sets the unit of ``axis``, ``orientation``, ``limits`` and (by default) of
  the AMC values; an AMC ``:DEGREES`` / ``:RADIANS`` header overrides the latter.
- ``axis a1 a2 a3 XYZ``: ``C = R_Z(a3) · R_Y(a2) · R_X(a1)`` - the first listed axis is applied
  first (value ``k`` belongs to letter ``k``). AMC ``dof rx ry rz`` likewise gives
  ``M = Rz · Ry · Rx``. Bone world rotation ``R_b = R_parent · C_b M_b C_bᵀ``; bone end point
  ``= parent end + R_b · (length · direction)`` (direction in the world rest frame).
- Root: ``:root order`` lists the AMC root values; rotation ``C_root M_root C_rootᵀ`` with
  ``C_root`` from ``orientation`` in the ``axis`` order; position ``= :root position + translation
  channels``.

Joint names: ``root`` and every bone (naming the bone's END point). Joints are ordered
topologically, keeping the ``:bonedata`` order whenever it is already topological, and channels
follow the joint order with each bone's ``dof`` order (so a CMU skeleton's channel matrix has the
column layout of the GPmat ``cmu35WalkJog`` data).
"""

from __future__ import annotations

import difflib
import heapq
import math
import re

import numpy as np

from sgprob.errors import FormatError, InputError

from ._text import number, numbers, read_lines
from .motion import Motion
from .rotations import euler_matrix
from .skeleton import Skeleton

METRES_PER_INCH = 0.0254
_DOF_KINDS = {"rx", "ry", "rz"}
_ROOT_KINDS = {"tx", "ty", "tz", "rx", "ry", "rz"}
_LIMIT_RE = re.compile(r"\(\s*([^\s()]+)\s+([^\s()]+)\s*\)")
_ANGLE_UNITS = {"deg": math.pi / 180, "degree": math.pi / 180, "degrees": math.pi / 180,
                "rad": 1.0, "radian": 1.0, "radians": 1.0}


def _axis_matrix(values, order: str, angle_unit: float) -> np.ndarray:
    """``axis a1 a2 a3 ORDER`` -> rotation matrix with the first listed axis applied first."""
    return euler_matrix(order[::-1].lower(), [v * angle_unit for v in values[::-1]])


def _parse_order(token: str, path, line: int) -> str:
    order = token.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise FormatError(f"axis order must be a permutation of XYZ, got {token!r}", path=path, line=line)
    return order


class _Bone:
    def __init__(self, line: int):
        self.line = line
        self.name = None
        self.direction = None
        self.length = None
        self.axis = None  # (values, order)
        self.dof = []
        self.limits = []  # (line, text)


def read_asf(path) -> Skeleton:
    """Read an Acclaim ASF skeleton (metres, radians). FormatError (with line) on bad input."""
    lines = read_lines(path)
    units = {"length": 1.0, "angle": math.pi / 180}
    root = {}
    bones: list[_Bone] = []
    hierarchy: list[tuple[int, list[str]]] = []
    section = None
    seen_sections: set[str] = set()
    bone = None
    in_hier = False
    hier_done = False
    last_key = None

    for ln, raw in enumerate(lines, 1):
        s = raw.split("#", 1)[0].strip()
        if not s:
            continue
        toks = s.split()
        if toks[0].startswith(":"):
            if bone is not None:
                raise FormatError(f"bone started at line {bone.line} has no 'end'", path=path, line=ln)
            if in_hier:
                raise FormatError(":hierarchy has no 'end'", path=path, line=ln)
            section = toks[0].lower()
            if section in seen_sections and section in (":units", ":root", ":bonedata", ":hierarchy"):
                raise FormatError(f"section {toks[0]} appears twice", path=path, line=ln)
            seen_sections.add(section)
            if section not in (":version", ":name", ":units", ":documentation", ":root", ":bonedata", ":hierarchy"):
                raise FormatError(f"unknown section {toks[0]!r}", path=path, line=ln)
            last_key = None
            continue
        if section is None:
            raise FormatError(f"text before the first ':' section: {s[:40]!r}", path=path, line=ln)
        if section in (":version", ":name", ":documentation"):
            continue
        key = toks[0].lower()
        if section == ":units":
            if len(toks) != 2:
                raise FormatError(f"units line must be 'name value', got {s!r}", path=path, line=ln)
            if key == "length":
                v = number(toks[1], path, ln, "units length")
                if v <= 0:
                    raise FormatError(f"units length must be positive, got {v}", path=path, line=ln)
                units["length"] = v
            elif key == "angle":
                if toks[1].lower() not in _ANGLE_UNITS:
                    raise FormatError(f"units angle must be deg or rad, got {toks[1]!r}", path=path, line=ln)
                units["angle"] = _ANGLE_UNITS[toks[1].lower()]
            elif key == "mass":
                number(toks[1], path, ln, "units mass")
            else:
                raise FormatError(f"unknown unit {toks[0]!r}", path=path, line=ln)
        elif section == ":root":
            if key in root:
                raise FormatError(f"root {key} given twice", path=path, line=ln)
            if key == "order":
                order = [t.lower() for t in toks[1:]]
                bad = [t for t in order if t not in _ROOT_KINDS]
                if bad or len(set(order)) != len(order):
                    raise FormatError(f"root order must list distinct TX TY TZ RX RY RZ, got {' '.join(toks[1:])!r}", path=path, line=ln)
                root["order"] = (order, ln)
            elif key == "axis":
                if len(toks) != 2:
                    raise FormatError("root axis must be one order such as XYZ", path=path, line=ln)
                root["axis"] = _parse_order(toks[1], path, ln)
            elif key in ("position", "orientation"):
                root[key] = numbers(toks[1:], path, ln, f"root {key}", 3)
            else:
                raise FormatError(f"unknown root field {toks[0]!r}", path=path, line=ln)
        elif section == ":bonedata":
            if key == "begin":
                if bone is not None:
                    raise FormatError(f"'begin' inside the bone started at line {bone.line}", path=path, line=ln)
                bone = _Bone(ln)
                last_key = None
                continue
            if bone is None:
                raise FormatError(f"{toks[0]!r} outside a begin/end bone block", path=path, line=ln)
            if key == "end":
                bones.append(_finish_bone(bone, path, ln))
                bone = None
                continue
            if toks[0].startswith("(") and last_key == "limits":
                bone.limits.append((ln, s))
                continue
            last_key = key
            if key == "id":
                pass
            elif key == "name":
                if len(toks) != 2:
                    raise FormatError("bone name must be one word", path=path, line=ln)
                bone.name = toks[1]
            elif key == "direction":
                bone.direction = numbers(toks[1:], path, ln, "bone direction", 3)
            elif key == "length":
                (bone.length,) = numbers(toks[1:], path, ln, "bone length", 1)
                if bone.length < 0:
                    raise FormatError(f"bone length must be >= 0, got {bone.length}", path=path, line=ln)
            elif key == "axis":
                if len(toks) != 5:
                    raise FormatError("bone axis must be 'axis a1 a2 a3 ORDER'", path=path, line=ln)
                bone.axis = (numbers(toks[1:4], path, ln, "bone axis"), _parse_order(toks[4], path, ln))
            elif key == "dof":
                dof = [t.lower() for t in toks[1:]]
                bad = [t for t in dof if t not in _DOF_KINDS]
                if bad:
                    raise FormatError(f"unsupported dof {bad[0]!r} (only rx ry rz for bones)", path=path, line=ln)
                if not dof or len(set(dof)) != len(dof):
                    raise FormatError("dof must list distinct rx/ry/rz", path=path, line=ln)
                bone.dof = dof
            elif key == "limits":
                bone.limits.append((ln, s[len(toks[0]):]))
            elif key in ("bodymass", "cofmass"):
                pass
            else:
                raise FormatError(f"unknown bone field {toks[0]!r}", path=path, line=ln)
        elif section == ":hierarchy":
            if key == "begin":
                if in_hier or hier_done:
                    raise FormatError("second 'begin' in :hierarchy", path=path, line=ln)
                in_hier = True
            elif key == "end":
                if not in_hier:
                    raise FormatError("'end' without 'begin' in :hierarchy", path=path, line=ln)
                in_hier, hier_done = False, True
            elif not in_hier:
                raise FormatError("hierarchy entry outside begin/end", path=path, line=ln)
            else:
                hierarchy.append((ln, toks))

    end_line = len(lines)
    if bone is not None:
        raise FormatError(f"file ends inside the bone started at line {bone.line}", path=path, line=end_line)
    if in_hier:
        raise FormatError("file ends inside :hierarchy (missing 'end')", path=path, line=end_line)
    for sec in (":root", ":bonedata", ":hierarchy"):
        if sec not in seen_sections:
            raise FormatError(f"missing {sec} section", path=path, line=end_line)
    if "order" not in root:
        raise FormatError("missing root 'order'", path=path, line=end_line)
    return _build_skeleton(path, units, root, bones, hierarchy, end_line)


def _finish_bone(bone: _Bone, path, ln: int) -> _Bone:
    for field in ("name", "direction", "length", "axis"):
        if getattr(bone, field) is None:
            raise FormatError(f"bone started at line {bone.line} has no {field}", path=path, line=ln)
    pairs = []
    for lline, text in bone.limits:
        found = _LIMIT_RE.findall(text)
        if not found or _LIMIT_RE.sub("", text).strip():
            raise FormatError(f"bad limits {text.strip()!r}; expected '(lo hi)' pairs", path=path, line=lline)
        for lo, hi in found:
            lo_v = number(lo, path, lline, "limit", allow_inf=True)
            hi_v = number(hi, path, lline, "limit", allow_inf=True)
            if lo_v > hi_v:
                raise FormatError(f"limit lower {lo_v} > upper {hi_v}", path=path, line=lline)
            pairs.append((lo_v, hi_v))
    if bone.limits and len(pairs) != len(bone.dof):
        raise FormatError(
            f"bone {bone.name!r} has {len(bone.dof)} dofs but {len(pairs)} limits", path=path, line=bone.limits[0][0]
        )
    bone.limits = pairs
    return bone


def _build_skeleton(path, units, root, bones, hierarchy, end_line) -> Skeleton:
    scale = (1.0 / units["length"]) * METRES_PER_INCH
    ang = units["angle"]
    index = {}
    for k, b in enumerate(bones):
        if b.name == "root":
            raise FormatError("a bone may not be called 'root'", path=path, line=b.line)
        if b.name in index:
            raise FormatError(f"bone {b.name!r} defined twice", path=path, line=b.line)
        index[b.name] = k

    parent_of: dict[str, tuple[str, int]] = {}
    children: dict[str, list[str]] = {"root": []}
    for ln, toks in hierarchy:
        par = toks[0]
        if par != "root" and par not in index:
            raise FormatError(f"hierarchy names undefined bone {par!r}{_hint(par, index)}", path=path, line=ln)
        if len(toks) < 2:
            raise FormatError(f"hierarchy line for {par!r} lists no children", path=path, line=ln)
        for ch in toks[1:]:
            if ch == "root":
                raise FormatError("'root' cannot be a child", path=path, line=ln)
            if ch not in index:
                raise FormatError(f"hierarchy names undefined bone {ch!r}{_hint(ch, index)}", path=path, line=ln)
            if ch in parent_of:
                raise FormatError(
                    f"bone {ch!r} has two parents ({parent_of[ch][0]!r} and {par!r})", path=path, line=ln
                )
            parent_of[ch] = (par, ln)
            children.setdefault(par, []).append(ch)
    for b in bones:
        if b.name not in parent_of:
            raise FormatError(f"bone {b.name!r} is not attached in :hierarchy", path=path, line=b.line)

    # Topological order preferring :bonedata order (a heap keyed by bonedata index).
    order = []
    heap = [index[c] for c in children["root"]]
    heapq.heapify(heap)
    while heap:
        k = heapq.heappop(heap)
        order.append(k)
        for c in children.get(bones[k].name, []):
            heapq.heappush(heap, index[c])
    if len(order) != len(bones):
        placed = {bones[k].name for k in order}
        stuck = next(b for b in bones if b.name not in placed)
        raise FormatError(
            f"hierarchy has a cycle: bone {stuck.name!r} is not reachable from root",
            path=path, line=parent_of[stuck.name][1],
        )

    names = ["root"] + [bones[k].name for k in order]
    jidx = {n: i for i, n in enumerate(names)}
    parents = [-1] + [jidx[parent_of[bones[k].name][0]] for k in order]
    root_axis = root.get("axis", "XYZ")
    offsets = [np.asarray(root.get("position", [0.0, 0.0, 0.0])) * scale]
    pre = [_axis_matrix(root.get("orientation", [0.0, 0.0, 0.0]), root_axis, ang)]
    root_order, _ = root["order"]
    channels = [(0, k) for k in root_order]
    rot_order = ["".join(k[1] for k in root_order if k[0] == "r")[::-1]]
    limits = [(-np.inf, np.inf)] * len(root_order)
    for j, k in enumerate(order, start=1):
        b = bones[k]
        offsets.append(b.length * scale * np.asarray(b.direction))
        pre.append(_axis_matrix(*b.axis, ang))
        channels += [(j, d) for d in b.dof]
        rot_order.append("".join(d[1] for d in b.dof)[::-1])
        limits += [(lo * ang, hi * ang) for lo, hi in b.limits] or [(-np.inf, np.inf)] * len(b.dof)
    try:
        return Skeleton(
            names, np.array(parents), np.array(offsets), np.ones(len(names), bool), np.array(pre),
            channels, rot_order, np.array(limits).reshape(-1, 2), length_unit=scale, angle_unit=ang,
        )
    except InputError as e:
        raise FormatError(str(e), path=path, line=end_line) from None


def _hint(name: str, known) -> str:
    close = difflib.get_close_matches(name, list(known), n=3, cutoff=0.6)
    return f" (did you mean {', '.join(close)}?)" if close else ""


def read_amc(path, skeleton: Skeleton, fps: float = 120.0) -> Motion:
    """Read an AMC motion for ``skeleton`` (from :func:`read_asf`) -> Motion in radians/metres.

    Every frame starts with its number (consecutive) and must give each bone that has channels
    exactly once (in any order), ``name v1 v2 ...`` in the bone's dof order. Root translations are
    converted with ``skeleton.length_unit``; angles use ``skeleton.angle_unit`` unless the header
    says ``:DEGREES`` or ``:RADIANS``. CMU trials are 120 fps.
    """
    if not isinstance(skeleton, Skeleton):
        raise InputError(f"skeleton must be a Skeleton, got {type(skeleton).__name__}")
    lines = read_lines(path)
    C = skeleton.n_channels
    cols: dict[str, list[int]] = {n: [] for n in skeleton.names}
    for ci, c in enumerate(skeleton.channels):
        cols[skeleton.names[c.joint]].append(ci)
    needed = {n for n, v in cols.items() if v}
    angle_unit = skeleton.angle_unit
    rows: list[np.ndarray] = []
    row_lines: list[np.ndarray] = []  # source line of every value, for messages
    current = cur_lines = None
    seen: set[str] = set()
    frame_no = frame_line = None

    def close_frame(ln):
        missing = needed - seen
        if missing:
            raise FormatError(
                f"frame {frame_no} (from line {frame_line}) is missing bones: {', '.join(sorted(missing))}",
                path=path, line=ln,
            )
        rows.append(current)
        row_lines.append(cur_lines)

    for ln, raw in enumerate(lines, 1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        toks = s.split()
        if s.startswith(":"):
            if current is not None:
                raise FormatError(f"header keyword {toks[0]!r} after frame data", path=path, line=ln)
            kw = toks[0].upper()
            if kw in (":DEGREES", ":DEG"):
                angle_unit = math.pi / 180
            elif kw in (":RADIANS", ":RAD"):
                angle_unit = 1.0
            elif kw != ":FULLY-SPECIFIED":
                raise FormatError(f"unknown AMC keyword {toks[0]!r}", path=path, line=ln)
            continue
        if len(toks) == 1 and toks[0].isascii() and toks[0].isdigit():  # "¹".isdigit() is True
            n = int(toks[0])
            if current is not None:
                close_frame(ln)
                if n != frame_no + 1:
                    raise FormatError(f"frame number {n} follows frame {frame_no}", path=path, line=ln)
            frame_no, frame_line = n, ln
            current = np.zeros(C)
            cur_lines = np.zeros(C, dtype=np.int64)
            seen = set()
            continue
        if current is None:
            raise FormatError(f"bone data before the first frame number: {s[:40]!r}", path=path, line=ln)
        name = toks[0]
        if name not in cols:
            raise FormatError(f"unknown bone {name!r}{_hint(name, cols)}", path=path, line=ln)
        if name in seen:
            raise FormatError(f"bone {name!r} given twice in frame {frame_no}", path=path, line=ln)
        seen.add(name)
        idx = cols[name]
        if len(toks) - 1 != len(idx):
            raise FormatError(f"bone {name!r}: expected {len(idx)} values, got {len(toks) - 1}", path=path, line=ln)
        try:
            current[idx] = [float(t) for t in toks[1:]]
        except ValueError:
            numbers(toks[1:], path, ln, f"bone {name!r}")  # raises, naming the bad token
        cur_lines[idx] = ln
    if current is None:
        raise FormatError("no frames", path=path, line=len(lines))
    close_frame(len(lines))
    values = np.array(rows).reshape(len(rows), C)
    factors = np.array([angle_unit if c.is_rotation else skeleton.length_unit for c in skeleton.channels])
    with np.errstate(over="ignore"):
        channels = values * factors
    bad = np.argwhere(~np.isfinite(channels))
    if bad.size:
        t, c = bad[0]
        what = "expected a finite number" if not np.isfinite(values[t, c]) else "value overflows after unit conversion"
        raise FormatError(
            f"bone {skeleton.names[skeleton.channels[c].joint]!r}: {what}", path=path, line=int(row_lines[t][c])
        )
    return Motion(skeleton, channels, fps, source=str(path))
