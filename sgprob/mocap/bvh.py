"""Biovision BVH reader.

Conventions: rotation channels of a joint compose in the listed order with the first listed
outermost (``Zrotation Xrotation Yrotation`` gives ``M = Rz · Rx · Ry``); ``R_j = R_parent · M_j``
and the joint origin ``p_j = p_parent + R_parent · offset_j``. Position channels give the joint's
position in its parent frame *instead of* the matching OFFSET component (so the root's position
channels are its world position, as BVH exporters and importers such as Blender's treat them).
Every joint names its ORIGIN; an ``End Site`` under joint ``J`` becomes a joint named ``J_end``.
Any line endings (LF, CRLF, CR) are accepted.
"""

from __future__ import annotations

import re

import numpy as np

from sgprob.errors import FormatError, InputError

from ._text import number, read_lines
from .motion import Motion
from .skeleton import Skeleton

_CHANNEL_KINDS = {
    "xposition": "tx", "yposition": "ty", "zposition": "tz",
    "xrotation": "rx", "yrotation": "ry", "zrotation": "rz",
}
_TOKEN = re.compile(r"[{}]|[^\s{}]+")


def read_bvh(path, length_scale: float = 0.01) -> Motion:
    """Read a BVH file into a Motion (radians, metres).

    ``length_scale`` is metres per file unit for offsets and position channels (default 0.01:
    the CMU BVH conversions are in centimetres). FormatError (with line) on bad input.
    """
    length_scale = float(length_scale)
    if not (np.isfinite(length_scale) and length_scale > 0):
        raise InputError(f"length_scale must be positive and finite, got {length_scale}")
    lines = read_lines(path)
    motion_line = next((i for i, l in enumerate(lines) if l.strip().upper() == "MOTION"), None)
    if motion_line is None:
        raise FormatError("missing MOTION section", path=path, line=len(lines))
    tokens = [(m.group(), ln) for ln, l in enumerate(lines[:motion_line], 1) for m in _TOKEN.finditer(l)]
    names, parents, offsets, chans = _parse_hierarchy(tokens, path, motion_line + 1)

    # Position channels replace the OFFSET component on their axis.
    offsets = np.array(offsets) * length_scale
    for j, k in chans:
        if k[0] == "t":
            offsets[j, "xyz".index(k[1])] = 0.0
    try:
        skeleton = Skeleton(
            names, np.array(parents, dtype=np.int64), offsets, np.zeros(len(names), bool),
            np.tile(np.eye(3), (len(names), 1, 1)), chans, length_unit=length_scale, angle_unit=np.pi / 180,
        )
    except InputError as e:
        raise FormatError(str(e), path=path, line=motion_line) from None
    channels, fps = _parse_motion(lines, motion_line, len(chans), path)
    factors = np.array([np.pi / 180 if k[0] == "r" else length_scale for _, k in chans])
    return Motion(skeleton, channels * factors, fps, source=str(path))


