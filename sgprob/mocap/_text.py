"""Small helpers shared by the text-format readers: reading lines and parsing numbers with
errors that name the file and line."""

from __future__ import annotations

import math
from pathlib import Path

from sgprob.errors import DataNotFoundError, FormatError


def read_lines(path) -> list[str]:
    """Lines of a text file (LF, CRLF or CR endings). Undecodable bytes become U+FFFD so that a
    corrupted file is reported as a format problem, not a UnicodeDecodeError."""
    p = Path(path)
    if not p.exists():
        raise DataNotFoundError(f"{p}: no such file")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise FormatError(f"cannot read file: {e.strerror or e}", path=p) from None
    if b"\x00" in data:
        raise FormatError("binary data (NUL bytes) in a text file", path=p)
    if not data.strip():
        raise FormatError("the file is empty", path=p)
    return data.decode("utf-8", errors="replace").splitlines()


def number(token: str, path, line: int, what: str, allow_inf: bool = False) -> float:
    """Parse a float token; FormatError naming ``what`` if it is not a (finite) number."""
    try:
        v = float(token)
    except ValueError:
        raise FormatError(f"{what}: expected a number, got {token!r}", path=path, line=line) from None
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise FormatError(f"{what}: expected a finite number, got {token!r}", path=path, line=line)
    return v


def numbers(tokens, path, line: int, what: str, count: int | None = None) -> list[float]:
    """Parse several finite floats, checking their count when ``count`` is given."""
    if count is not None and len(tokens) != count:
        raise FormatError(f"{what}: expected {count} values, got {len(tokens)}", path=path, line=line)
    return [number(t, path, line, what) for t in tokens]
