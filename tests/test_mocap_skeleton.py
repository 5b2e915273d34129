"""Skeleton: forward kinematics, the analytic Jacobian, root pose conversions, serialisation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgprob.errors import FormatError, InputError
from sgprob.mocap import Channel, Skeleton, read_amc, read_asf, read_bvh


def random_skeleton(seed: int, n_joints: int = 9) -> Skeleton:
    """A random tree with mixed conventions: random pre-rotations, both offset frames, random
    rotation orders and subsets, and translation channels on the root and on some other joints."""
    rng = np.random.default_rng(seed)
    parents = [-1] + [int(rng.integers(0, j)) for j in range(1, n_joints)]
    channels, orders = [(0, k) for k in ("tx", "ty", "tz")], []
    for j in range(n_joints):
        axes = "".join(rng.permutation(list("xyz"))[: 3 if j == 0 else int(rng.integers(0, 4))])
        orders.append(axes)
        kinds = ["r" + a for a in axes]
        if j > 0 and rng.random() < 0.3:
            kinds.append(str(rng.choice(["tx", "ty", "tz"])))
        channels += [(j, k) for k in rng.permutation(kinds)]
    return Skeleton(
        [f"j{j}" for j in range(n_joints)],
        np.array(parents),
        rng.normal(0, 0.3, (n_joints, 3)),
        rng.random(n_joints) < 0.5,
        Rotation.random(n_joints, random_state=seed).as_matrix(),
        channels,
        orders,
    )


def numeric_jacobian(sk: Skeleton, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = [(sk.forward(x + eps * e) - sk.forward(x - eps * e)) / (2 * eps) for e in np.eye(len(x))]
    return np.stack(cols, axis=-1)


@pytest.fixture(scope="module")
def walk(cmu_dir):
    return read_amc(cmu_dir / "35" / "35_01.amc", read_asf(cmu_dir / "35" / "35.asf"))


@pytest.fixture(scope="module")
def golf(cmu_dir):
    return read_bvh(cmu_dir / "golf" / "cmuGolf.bvh")


@pytest.mark.parametrize("seed", range(6))
def test_jacobian_matches_finite_differences_random_skeletons(seed):
    sk = random_skeleton(seed)
    rng = np.random.default_rng(100 + seed)
    X = rng.uniform(-np.pi, np.pi, (3, sk.n_channels))
    pos, jac = sk.jacobian(X)
    assert pos.shape == (3, sk.n_joints, 3) and jac.shape == (3, sk.n_joints, 3, sk.n_channels)
    np.testing.assert_allclose(pos, sk.forward(X), atol=1e-12)
    for t in range(3):
        np.testing.assert_allclose(jac[t], numeric_jacobian(sk, X[t]), atol=1e-7)
    p1, j1 = sk.jacobian(X[1])
    np.testing.assert_allclose(p1, pos[1], atol=1e-12)
    np.testing.assert_allclose(j1, jac[1], atol=1e-12)


@pytest.mark.parametrize("which", ["walk", "golf"])
def test_jacobian_matches_finite_differences_real(which, request):
    m = request.getfixturevalue(which)
    rng = np.random.default_rng(3)
    X = m.channels[[5, 77]] + rng.normal(0, 0.05, (2, m.skeleton.n_channels))
    _, jac = m.skeleton.jacobian(X)
    for t in range(2):
        np.testing.assert_allclose(jac[t], numeric_jacobian(m.skeleton, X[t]), atol=1e-7)


def test_jacobian_structure(walk):
    """A rotation channel moves only its joint's subtree, and never the root position."""
    sk = walk.skeleton
    _, jac = sk.jacobian(walk.channels[0])
    c = sk.channel_index("ltibia.rx")
    moved = np.flatnonzero(np.abs(jac[:, :, c]).max(axis=1) > 0)
    assert {sk.names[j] for j in moved} == {"ltibia", "lfoot", "ltoes"}
    np.testing.assert_array_equal(jac[0, :, 0], [1, 0, 0])
    np.testing.assert_allclose(jac[0, :, 3:6], 0, atol=1e-15)


