"""Tests of sgprob.data. Downloads go only to a local http.server on 127.0.0.1."""

from __future__ import annotations

import functools
import hashlib
import http.server
import json
import threading
import warnings
from pathlib import Path

import pytest

from sgprob import data
from sgprob.data import (
    find_trial,
    load_manifest,
    make_manifest,
    sha256_file,
    trial_relpath,
)
from sgprob.errors import DataNotFoundError, InputError

REPO = Path(__file__).resolve().parents[1]
CONTENT = b"# AMC file generated for the download test\n:FULLY-SPECIFIED\n:DEGREES\n1\nroot 0 0 0 0 0 0\n" * 20


@pytest.fixture(autouse=True)
def _isolated(monkeypatch, tmp_path):
    """No test may see the user's data folder or cache, or leave the loopback interface."""
    for var in ("SGPROB_DATA_DIR", "SGPROB_CMU_URL", "SGPROB_OFFLINE", "HTTP_PROXY", "http_proxy"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("NO_PROXY", "127.0.0.1")
    monkeypatch.setenv("SGPROB_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture
def server(tmp_path):
    """A site on 127.0.0.1 serving subjects/99/99_01.amc; yields (base_url, served file, request log)."""
    root = tmp_path / "site"
    served = root / "subjects" / "99" / "99_01.amc"
    served.parent.mkdir(parents=True)
    served.write_bytes(CONTENT)
    requests_seen: list[str] = []

    class Handler(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            requests_seen.append(self.path)

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Handler, directory=str(root)))
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}", served, requests_seen
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)


def _manifest(**files):
    return {"format": data.MANIFEST_FORMAT, "files": {rel: {"sha256": sha} for rel, sha in files.items()}}


GOOD = hashlib.sha256(CONTENT).hexdigest()


def test_trial_ids():
    assert trial_relpath("35_01") == ("35/35_01.amc", "35/35_01.amc")
    assert trial_relpath("35") == ("35/35.asf", "35/35.asf")
    assert trial_relpath("5_1") == ("05/05_01.amc", "05/05_01.amc")
    assert trial_relpath("143_22") == ("143/143_22.amc", "143/143_22.amc")
    assert trial_relpath("golf") == ("golf/cmuGolf.bvh", None)
    assert trial_relpath("35WalkJog") == ("35/cmu35WalkJog.mat", None)
    for bad in ("35-01", "walk", "", "35_01.amc"):
        with pytest.raises(InputError, match="trial id"):
            trial_relpath(bad)


def test_finds_files_in_data_dir_nested_and_flat(tmp_path, monkeypatch):
    nested = tmp_path / "d" / "35" / "35_01.amc"
    nested.parent.mkdir(parents=True)
    nested.write_text("x")
    monkeypatch.setenv("SGPROB_DATA_DIR", str(tmp_path / "d"))
    assert find_trial("35_01", download=False) == nested
    flat = tmp_path / "flat" / "35.asf"
    flat.parent.mkdir()
    flat.write_text("y")
    assert find_trial("35", data_dir=tmp_path / "flat", download=False) == flat


def test_real_data_and_packaged_manifest(cmu_dir):
    manifest = load_manifest()
    for trial in ("35_01", "35", "golf", "35walkjog"):
        path = find_trial(trial, data_dir=cmu_dir, download=False)
        rel = path.relative_to(cmu_dir).as_posix()
        assert sha256_file(path) == manifest["files"][rel]["sha256"]
    # The packaged manifest is exactly what make_manifest computes from the data folder.
    assert make_manifest(cmu_dir)["files"] == manifest["files"]
    assert manifest["files"]["35/35_01.amc"]["url"] == "http://mocap.cs.cmu.edu/subjects/35/35_01.amc"
    assert manifest["files"]["golf/cmuGolf.bvh"]["url"] is None


def test_repo_manifest_equals_packaged_copy():
    repo_copy = json.loads((REPO / "data" / "cmu_manifest.json").read_text())
    assert repo_copy == load_manifest()


def test_download_verified_then_cached(server, tmp_path):
    base, served, seen = server
    cache = tmp_path / "cache"
    path = find_trial("99_01", base_url=base, manifest=_manifest(**{"99/99_01.amc": GOOD}))
    assert path == cache / "99" / "99_01.amc"
    assert path.read_bytes() == CONTENT
    assert seen == ["/subjects/99/99_01.amc"]
    # Second call: from the cache, no request (the server would now fail: file removed).
    served.unlink()
    assert find_trial("99_01", base_url=base, manifest=_manifest(**{"99/99_01.amc": GOOD})) == path
    assert len(seen) == 1


def test_base_url_from_environment(server, monkeypatch):
    base, _, seen = server
    monkeypatch.setenv("SGPROB_CMU_URL", base + "/")
    path = find_trial("99_01", manifest=_manifest(**{"99/99_01.amc": GOOD}))
    assert path.read_bytes() == CONTENT and seen


