"""Model files (sgprob-model/1): round trip and validation of every field."""

from __future__ import annotations

import numpy as np
import pytest

from sgprob.errors import FormatError, InputError
from sgprob.mocap import PoseLayout, read_bvh
from sgprob.models import PPCA, SGPLVM, load_model, save_model

BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 90 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 20 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 30 0
    }
  }
  JOINT Leg
  {
    OFFSET 10 -40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
"""


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    rng = np.random.default_rng(0)
    T = 24
    t = np.linspace(0, 2 * np.pi, T, endpoint=False)
    data = np.zeros((T, 12))
    data[:, 6:] = 20 * np.stack([np.sin(t + k) for k in range(6)], 1) + rng.normal(size=(T, 6))
    data[:, 9] = 5.0  # a constant channel: not part of y
    text = BVH + f"Frames: {T}\nFrame Time: 0.0333333\n"
    text += "".join(" ".join(f"{v:.5f}" for v in row) + "\n" for row in data)
    path = tmp_path_factory.mktemp("bvh") / "tiny.bvh"
    path.write_text(text)
    motion = read_bvh(path)
    layout = PoseLayout.from_motion(motion)
    _, Y = layout.split(motion.channels)
    return motion.skeleton, layout, Y


@pytest.mark.parametrize("cls", [SGPLVM, PPCA])
def test_round_trip(tmp_path, parts, cls):
    skeleton, layout, Y = parts
    prior = cls().fit(Y, latent_dim=2)
    path = tmp_path / "m.npz"
    save_model(path, prior, skeleton, layout, Y, meta={"source": "tiny.bvh", "fps": 30.0})
    b = load_model(path)
    assert type(b.prior) is cls and b.prior.kind == prior.kind
    assert b.meta == {"source": "tiny.bvh", "fps": 30.0}
    np.testing.assert_array_equal(b.training_poses, Y)
    assert b.layout == layout
    assert b.skeleton.channel_names == skeleton.channel_names
    x = np.random.default_rng(1).normal(size=(5, 2))
    for got, want in zip(b.prior.pose_nll_grad(x, Y[:5]), prior.pose_nll_grad(x, Y[:5])):
        np.testing.assert_allclose(got, want, rtol=1e-12)
    with np.load(path, allow_pickle=False) as z:
        assert str(z["format"]) == "sgprob-model/1"
        assert any(k.startswith("skeleton/") for k in z.files)
        assert any(k.startswith("layout/") for k in z.files)


def _write_modified(tmp_path, parts, change):
    skeleton, layout, Y = parts
    path = tmp_path / "m.npz"
    save_model(path, SGPLVM().fit(Y, latent_dim=2), skeleton, layout, Y)
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    change(d)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **d)
    return bad


@pytest.mark.parametrize(
    "field, change",
    [
        ("format", lambda d: d.pop("format")),
        ("format", lambda d: d.update(format=np.str_("sgprob-model/2"))),
        ("prior/kind", lambda d: d.update({"prior/kind": np.str_("vae")})),
        ("prior/X", lambda d: d.pop("prior/X")),
        ("prior/W", lambda d: d.update({"prior/W": d["prior/W"][:-1]})),
        ("prior/W", lambda d: d.update({"prior/W": -d["prior/W"]})),
        ("prior/mean", lambda d: d.update({"prior/mean": d["prior/mean"] * np.nan})),
        ("prior/active", lambda d: d.update({"prior/active": d["prior/active"] + 1000})),
        ("prior/beta", lambda d: d.update({"prior/beta": np.float64(np.inf)})),
        ("prior/gamma", lambda d: d.update({"prior/gamma": np.array([1.0, 2.0])})),
        ("training_poses", lambda d: d.update(training_poses=d["training_poses"][:, :2])),
        ("layout", lambda d: [d.pop(k) for k in list(d) if k.startswith("layout/")]),
        ("layout/y_index", lambda d: d.pop("layout/y_index")),
        ("skeleton", lambda d: [d.pop(k) for k in list(d) if k.startswith("skeleton/")]),
        ("meta/fps", lambda d: d.update({"meta/fps": np.float64(0.0)})),
        ("meta/fps", lambda d: d.update({"meta/fps": np.float64(np.nan)})),
        ("meta/fps", lambda d: d.update({"meta/fps": np.str_("30")})),
        ("meta/frames", lambda d: d.update({"meta/frames": np.zeros(len(d["training_poses"]))})),
        ("meta/training_root", lambda d: d.update({"meta/training_root": np.full((len(d["training_poses"]), 6),
                                                                                 np.nan)})),
        ("meta/training_root", lambda d: d.update({"meta/training_root": np.zeros((3, 6))})),
    ],
)
def test_invalid_fields_are_named(tmp_path, parts, field, change):
    bad = _write_modified(tmp_path, parts, change)
    with pytest.raises(FormatError) as err:
        load_model(bad)
    assert err.value.field == field
    assert str(bad) in str(err.value)


def test_corrupted_file(tmp_path, parts):
    skeleton, layout, Y = parts
    path = tmp_path / "m.npz"
    save_model(path, PPCA().fit(Y, latent_dim=2), skeleton, layout, Y)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(FormatError, match="npz"):
        load_model(path)
    # Not an archive at all (text, random bytes): said so, not numpy's advice to load a pickle unsafely.
    for content in (b"not a zip", np.random.default_rng(0).bytes(5000)):
        path.write_bytes(content)
        with pytest.raises(FormatError, match="not an NPZ archive") as err:
            load_model(path)
        assert "pickle" not in str(err.value)


def test_saved_at_exactly_the_path_given(tmp_path, parts):
    skeleton, layout, Y = parts
    path = tmp_path / "model.bin"
    save_model(path, PPCA().fit(Y, latent_dim=2), skeleton, layout, Y)
    assert path.exists() and not (tmp_path / "model.bin.npz").exists()
    assert load_model(path).prior.kind == "pca"


def test_missing_file(tmp_path):
    from sgprob.errors import DataNotFoundError

    with pytest.raises(DataNotFoundError, match="no such model file"):
        load_model(tmp_path / "absent.npz")


def test_save_rejects_bad_arguments(tmp_path, parts):
    skeleton, layout, Y = parts
    prior = PPCA().fit(Y, latent_dim=2)
    with pytest.raises(InputError, match="training_poses"):
        save_model(tmp_path / "m.npz", prior, skeleton, layout, Y[:, :2])
    with pytest.raises(InputError, match="prior"):
        save_model(tmp_path / "m.npz", object(), skeleton, layout, Y)
    with pytest.raises(InputError, match="meta"):
        save_model(tmp_path / "m.npz", prior, skeleton, layout, Y, meta={"x": {"a": 1}})
