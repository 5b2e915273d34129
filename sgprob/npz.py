"""Reading NPZ archives (model and result files) without pickles, with errors that name the file."""

from __future__ import annotations

import zipfile
import zlib
from os import PathLike

import numpy as np

from .errors import FormatError

__all__ = ["read_npz"]

# A zip archive (an empty one starts with the end-of-directory record), or numpy's own .npy magic.
_SIGNATURES = (b"PK\x03\x04", b"PK\x05\x06", b"\x93NUMPY")


def read_npz(path: str | PathLike) -> dict[str, np.ndarray]:
    """Every member of the NPZ archive at ``path``, loaded with ``allow_pickle=False``.

    Raises FileNotFoundError for a missing file (callers say what file it should have been) and FormatError
    naming the file for anything that is not a readable archive of numpy arrays.
    """
    with open(path, "rb") as stream:
        signature = stream.read(6)
    # Anything else np.load would try to read as a pickle, and refuse with advice to load it unsafely.
    if not signature.startswith(_SIGNATURES):
        raise FormatError("not an NPZ archive (no zip signature at the start of the file)", path=path)
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise FormatError("not an NPZ archive (a single .npy array)", path=path)
        with archive:
            data = {key: archive[key] for key in archive.files}
    except FormatError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, UnicodeDecodeError,
            NotImplementedError, OverflowError, MemoryError, RuntimeError) as exc:
        # np.load reports damage as any of these, depending on which byte was hit (zipfile raises
        # RuntimeError when a damaged flag claims encryption).
        raise FormatError(f"not a readable NPZ archive ({type(exc).__name__}: {exc})", path=path) from None
    for key, value in data.items():
        # NpzFile hands back raw bytes for members that are not .npy arrays.
        if not isinstance(value, np.ndarray):
            raise FormatError("is not a numpy array member", path=path, field=key)
    return data
