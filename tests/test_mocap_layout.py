"""PoseLayout: G / y split of the channel matrix."""

from __future__ import annotations

import numpy as np
import pytest

from sgprob.errors import FormatError, InputError
from sgprob.mocap import PoseLayout, read_amc, read_asf, read_bvh


@pytest.fixture(scope="module")
def walk(cmu_dir):
    return read_amc(cmu_dir / "35" / "35_01.amc", read_asf(cmu_dir / "35" / "35.asf"))


def test_from_motion_selects_varying_rotations(walk):
    lay = PoseLayout.from_motion(walk)
    sk = walk.skeleton
    np.testing.assert_array_equal(lay.g_index, np.arange(6))
    assert lay.root_names == ("root.tx", "root.ty", "root.tz", "root.rx", "root.ry", "root.rz")
    std = walk.channels.std(axis=0)
    for ci, c in enumerate(sk.channels):
        expected = c.joint != 0 and c.is_rotation and std[ci] > 1e-6
        assert (ci in lay.y_index) == expected
    # The clavicles of 35_01 are constant: not part of y.
    assert "lclavicle.ry" not in lay.pose_names and "lfemur.rx" in lay.pose_names
    assert lay.dim == len(lay.pose_names) == 50
    assert set(lay.fixed_index) == set(range(62)) - set(lay.g_index) - set(lay.y_index)
    assert PoseLayout.from_motion(walk, min_std=0.2).dim < lay.dim


def test_split_join_round_trip(walk):
    lay = PoseLayout.from_motion(walk)
    G, y = lay.split(walk.channels)
    assert G.shape == (358, 6) and y.shape == (358, 50)
    back = lay.join(G, y)
    np.testing.assert_array_equal(back[:, lay.g_index], walk.channels[:, lay.g_index])
    np.testing.assert_array_equal(back[:, lay.y_index], walk.channels[:, lay.y_index])
    np.testing.assert_array_equal(back[:, lay.fixed_index], np.broadcast_to(lay.fixed_values[lay.fixed_index], (358, len(lay.fixed_index))))
    # The fixed channels of this motion vary only by ~1e-15 rad (AMC rounding noise).
    np.testing.assert_allclose(back[:, lay.fixed_index], walk.channels[:, lay.fixed_index], atol=1e-12, rtol=0)
    G2, y2 = lay.split(back)
    np.testing.assert_array_equal(G2, G)
    np.testing.assert_array_equal(y2, y)
    g1, y1 = lay.split(walk.channels[3])
    assert g1.shape == (6,) and y1.shape == (50,)
    np.testing.assert_array_equal(lay.join(g1, y1), back[3])


def test_layout_errors(walk):
    lay = PoseLayout.from_motion(walk)
    with pytest.raises(InputError):
        lay.split(np.zeros((2, 61)))
    with pytest.raises(InputError):
        lay.join(np.zeros((2, 6)), np.zeros((3, 50)))
    with pytest.raises(InputError):
        lay.join(np.zeros(5), np.zeros(50))
    with pytest.raises(InputError):
        PoseLayout(lay.channel_names, [0, 1, 2, 3, 4, 4], [], lay.fixed_values)
    lay.check_skeleton(walk.skeleton)


def test_layout_arrays_round_trip(walk, tmp_path):
    lay = PoseLayout.from_motion(walk)
    np.savez(tmp_path / "l.npz", **lay.to_arrays())
    with np.load(tmp_path / "l.npz", allow_pickle=False) as f:
        back = PoseLayout.from_arrays(dict(f))
    assert back == lay and back.pose_names == lay.pose_names
    bad = lay.to_arrays()
    bad["y_index"] = np.array([0, 70])
    with pytest.raises(FormatError, match="l.npz"):
        PoseLayout.from_arrays(bad, path="l.npz")
    with pytest.raises(FormatError, match="g_index"):
        PoseLayout.from_arrays({k: v for k, v in lay.to_arrays().items() if k != "g_index"})


def test_layout_bvh(cmu_dir):
    golf = read_bvh(cmu_dir / "golf" / "cmuGolf.bvh")
    lay = PoseLayout.from_motion(golf)
    G, y = lay.split(golf.channels)
    np.testing.assert_array_equal(G, golf.channels[:, :6])
    assert lay.dim <= 174
    np.testing.assert_array_equal(lay.join(G, y)[:, lay.y_index], golf.channels[:, lay.y_index])