def test_checksum_mismatch_leaves_nothing(server, tmp_path):
    base, _, _ = server
    with pytest.raises(DataNotFoundError, match="checksum"):
        find_trial("99_01", base_url=base, manifest=_manifest(**{"99/99_01.amc": "0" * 64}))
    cache = tmp_path / "cache"
    left = [p for p in cache.rglob("*") if p.is_file()] if cache.exists() else []
    assert left == []


def test_corrupt_cache_is_redownloaded(server, tmp_path):
    base, _, seen = server
    target = tmp_path / "cache" / "99" / "99_01.amc"
    target.parent.mkdir(parents=True)
    target.write_bytes(b"damaged")
    with pytest.warns(UserWarning, match="ignoring the cached"):
        path = find_trial("99_01", base_url=base, manifest=_manifest(**{"99/99_01.amc": GOOD}))
    assert path.read_bytes() == CONTENT and len(seen) == 1


def test_404_is_data_not_found(server):
    base, _, _ = server
    with pytest.raises(DataNotFoundError, match="HTTP 404") as info:
        find_trial("99_02", base_url=base, manifest=_manifest(**{"99/99_02.amc": GOOD}))
    assert "subjects/99/99_02.amc" in str(info.value)


def test_unknown_checksum_refused_unless_allowed(server, tmp_path):
    base, _, seen = server
    with pytest.raises(DataNotFoundError, match="allow_unverified"):
        find_trial("99_01", base_url=base, manifest=_manifest())
    assert seen == []
    with pytest.warns(UserWarning, match=GOOD):
        path = find_trial("99_01", base_url=base, manifest=_manifest(), allow_unverified=True)
    assert path.read_bytes() == CONTENT
    recorded = json.loads((tmp_path / "cache" / "unverified-sha256.json").read_text())
    assert recorded == {"99/99_01.amc": GOOD}
    # The accepted file is now found in the cache, without a new request and without a warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert find_trial("99_01", base_url=base, manifest=_manifest()) == path
    assert len(seen) == 1


def test_not_found_lists_places(tmp_path, monkeypatch):
    monkeypatch.setenv("SGPROB_DATA_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(DataNotFoundError) as info:
        find_trial("35_01", download=False)
    message = str(info.value)
    assert str(tmp_path / "nowhere" / "35" / "35_01.amc") in message
    assert str(tmp_path / "nowhere" / "35_01.amc") in message
    assert str(tmp_path / "cache" / "35" / "35_01.amc") in message
    assert "disabled" in message
    monkeypatch.setenv("SGPROB_OFFLINE", "1")
    with pytest.raises(DataNotFoundError, match="disabled"):
        find_trial("35_01")
    monkeypatch.delenv("SGPROB_OFFLINE")
    with pytest.raises(DataNotFoundError, match="not on the CMU site"):
        find_trial("golf")


def test_connection_refused_is_data_not_found(tmp_path):
    # Port 9 on the loopback interface: nothing listens there in a test environment.
    with pytest.raises(DataNotFoundError, match="failed"):
        find_trial("99_01", base_url="http://127.0.0.1:9", manifest=_manifest(**{"99/99_01.amc": GOOD}))


def test_manifest_command_line(tmp_path, capsys):
    folder = tmp_path / "cmu"
    (folder / "12").mkdir(parents=True)
    (folder / "12" / "12_03.amc").write_bytes(CONTENT)
    (folder / "README.md").write_text("not data")
    out = tmp_path / "m.json"
    assert data._main(["--manifest", str(folder), "--out", str(out)]) == 0
    doc = load_manifest(out)
    assert doc["files"] == {
        "12/12_03.amc": {"sha256": GOOD, "size": len(CONTENT), "url": "http://mocap.cs.cmu.edu/subjects/12/12_03.amc"}
    }
    assert data._main(["--manifest", str(tmp_path / "absent")]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_load_trial_real_data(cmu_dir):
    import numpy as np

    from sgprob.data import load_trial

    walk = load_trial("35_01", data_dir=cmu_dir, download=False)
    assert walk.n_frames == 358 and walk.fps == 120.0
    golf = load_trial("golf", data_dir=cmu_dir, download=False)
    assert golf.n_frames == 401
    gp = load_trial("35walkjog:35_01", data_dir=cmu_dir, download=False)
    # The data README: sequence 35_01 of the GPmat file is 35_01.amc[::4], exactly.
    np.testing.assert_allclose(gp.channels, walk.channels[::4][: gp.n_frames], atol=1e-9)
    with pytest.raises(InputError, match="skeleton"):
        load_trial("35", data_dir=cmu_dir, download=False)
    with pytest.raises(InputError, match="sequences"):
        load_trial("35walkjog", data_dir=cmu_dir, download=False)