def test_forward_single_batch_and_rotations():
    sk = random_skeleton(11)
    X = np.random.default_rng(0).normal(size=(4, sk.n_channels))
    P, Rw = sk.forward(X, rotations=True)
    assert P.shape == (4, sk.n_joints, 3) and Rw.shape == (4, sk.n_joints, 3, 3)
    np.testing.assert_allclose(Rw @ np.swapaxes(Rw, -1, -2), np.broadcast_to(np.eye(3), Rw.shape), atol=1e-12)
    p2, r2 = sk.forward(X[2], rotations=True)
    np.testing.assert_allclose(p2, P[2], atol=1e-12)
    np.testing.assert_allclose(r2, Rw[2], atol=1e-12)
    with pytest.raises(InputError, match=r"channels must have shape"):
        sk.forward(X[:, :-1])
    with pytest.raises(InputError):
        sk.jacobian(np.zeros((2, 3, sk.n_channels)))


def test_bvh_rotations_consistent_with_positions(golf):
    """BVH: p_child − p_joint = R_joint · offset_child."""
    sk = golf.skeleton
    P, Rw = sk.forward(golf.channels[:20], rotations=True)
    assert all(c.joint == 0 for c in sk.channels if not c.is_rotation)
    for j in range(1, sk.n_joints):
        p = sk.parents[j]
        np.testing.assert_allclose(P[:, j] - P[:, p], Rw[:, p] @ sk.offsets[j], atol=1e-12)


@pytest.mark.parametrize("which", ["walk", "golf", "random"])
def test_root_pose_round_trip(which, request):
    sk = random_skeleton(4) if which == "random" else request.getfixturevalue(which).skeleton
    rng = np.random.default_rng(7)
    position = rng.normal(0, 1, (5, 3))
    rvec = Rotation.random(5, random_state=1).as_rotvec()
    G = sk.root_channels_from_pose(position, rvec)
    assert G.shape == (5, 6)
    X = np.zeros((5, sk.n_channels))
    X[:, sk.root_channel_index] = G
    P, Rw = sk.forward(X, rotations=True)
    np.testing.assert_allclose(P[:, 0], position, atol=1e-12)
    np.testing.assert_allclose(Rw[:, 0], Rotation.from_rotvec(rvec).as_matrix(), atol=1e-12)
    p2, r2 = sk.root_pose_from_channels(G)
    np.testing.assert_allclose(p2, position, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_rotvec(r2).as_matrix(), Rotation.from_rotvec(rvec).as_matrix(), atol=1e-12)
    # Single pose.
    g1 = sk.root_channels_from_pose(position[0], rvec[0])
    np.testing.assert_allclose(g1, G[0], atol=1e-12)


@pytest.mark.parametrize("which", ["walk", "golf", "random"])
def test_root_frame_and_translation_axes(which, request):
    """The root's rotation matrix is the skeleton's own (forward kinematics), and each translation channel moves
    the root along its world axis by its own change."""
    sk = random_skeleton(4) if which == "random" else request.getfixturevalue(which).skeleton
    rng = np.random.default_rng(8)
    G = sk.root_channels_from_pose(rng.normal(0, 1, (4, 3)), Rotation.random(4, random_state=2).as_rotvec())
    position, R = sk.root_frame_from_channels(G)
    X = np.zeros((4, sk.n_channels))
    X[:, sk.root_channel_index] = G
    P, Rw = sk.forward(X, rotations=True)
    np.testing.assert_allclose(position, P[:, 0], atol=1e-12)
    np.testing.assert_allclose(R, Rw[:, 0], atol=1e-12)
    axis = sk.root_translation_axis
    assert sorted(axis[axis >= 0].tolist()) == [0, 1, 2] and (axis < 0).sum() == 3
    for k in np.flatnonzero(axis >= 0):
        moved = G.copy()
        moved[:, k] += 0.3
        np.testing.assert_allclose(sk.root_frame_from_channels(moved)[0] - position, 0.3 * np.eye(3)[axis[k]][None].repeat(4, 0),
                                   atol=1e-12)


