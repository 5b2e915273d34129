"""Benchmark forward kinematics and its Jacobian on a 1000-frame, 31-bone CMU motion, and the keypoint projection.

Usage: ``SGPROB_DATA_DIR=/path/to/cmu python benchmarks/bench_fk.py [--repeats N]``

The motion is 35.asf with the frames of 35_01.amc tiled to 1000 frames. Prints the median (and
minimum) wall time over repeats with timeit, the median CPU time, and machine information. Target: forward <= 20 ms.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import timeit

import cv2
import numpy as np

from sgprob.camera import Camera
from sgprob.data import find_trial
from sgprob.image_term import reprojection
from sgprob.mocap import read_amc, read_asf
from sgprob.mocap.keypoints import KeypointKinematics
from sgprob.observations import PAPER_KEYPOINTS


def bench(fn, repeats: int, number: int, timer=time.perf_counter) -> tuple[float, float]:
    """(median, min) seconds per call."""
    times = np.array(timeit.repeat(fn, repeat=repeats, number=number, timer=timer)) / number
    return float(np.median(times)), float(times.min())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--frames", type=int, default=1000)
    args = ap.parse_args()

    sk = read_asf(find_trial("35"))
    walk = read_amc(find_trial("35_01"), sk)
    reps = -(-args.frames // walk.n_frames)
    channels = np.tile(walk.channels, (reps, 1))[: args.frames]

    print(f"platform: {platform.platform()}; python {platform.python_version()}; numpy {np.__version__}")
    print(f"cpus: {os.cpu_count()}; load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"motion: {channels.shape[0]} frames, {sk.n_joints} joints ({sk.n_joints - 1} bones), {sk.n_channels} channels")
    cases = [
        (f"forward ({args.frames} frames)", lambda: sk.forward(channels), 1),
        (f"forward + rotations ({args.frames} frames)", lambda: sk.forward(channels, rotations=True), 1),
        (f"jacobian ({args.frames} frames)", lambda: sk.jacobian(channels), 1),
        ("forward (1 frame)", lambda: sk.forward(channels[0]), 50),
        ("jacobian (1 frame)", lambda: sk.jacobian(channels[0]), 50),
    ]
    # CPU time is reported too: on a shared, loaded machine wall time mostly measures waiting.
    for label, fn, number in cases:
        fn()  # warm-up
        med, best = bench(fn, args.repeats, number)
        cpu, _ = bench(fn, args.repeats, number, timer=time.process_time)
        print(f"{label:34s} wall median {med * 1e3:8.3f} ms  min {best * 1e3:8.3f} ms   cpu median {cpu * 1e3:8.3f} ms")
    med, _ = bench(lambda: sk.forward(channels), args.repeats, 1)
    print(f"forward target <= 20 ms: {'met' if med <= 0.020 else 'NOT met'} ({med * 1e3:.2f} ms)")
    keypoint_batches(sk, channels, args.repeats)
    projection_batches(sk, channels, args.repeats)
    image_term_batches(sk, channels, args.repeats)


def projection_batches(sk, channels, repeats: int) -> None:
    """``Camera.project`` (compiled) of the walk's 9 keypoints per batch size, against ``cv2.projectPoints``."""
    keypoints = [sk.index(name) for name in PAPER_KEYPOINTS["walk"]]
    points = sk.forward(channels)[:, keypoints]
    camera = Camera.preset("side", points, sk)
    print(f"projection of {len(keypoints)} keypoints, no distortion: median ms per call")
    for batch in (1, 16, 1024):
        pts = points[:batch]
        flat = np.ascontiguousarray(pts.reshape(-1, 3))
        number = max(1, 2000 // batch)
        t_project, _ = bench(lambda pts=pts: camera.project(pts), repeats, number)
        t_cv2, _ = bench(lambda flat=flat: cv2.projectPoints(flat, camera.rvec, camera.tvec, camera.K, camera.dist),
                         repeats, number)
        print(f"  B = {batch:5d}: Camera.project {t_project * 1e3:7.3f}  cv2.projectPoints {t_cv2 * 1e3:7.3f}  "
              f"cv2 / Camera.project {t_cv2 / t_project:5.2f}")


def keypoint_batches(sk, channels, repeats: int) -> None:
    """The image term's keypoint positions and Jacobian (the walk's 9 keypoints, all channels) by the compiled
    :class:`KeypointKinematics`, per batch size, against the skeleton's numpy kinematics of all joints (the
    baseline, in the same process; the compiled code is loaded or compiled before timing)."""
    keypoints = [sk.index(name) for name in PAPER_KEYPOINTS["walk"]]
    compiled = KeypointKinematics(sk, keypoints, np.arange(sk.n_channels))
    compiled.jacobian(channels[:2])
    print(f"keypoint kinematics, {len(keypoints)} keypoints: median ms per call")
    for batch in (1, 16, 64, 1024):
        ch = channels[:batch]
        number = max(1, 2000 // batch)
        t_pos, _ = bench(lambda ch=ch: compiled.positions(ch), repeats, number)
        t_jac, _ = bench(lambda ch=ch: compiled.jacobian(ch), repeats, number)
        t_fwd, _ = bench(lambda ch=ch: sk.forward(ch)[:, keypoints], repeats, number)
        t_skj, _ = bench(lambda ch=ch: sk.jacobian(ch), repeats, number)
        print(f"  B = {batch:5d}: positions {t_pos * 1e3:7.3f} (Skeleton.forward {t_fwd * 1e3:7.3f}, "
              f"{t_fwd / t_pos:5.1f}x)  Jacobian {t_jac * 1e3:7.3f} (Skeleton.jacobian {t_skj * 1e3:7.3f}, "
              f"{t_skj / t_jac:5.1f}x)")


def image_term_batches(sk, channels, repeats: int) -> None:
    """The image term's value and gradient (the walk's 9 keypoints, all channels, σ = 3 px) in one compiled pass
    (:func:`sgprob.image_term.reprojection`), per batch size, against the chain it replaced (the baseline, in the
    same process): the compiled kinematic Jacobian, :meth:`Camera.project_jacobian` and two einsums."""
    keypoints = [sk.index(name) for name in PAPER_KEYPOINTS["walk"]]
    kin = KeypointKinematics(sk, keypoints, np.arange(sk.n_channels))
    camera = Camera.preset("side", sk.forward(channels)[:, keypoints], sk)
    uv = camera.project(sk.forward(channels[0])[keypoints]) + 2.0
    conf = np.ones(len(keypoints))

    def chain(ch):
        positions, dpos = kin.jacobian(ch)
        projected, dproj = camera.project_jacobian(positions)
        residual = uv - projected
        d_pos = np.einsum("bka,bkac->bkc", residual * (conf / 9.0)[:, None], dproj)
        return -np.sum(conf * np.sum(residual ** 2, axis=-1), axis=-1) / 18.0, np.einsum("bkc,bkcn->bn", d_pos, dpos)

    value, grad, _, _ = reprojection(kin, camera, channels[:64], uv, conf, 3.0, None, True)
    ref_value, ref_grad = chain(channels[:64])
    assert np.allclose(value, ref_value, rtol=1e-10) and np.allclose(grad, ref_grad, rtol=1e-8, atol=1e-8), \
        "the compiled image term and the Jacobian chain disagree"
    print(f"image term value and gradient, {len(keypoints)} keypoints: median ms per call")
    for batch in (1, 16, 1024):
        ch = channels[:batch]
        number = max(1, 2000 // batch)
        t_fused, _ = bench(lambda ch=ch: reprojection(kin, camera, ch, uv, conf, 3.0, None, True), repeats, number)
        t_chain, _ = bench(lambda ch=ch: chain(ch), repeats, number)
        print(f"  B = {batch:5d}: compiled pass {t_fused * 1e3:7.3f}  Jacobian chain {t_chain * 1e3:7.3f}  "
              f"{t_chain / t_fused:5.1f}x")


if __name__ == "__main__":
    main()
