"""Rendering: video/strip files, the second viewpoint and pixels where bones, samples and keypoints are."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from sgprob.camera import Camera
from sgprob.errors import InputError
from sgprob.render import render_frame, render_video, rotated_camera

BACKGROUND = np.array([245, 245, 245])
SIZE = (320, 240)


def two_bone_skeleton():
    # root -> lfemur (1 m to +x), root -> head (0.5 m up).
    return SimpleNamespace(names=("root", "lfemur", "head"), parents=np.array([-1, 0, 0]))


def poses(T=3):
    base = np.array([[0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.5, 0.0]])
    return np.repeat(base[None], T, axis=0)


def front_camera():
    # Looks along -z at (0.5, 1, 0) from 4 m: world +x is image right, +y is image up.
    return Camera.look_at([0.5, 1.0, 4.0], [0.5, 1.0, 0.0], focal=200.0, image_size=SIZE)


def is_background(img, uv):
    u, v = np.round(uv).astype(int)
    return bool(np.all(img[v, u] == BACKGROUND))


def test_skeleton_pixels_on_bone_and_background_elsewhere():
    cam = front_camera()
    J = poses(1)[0]
    img = render_frame(two_bone_skeleton(), cam, J)
    assert img.shape == (SIZE[1], SIZE[0], 3) and img.dtype == np.uint8
    mid = cam.project(0.5 * (J[0] + J[1]))
    assert not is_background(img, mid)
    # 0.3 m below the horizontal bone there is nothing.
    assert is_background(img, cam.project(0.5 * (J[0] + J[1]) + [0, -0.3, 0]))


def test_volumetric_is_wider_than_the_line():
    cam = front_camera()
    J = poses(1)[0]
    # The lfemur bone is 1 m long, so its default radius is 0.065 m: ~3.3 px at 4 m with f=200.
    probe = cam.project(0.5 * (J[0] + J[1]) + [0, 0.03, 0])
    line = render_frame(two_bone_skeleton(), cam, J, style="skeleton")
    for shape in ("ellipsoid", "cylinder"):
        vol = render_frame(two_bone_skeleton(), cam, J, style="volumetric", shape=shape,
                           radii=np.array([0.0, 0.2, 0.1]))
        assert not is_background(vol, probe), shape
        assert not is_background(vol, cam.project(0.5 * (J[0] + J[1]) + [0, 0.15, 0])), shape
    assert is_background(line, cam.project(0.5 * (J[0] + J[1]) + [0, 0.15, 0]))


def test_volumetric_painter_order_near_bone_on_top():
    cam = front_camera()
    # Two crossing bones at different depths: the nearer one (z = +0.5, the 'r' side) must cover the crossing.
    sk = SimpleNamespace(names=("root", "lfemur", "rfemur", "rtibia"), parents=np.array([-1, 0, 0, 2]))
    J = np.array([[0.5, 1.0, 0.0], [0.5, 1.8, -0.5], [0.1, 1.4, 0.5], [0.9, 1.4, 0.5]])
    radii = np.array([0.0, 0.05, 0.0, 0.05])
    img = render_frame(sk, cam, J, style="volumetric", radii=radii)
    crossing = cam.project(np.array([0.5, 1.4, 0.5]))
    u, v = np.round(crossing).astype(int)
    b, _g, r = img[v, u].astype(int)
    assert r > b, "the right (red) bone is nearer and must be drawn over the left (blue) one"


def test_observed_keypoints_drawn_missing_absent(tmp_path):
    cam = front_camera()
    J = poses(2)
    spot = np.array([60.0, 40.0])  # far from the figure
    uv = np.full((2, 1, 2), np.nan)
    uv[0, 0] = spot
    obs = SimpleNamespace(uv=uv, fps=10.0)
    img0 = render_frame(two_bone_skeleton(), cam, J[0], uv_obs=uv[0])
    img1 = render_frame(two_bone_skeleton(), cam, J[1], uv_obs=uv[1])
    assert not is_background(img0, spot)
    assert img0[40, 60, 1] > img0[40, 60, 2]  # green marker
    assert is_background(img1, spot)
    out = render_video(two_bone_skeleton(), cam, J, obs, out=tmp_path / "s.png", second_view=False)
    strip = cv2.imread(str(out))
    assert not is_background(strip, spot) and is_background(strip, spot + [SIZE[0], 0])


def test_video_frame_count_and_size(tmp_path):
    T = 7
    out = render_video(two_bone_skeleton(), front_camera(), poses(T), out=tmp_path / "v.mp4", fps=12)
    cap = cv2.VideoCapture(str(out))
    assert cap.isOpened()
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n += 1
        assert frame.shape == (SIZE[1], 2 * SIZE[0], 3)
    cap.release()
    assert n == T
    single = render_video(two_bone_skeleton(), front_camera(), poses(T), out=tmp_path / "w.mp4",
                          second_view=False, style="volumetric")
    cap = cv2.VideoCapture(str(single))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == T
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == SIZE[0]
    assert int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == SIZE[1]
    cap.release()


def test_png_strip_dimensions(tmp_path):
    out = render_video(two_bone_skeleton(), front_camera(), poses(10), out=tmp_path / "s.png", strip_frames=4)
    img = cv2.imread(str(out))
    assert img.shape == (2 * SIZE[1], 4 * SIZE[0], 3)
    out = render_video(two_bone_skeleton(), front_camera(), poses(10), out=tmp_path / "t.png",
                       frames=[0, 9], second_view=False, scale=0.5)
    assert cv2.imread(str(out)).shape == (SIZE[1] // 2, SIZE[0], 3)


def test_rotated_camera_circles_the_subject():
    cam = front_camera()
    centre = np.array([0.5, 1.0, 0.0])
    rot = rotated_camera(cam, centre)
    # A +90 deg turn about +y takes the offset (0, 0, 4) to (4, 0, 0).
    np.testing.assert_allclose(rot.center, centre + [4.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(rot.project(centre), cam.project(centre), atol=1e-6)
    # The point in front of the subject (towards the first camera) is seen off-centre, on the image's left.
    assert rot.project(centre + [0, 0, 1.0])[0] < SIZE[0] / 2 - 10


def test_second_view_shows_depth():
    cam = front_camera()
    sk = SimpleNamespace(names=("root", "lfemur"), parents=np.array([-1, 0]))
    # A bone pointing straight at the first camera is a dot there but a line in the second view.
    J = np.array([[0.5, 1.0, -0.5], [0.5, 1.0, 0.5]])
    img = render_frame(sk, cam, J, second_camera=rotated_camera(cam, J.mean(0)))
    right = img[:, SIZE[0]:]
    rot = rotated_camera(cam, J.mean(0))
    assert not is_background(right, rot.project(J.mean(0) + [0, 0, 0.3]))
    assert is_background(img[:, :SIZE[0]], cam.project(J.mean(0)) + [0, 20])


def test_uncertainty_samples_and_boxes_tint_the_image(tmp_path):
    cam = front_camera()
    J = poses(2)
    shift = np.array([0.0, -0.4, 0.0])
    samples = np.repeat((J + shift)[:, None], 3, axis=1)  # (T, S, J, 3)
    probe = cam.project(0.5 * (J[0, 0] + J[0, 1]) + shift)
    img = render_frame(two_bone_skeleton(), cam, J[0], samples=samples[0])
    px = img[round(probe[1]), round(probe[0])].astype(int)
    assert not np.all(px == BACKGROUND) and np.all(px > 120), "a faint, not opaque, sample line"
    box = render_frame(two_bone_skeleton(), cam, J[0], q05=J[0] - 0.2, q95=J[0] + 0.2)
    assert not is_background(box, cam.project(J[0, 1] + [0.1, 0.1, 0]))
    res = {"joints3d": J, "joint_names": np.array(["root", "lfemur", "head"]), "samples3d": samples}
    out = render_video(two_bone_skeleton(), cam, res, out=tmp_path / "u.png", second_view=False, frames=[0])
    strip = cv2.imread(str(out))
    assert not is_background(strip, probe)


def test_real_asf_walk_renders(cmu_dir, tmp_path):
    from sgprob.mocap import read_amc, read_asf

    sk = read_asf(cmu_dir / "35" / "35.asf")
    P = read_amc(cmu_dir / "35" / "35_01.amc", sk).positions()[::60]
    cam = Camera.preset("side", P, sk, image_size=SIZE)
    out = render_video(sk, cam, P, out=tmp_path / "walk.png", style="volumetric")
    img = cv2.imread(str(out))
    assert img.shape == (2 * SIZE[1], min(5, len(P)) * SIZE[0], 3)
    uv = cam.project(P[0, sk.index("lfemur")])
    assert not is_background(img, uv)


def test_bad_arguments(tmp_path):
    sk, cam = two_bone_skeleton(), front_camera()
    with pytest.raises(InputError, match="style"):
        render_video(sk, cam, poses(), out=tmp_path / "a.png", style="cartoon")
    with pytest.raises(InputError, match="out must end"):
        render_video(sk, cam, poses(), out=tmp_path / "a.gif")
    with pytest.raises(InputError, match=r"\(T, 3, 3\)"):
        render_video(sk, cam, np.zeros((2, 4, 3)), out=tmp_path / "a.png")
    with pytest.raises(InputError, match="samples3d"):
        render_video(sk, cam, poses(2), out=tmp_path / "a.png", samples3d=np.zeros((2, 5, 4, 3)))
    with pytest.raises(InputError, match="frames"):
        render_video(sk, cam, poses(2), out=tmp_path / "a.png", frames=[5])
    with pytest.raises(InputError, match="no such directory"):
        render_video(sk, cam, poses(2), out=tmp_path / "absent" / "a.mp4")
    assert not (tmp_path / "absent").exists()
    with pytest.raises(InputError, match="observations have"):
        render_video(sk, cam, poses(2), SimpleNamespace(uv=np.zeros((3, 1, 2)), fps=1.0), out=tmp_path / "a.png")
    with pytest.raises(InputError, match="joint_names"):
        render_video(sk, cam, {"joints3d": poses(2), "joint_names": np.array(["a", "b", "c"])}, out=tmp_path / "a.png")


def test_failed_frames_with_nan_are_blank_not_errors(tmp_path):
    J = poses(3)
    J[1] = np.nan
    J[2, 1] = np.nan  # one joint lost: its bone is not drawn, the other is
    cam = front_camera()
    for style in ("skeleton", "volumetric"):
        out = render_video(two_bone_skeleton(), cam, J, out=tmp_path / f"{style}.png", style=style,
                           second_view=False, frames=[0, 1, 2])
        img = cv2.imread(str(out))
        mid = cam.project(0.5 * (J[0, 0] + J[0, 1]))
        assert not is_background(img, mid)
        assert is_background(img, mid + [SIZE[0], 0]) and is_background(img, mid + [2 * SIZE[0], 0])
        assert not is_background(img, cam.project(0.5 * (J[2, 0] + J[2, 2])) + [2 * SIZE[0], 0])
    with pytest.raises(InputError, match="all NaN"):
        render_video(two_bone_skeleton(), cam, np.full((2, 3, 3), np.nan), out=tmp_path / "x.png")