def test_root_pose_from_real_channels(walk):
    sk = walk.skeleton
    G = walk.channels[:, sk.root_channel_index]
    pos, rvec = sk.root_pose_from_channels(G)
    P, Rw = sk.forward(walk.channels, rotations=True)
    np.testing.assert_allclose(pos, P[:, 0], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_rotvec(rvec).as_matrix(), Rw[:, 0], atol=1e-12)
    # Decomposing back gives the original angles (they are far from gimbal lock here).
    np.testing.assert_allclose(sk.root_channels_from_pose(pos, rvec), G, atol=1e-10)


def test_root_channels_need_six():
    sk = Skeleton(["a", "b"], [-1, 0], np.zeros((2, 3)), [False, False], np.tile(np.eye(3), (2, 1, 1)), [(0, "rx"), (1, "ry")])
    with pytest.raises(InputError, match="six channels"):
        sk.root_channels_from_pose(np.zeros(3), np.zeros(3))


def test_scaled(walk):
    sk = walk.skeleton
    big = sk.scaled(1.5)
    X = walk.channels[:10].copy()
    X[:, :3] = 0
    np.testing.assert_allclose(big.forward(X), 1.5 * sk.forward(X), atol=1e-12)
    assert big.length_unit == pytest.approx(1.5 * sk.length_unit)
    with pytest.raises(InputError):
        sk.scaled(0)
    with pytest.raises(InputError):
        sk.scaled(float("nan"))


@pytest.mark.parametrize("which", ["walk", "golf", "random"])
def test_arrays_round_trip(which, request, tmp_path):
    sk = random_skeleton(5) if which == "random" else request.getfixturevalue(which).skeleton
    arrays = sk.to_arrays()
    np.savez(tmp_path / "s.npz", **arrays)
    with np.load(tmp_path / "s.npz", allow_pickle=False) as f:
        back = Skeleton.from_arrays(dict(f))
    assert back == sk
    X = np.random.default_rng(0).normal(size=(3, sk.n_channels))
    np.testing.assert_array_equal(back.forward(X), sk.forward(X))
    bad = dict(arrays)
    del bad["parents"]
    with pytest.raises(FormatError, match="parents"):
        Skeleton.from_arrays(bad, path="m.npz")
    bad = dict(arrays, parents=arrays["parents"][::-1])
    with pytest.raises(FormatError, match="m.npz"):
        Skeleton.from_arrays(bad, path="m.npz")


def test_index_and_names(walk):
    sk = walk.skeleton
    assert sk.index("lfemur") == 2
    np.testing.assert_array_equal(sk.indices(["root", "head"]), [0, sk.index("head")])
    with pytest.raises(InputError, match=r"unknown joint 'lfemr'.*did you mean lfemur"):
        sk.index("lfemr")
    assert sk.channel_names[sk.channel_index("ltibia.rx")] == "ltibia.rx"
    with pytest.raises(InputError, match="unknown channel"):
        sk.channel_index("ltibia.ry")
    assert set(sk.subtree(sk.index("lfemur"))) == {sk.index(n) for n in ("lfemur", "ltibia", "lfoot", "ltoes")}


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"parents": [-1, 1]}, "topological"),
        ({"names": ["a", "a"]}, "duplicate"),
        ({"channels": [(0, "rx"), (0, "rx")]}, "same channel"),
        ({"channels": [(0, "qx")]}, "unknown channel kind"),
        ({"channels": [(5, "rx")]}, "out of range"),
        ({"rotation_order": ["xy", ""]}, "rotation_order"),
        ({"pre_rotation": np.tile(2 * np.eye(3), (2, 1, 1))}, "rotation matrices"),
        ({"offsets": np.full((2, 3), np.inf)}, "offsets"),
    ],
)
def test_constructor_rejects_bad_input(kwargs, match):
    base = {
        "names": ["a", "b"], "parents": [-1, 0], "offsets": np.zeros((2, 3)), "offset_in_own_frame": [True, True],
        "pre_rotation": np.tile(np.eye(3), (2, 1, 1)), "channels": [(0, "rx"), (1, "rz")],
    }
    base.update(kwargs)
    with pytest.raises(InputError, match=match):
        Skeleton(**base)


def test_channel_objects():
    c = Channel(3, "ry")
    assert c.is_rotation and c.axis == 1
    assert not Channel(0, "tz").is_rotation
