"""Locating the CMU motion-capture files: local folder, user cache, or a checksummed download.

``find_trial("35_01")`` returns the path of ``35/35_01.amc``; ``"35"`` is the skeleton ``35/35.asf``;
``"golf"`` is the BVH swing ``golf/cmuGolf.bvh`` and ``"35walkjog"`` the GPmat file
``35/cmu35WalkJog.mat``. The places searched, in order:

1. ``$SGPROB_DATA_DIR`` (or ``data_dir=``): ``DIR/35/35_01.amc`` and ``DIR/35_01.amc``;
2. the user cache ``$SGPROB_CACHE_DIR`` (default ``pooch.os_cache('sgprob')``): ``CACHE/35/35_01.amc``;
3. a download from ``http://mocap.cs.cmu.edu/subjects/35/35_01.amc`` (base URL from ``base_url=`` or
   ``$SGPROB_CMU_URL``) into the cache with pooch, verified against the SHA-256 in the packaged
   manifest ``data/cmu_manifest.json``. A file without a known checksum is refused unless
   ``allow_unverified=True``; its hash is then recorded in ``CACHE/unverified-sha256.json``. Downloads are
   off with ``download=False`` or ``SGPROB_OFFLINE=1``.

The manifest is made with ``python -m sgprob.data --manifest DIR [--out FILE]``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import sys
import warnings
from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import Any

from .errors import DataNotFoundError, FormatError, InputError
from .resources_path import resource_path

__all__ = [
    "CMU_BASE_URL",
    "MANIFEST_FORMAT",
    "cache_dir",
    "find_trial",
    "load_manifest",
    "load_trial",
    "make_manifest",
    "sha256_file",
    "trial_relpath",
]

CMU_BASE_URL = "http://mocap.cs.cmu.edu"
MANIFEST_FORMAT = "sgprob-cmu-manifest/1"
_UNVERIFIED_FILE = "unverified-sha256.json"

# Files that are not on the CMU site under subjects/: where the copies in the data folder came from.
_ALIASES = {
    "golf": ("golf/cmuGolf.bvh", "dongran/motionAnalysisHHT on GitHub, data/golf/cmuGolf.bvh (BVH conversion of one CMU golf swing)"),
    "35walkjog": ("35/cmu35WalkJog.mat", "SheffieldML/GPmat on GitHub, datasets/data/cmu35WalkJog.mat (parsed subject 35 walks/jogs)"),
}


def trial_relpath(trial_id: str) -> tuple[str, str | None]:
    """Map a trial id to its path relative to the data folder and the path below the CMU site's
    ``subjects/`` (None for files that the CMU site does not serve).

    ``"35_01"`` -> ``("35/35_01.amc", "35/35_01.amc")``, ``"5"`` -> ``("05/05.asf", "05/05.asf")``,
    ``"golf"`` -> ``("golf/cmuGolf.bvh", None)``.
    """
    if not isinstance(trial_id, str):
        raise InputError(f"a trial id is a string such as '35_01', got {type(trial_id).__name__}")
    key = trial_id.strip().lower()
    if key in _ALIASES:
        return _ALIASES[key][0], None
    m = re.fullmatch(r"(\d{1,3})_(\d{1,3})", key)
    if m:
        subject, trial = int(m.group(1)), int(m.group(2))
        rel = f"{subject:02d}/{subject:02d}_{trial:02d}.amc"
        return rel, rel
    m = re.fullmatch(r"\d{1,3}", key)
    if m:
        subject = int(key)
        rel = f"{subject:02d}/{subject:02d}.asf"
        return rel, rel
    raise InputError(
        f"unknown trial id {trial_id!r}: use 'SS_TT' for a trial (e.g. '35_01'), 'SS' for a subject's "
        f"skeleton (e.g. '35'), or one of {', '.join(map(repr, _ALIASES))}"
    )


def sha256_file(path: str | PathLike) -> str:
    """Hex SHA-256 of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def cache_dir() -> Path:
    """The user cache folder: ``$SGPROB_CACHE_DIR`` or ``pooch.os_cache('sgprob')``."""
    value = os.environ.get("SGPROB_CACHE_DIR")
    if value:
        return Path(value)
    import pooch

    return Path(pooch.os_cache("sgprob"))