def _parse_hierarchy(tokens, path, end_line):
    """Iterative recursive-descent over the HIERARCHY tokens -> names, parents, offsets, channels."""
    pos = 0

    def take(what):
        nonlocal pos
        if pos >= len(tokens):
            raise FormatError(f"hierarchy ends early: expected {what}", path=path, line=end_line)
        tok = tokens[pos]
        pos += 1
        return tok

    def expect(word):
        tok, ln = take(repr(word))
        if tok.upper() != word.upper():
            raise FormatError(f"expected {word!r}, got {tok!r}", path=path, line=ln)
        return ln

    expect("HIERARCHY")
    tok, ln = take("ROOT")
    if tok.upper() != "ROOT":
        raise FormatError(f"expected 'ROOT', got {tok!r}", path=path, line=ln)

    names, parents, offsets, chans = [], [], [], []
    seen: dict[str, int] = {}
    # Stack of open joints; each entry is the joint index (or None for an End Site).
    stack: list[int | None] = []

    def open_joint(name, ln, parent):
        if name in seen:
            raise FormatError(f"joint name {name!r} used twice (first at line {seen[name]})", path=path, line=ln)
        seen[name] = ln
        names.append(name)
        parents.append(parent)
        offsets.append(None)
        expect("{")
        tok, oln = take("OFFSET")
        if tok.upper() != "OFFSET":
            raise FormatError(f"expected 'OFFSET' after the '{{' of {name!r}, got {tok!r}", path=path, line=oln)
        offsets[-1] = [number(take("an OFFSET value")[0], path, oln, f"OFFSET of {name!r}") for _ in range(3)]
        return len(names) - 1

    def read_channels(j):
        tok, ln = take("CHANNELS")
        try:
            n = int(tok)
        except ValueError:
            raise FormatError(f"CHANNELS count must be an integer, got {tok!r}", path=path, line=ln) from None
        if not 0 <= n <= 6:
            raise FormatError(f"CHANNELS count must be 0..6, got {n}", path=path, line=ln)
        kinds = []
        for _ in range(n):
            t, tln = take("a channel name")
            k = _CHANNEL_KINDS.get(t.lower())
            if k is None:
                raise FormatError(f"unknown channel {t!r} (expected {n} channel names)", path=path, line=tln)
            if k in kinds:
                raise FormatError(f"channel {t!r} repeated for joint {names[j]!r}", path=path, line=tln)
            kinds.append(k)
        chans.extend((j, k) for k in kinds)

    name_tok, nln = take("the root name")
    if name_tok in "{}":
        raise FormatError("ROOT needs a name", path=path, line=nln)
    stack.append(open_joint(name_tok, nln, -1))
    has_channels = {0: False}
    while stack:
        tok, ln = take("'}' or JOINT")
        word = tok.upper()
        top = stack[-1]
        if word == "CHANNELS":
            if top is None or has_channels[top] or any(p == top for p in parents[top + 1:]):
                raise FormatError("CHANNELS must come once, right after OFFSET", path=path, line=ln)
            has_channels[top] = True
            read_channels(top)
        elif word == "JOINT":
            if top is None:
                raise FormatError("JOINT inside an End Site", path=path, line=ln)
            name, nl = take("a joint name")
            if name in "{}":
                raise FormatError("JOINT needs a name", path=path, line=nl)
            j = open_joint(name, nl, top)
            has_channels[j] = False
            stack.append(j)
        elif word == "END":
            if top is None:
                raise FormatError("End Site inside an End Site", path=path, line=ln)
            expect("Site")
            end_name = f"{names[top]}_end"
            k = 2
            while end_name in seen:
                end_name = f"{names[top]}_end{k}"
                k += 1
            open_joint(end_name, ln, top)
            stack.append(None)
        elif word == "}":
            stack.pop()
        else:
            raise FormatError(f"unexpected {tok!r} in HIERARCHY", path=path, line=ln)
    if pos != len(tokens):
        tok, ln = tokens[pos]
        raise FormatError(f"unexpected {tok!r} after the root joint (only one ROOT is supported)", path=path, line=ln)
    return names, parents, offsets, chans


def _parse_motion(lines, motion_line, n_channels, path):
    """Frames / Frame Time / data lines after MOTION -> channels (T, C) in file units, fps."""
    body = [(ln, l.strip()) for ln, l in enumerate(lines[motion_line + 1:], motion_line + 2) if l.strip()]
    if len(body) < 2:
        raise FormatError("MOTION needs 'Frames:' and 'Frame Time:' lines", path=path, line=len(lines))
    (fln, fl), (tln, tl) = body[0], body[1]
    m = re.fullmatch(r"frames:\s*(\S+)", fl, flags=re.IGNORECASE)
    if not m:
        raise FormatError(f"expected 'Frames: N', got {fl[:40]!r}", path=path, line=fln)
    try:
        n_frames = int(m.group(1))
    except ValueError:
        raise FormatError(f"frame count must be an integer, got {m.group(1)!r}", path=path, line=fln) from None
    if n_frames < 1:
        raise FormatError(f"frame count must be positive, got {n_frames}", path=path, line=fln)
    m = re.fullmatch(r"frame\s+time:\s*(\S+)", tl, flags=re.IGNORECASE)
    if not m:
        raise FormatError(f"expected 'Frame Time: seconds', got {tl[:40]!r}", path=path, line=tln)
    dt = number(m.group(1), path, tln, "Frame Time")
    if not dt > 0 or not np.isfinite(1.0 / dt):
        raise FormatError(f"Frame Time must be positive, got {dt}", path=path, line=tln)
    data = body[2:]
    if len(data) != n_frames:
        where = data[-1][0] if data else tln
        raise FormatError(f"'Frames: {n_frames}' but {len(data)} frame lines follow", path=path, line=where)
    out = np.empty((n_frames, n_channels))
    for t, (ln, l) in enumerate(data):
        toks = l.split()
        if len(toks) != n_channels:
            raise FormatError(f"frame {t}: expected {n_channels} values, got {len(toks)}", path=path, line=ln)
        try:
            row = np.array(toks, dtype=float)
        except ValueError:
            bad = next(x for x in toks if not _is_float(x))
            raise FormatError(f"frame {t}: expected a number, got {bad!r}", path=path, line=ln) from None
        if not np.all(np.isfinite(row)):
            raise FormatError(f"frame {t}: non-finite value", path=path, line=ln)
        out[t] = row
    fps = 1.0 / dt
    # Frame Time is written rounded (0.00833333 for 120 fps); snap to the integer rate it encodes.
    if abs(fps - round(fps)) < 1e-4 * fps:
        fps = float(round(fps))
    return out, fps


def _is_float(x: str) -> bool:
    try:
        float(x)
        return True
    except ValueError:
        return False