def load_manifest(source: str | PathLike | Mapping | None = None) -> dict[str, Any]:
    """The manifest as a dict (``files``: relative path -> {sha256, size, url, ...}).

    ``source``: None for the packaged manifest, a path to a JSON file, or an already-loaded dict.
    """
    if isinstance(source, Mapping):
        doc, where = dict(source), "<manifest>"
    else:
        path = resource_path("cmu_manifest.json") if source is None else Path(source)
        where = str(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise FormatError(f"cannot read the manifest ({exc})", path=where) from None
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise FormatError(f"invalid JSON: {exc.msg} (column {exc.colno})", path=where, line=exc.lineno) from None
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT:
        raise FormatError(f"expected {MANIFEST_FORMAT!r}", path=where, field="format")
    files = doc.get("files")
    if not isinstance(files, dict):
        raise FormatError("expected an object of relative path -> entry", path=where, field="files")
    for rel, entry in files.items():
        sha = entry.get("sha256") if isinstance(entry, dict) else None
        if not isinstance(sha, str) or not re.fullmatch(r"[0-9a-f]{64}", sha):
            raise FormatError("expected a 64-digit hex SHA-256", path=where, field=f"files.{rel}.sha256")
    return doc


def make_manifest(directory: str | PathLike) -> dict[str, Any]:
    """Manifest of every data file below ``directory`` (README and hidden files excluded).

    Each entry: ``sha256``, ``size`` (bytes), ``url`` (the CMU URL the file corresponds to, or None) and,
    for the files that are not on the CMU site, ``source``.
    """
    root = Path(directory)
    if not root.is_dir():
        raise InputError(f"not a directory: {root}")
    by_rel = {rel: source for rel, source in _ALIASES.values()}
    files: dict[str, Any] = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root).as_posix()
        if any(part.startswith(".") for part in path.relative_to(root).parts) or path.name.lower().startswith("readme"):
            continue
        entry: dict[str, Any] = {"sha256": sha256_file(path), "size": path.stat().st_size}
        if re.fullmatch(r"\d{2,3}/\d{2,3}(_\d{2,3})?\.(amc|asf)", rel):
            entry["url"] = f"{CMU_BASE_URL}/subjects/{rel}"
        else:
            entry["url"] = None
            if rel in by_rel:
                entry["source"] = by_rel[rel]
        files[rel] = entry
    return {
        "format": MANIFEST_FORMAT,
        "base_url": CMU_BASE_URL,
        "note": (
            "SHA-256 of the copies in the project's data folder (from public GitHub mirrors, see each "
            "entry's source and the data README); a download whose bytes differ from these is refused."
        ),
        "files": files,
    }


def _read_unverified(cache: Path) -> dict[str, str]:
    try:
        doc = json.loads((cache / _UNVERIFIED_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return {k: v for k, v in doc.items() if isinstance(k, str) and isinstance(v, str)} if isinstance(doc, dict) else {}


def _record_unverified(cache: Path, rel: str, sha: str) -> None:
    recorded = _read_unverified(cache)
    recorded[rel] = sha
    (cache / _UNVERIFIED_FILE).write_text(json.dumps(recorded, indent=1, sort_keys=True), encoding="utf-8")


def find_trial(
    trial_id: str,
    *,
    download: bool = True,
    allow_unverified: bool = False,
    base_url: str | None = None,
    data_dir: str | PathLike | None = None,
    cache: str | PathLike | None = None,
    manifest: str | PathLike | Mapping | None = None,
) -> Path:
    """Path of a CMU file, found locally, in the cache, or downloaded (see the module docstring).

    Args:
        trial_id: '35_01' (AMC trial), '35' (ASF skeleton), 'golf' or '35walkjog'.
        download: allow the download step (also disabled by ``SGPROB_OFFLINE=1``).
        allow_unverified: accept a download that has no checksum in the manifest (with a warning).
        base_url: site to download from instead of ``$SGPROB_CMU_URL`` / ``http://mocap.cs.cmu.edu``.
        data_dir: folder to search first instead of ``$SGPROB_DATA_DIR``.
        cache: cache folder instead of :func:`cache_dir`.
        manifest: checksum manifest (path or dict) instead of the packaged one.
    Raises:
        DataNotFoundError listing every place searched, and why the download failed.
        InputError for a malformed trial id.
    """
    rel, url_rel = trial_relpath(trial_id)
    name = rel.rsplit("/", 1)[-1]
    searched: list[str] = []

    local = data_dir if data_dir is not None else os.environ.get("SGPROB_DATA_DIR")
    if local:
        for candidate in (Path(local) / rel, Path(local) / name):
            searched.append(str(candidate))
            if candidate.is_file():
                return candidate
    else:
        searched.append("$SGPROB_DATA_DIR (not set)")

    files = load_manifest(manifest)["files"]
    known = files.get(rel, {}).get("sha256")
    cache_root = Path(cache) if cache is not None else cache_dir()
    cached = cache_root / rel
    searched.append(str(cached))
    if cached.is_file():
        sha = sha256_file(cached)
        expected = known or _read_unverified(cache_root).get(rel)
        if sha == expected:
            return cached
        why = "there is no recorded checksum for it" if expected is None else f"its SHA-256 {sha} is not {expected}"
        warnings.warn(f"ignoring the cached {cached}: {why}", stacklevel=2)

    def not_found(reason: str) -> DataNotFoundError:
        places = "\n  ".join(searched)
        return DataNotFoundError(
            f"CMU file {rel!r} (trial {trial_id!r}) not found; {reason}. Searched:\n  {places}\n"
            "Set SGPROB_DATA_DIR to a folder holding it (e.g. DIR/35/35_01.amc)."
        )

    if url_rel is None:
        source = next(src for r, src in _ALIASES.values() if r == rel)
        raise not_found(f"it is not on the CMU site (it comes from {source}) so it cannot be downloaded")
    if not download or os.environ.get("SGPROB_OFFLINE", "").lower() in ("1", "true", "yes"):
        raise not_found("downloading is disabled")
    if known is None and not allow_unverified:
        raise not_found(
            "the manifest has no checksum for it, so it is not downloaded (put the file in SGPROB_DATA_DIR, or "
            "accept an unverified download with sgprob.data.load_trial(..., allow_unverified=True))"
        )
    base = (base_url or os.environ.get("SGPROB_CMU_URL") or CMU_BASE_URL).rstrip("/")
    url = f"{base}/subjects/{url_rel}"
    searched.append(url)
    full = _download(url, cached, known, not_found)
    if known is None:
        sha = sha256_file(full)
        _record_unverified(cache_root, rel, sha)
        warnings.warn(f"{url} has no checksum in the manifest; accepted unverified, SHA-256 {sha}", stacklevel=2)
    return full


def load_trial(trial_id: str, **find_kwargs) -> Any:
    """Read a CMU motion located with :func:`find_trial` (keyword arguments are passed on).

    ``'SS_TT'`` -> the AMC trial with the subject's ASF skeleton; ``'golf'`` -> the BVH swing;
    ``'35walkjog:35_03'`` -> one sequence of the GPmat file (30 fps) with the 35.asf skeleton.
    Returns a :class:`sgprob.mocap.Motion`.
    """
    from .mocap import read_amc, read_asf, read_bvh, read_gpmat_mat

    key, _, sequence = str(trial_id).partition(":")
    rel, _ = trial_relpath(key)
    if rel.endswith(".asf"):
        raise InputError(f"{trial_id!r} names a skeleton, not a motion; give a trial such as '{key}_01'")
    if rel.endswith(".bvh"):
        return read_bvh(find_trial(key, **find_kwargs))
    if rel.endswith(".mat"):
        if not sequence:
            raise InputError(f"{key!r} holds many sequences; pick one, e.g. '{key}:35_01'")
        skeleton = read_asf(find_trial("35", **find_kwargs))
        return read_gpmat_mat(find_trial(key, **find_kwargs), skeleton, trial=sequence)
    if sequence:
        raise InputError(f"only the GPmat file takes a ':sequence' suffix, got {trial_id!r}")
    subject = rel.split("/", 1)[0]
    skeleton = read_asf(find_trial(subject, **find_kwargs))
    return read_amc(find_trial(key, **find_kwargs), skeleton)


def _download(url: str, target: Path, sha256: str | None, not_found) -> Path:
    import pooch
    import requests

    if target.exists():
        target.unlink()  # a stale file whose checksum failed: pooch would otherwise report "update"
    logger = pooch.get_logger()
    level = logger.level
    logger.setLevel("WARNING")
    try:
        path = pooch.retrieve(
            url,
            known_hash=None if sha256 is None else f"sha256:{sha256}",
            fname=target.name,
            path=target.parent,
            progressbar=False,
        )
    except ValueError as exc:
        # pooch raises ValueError on a hash mismatch, after deleting the temporary download.
        if target.exists():
            target.unlink()
        raise not_found(f"the download from {url} failed its checksum ({exc})") from None
    except requests.HTTPError as exc:
        raise not_found(f"the download from {url} failed: HTTP {exc.response.status_code if exc.response is not None else '?'}") from None
    except (requests.RequestException, OSError) as exc:
        raise not_found(f"the download from {url} failed ({type(exc).__name__}: {exc})") from None
    finally:
        logger.setLevel(level)
    return Path(path)


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sgprob.data", description=__doc__.split("\n")[0])
    parser.add_argument("--manifest", metavar="DIR", required=True, help="write the checksum manifest of DIR")
    parser.add_argument("--out", metavar="FILE", action="append",
                        help="output file (repeatable); default: standard output")
    args = parser.parse_args(argv)
    try:
        text = json.dumps(make_manifest(args.manifest), indent=2) + "\n"
    except InputError as exc:
        print(f"sgprob: error: {exc}", file=sys.stderr)
        return 2
    if not args.out:
        sys.stdout.write(text)
    for out in args.out or ():
        Path(out).write_text(text, encoding="utf-8")
        print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
