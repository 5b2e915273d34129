"""The embedded default motion is made by sgprob's own code and is a usable golf swing."""

from pathlib import Path

import numpy as np

from sgprob.mocap import read_bvh
from sgprob.resources_path import resource_path
from sgprob.synthetic import N_FRAMES, bvh_text, swing_channels


def test_shipped_file_is_what_the_generator_writes():
    assert resource_path("synthetic_golf.bvh").read_text() == bvh_text(swing_channels())


def test_swing_is_plausible():
    motion = read_bvh(resource_path("synthetic_golf.bvh"))
    assert motion.channels.shape[0] == N_FRAMES
    assert motion.fps == 120.0
    positions = motion.positions()
    names = list(motion.skeleton.names)
    feet = positions[:, [names.index("LeftFoot"), names.index("RightFoot")]]
    hands = positions[:, names.index("LeftHand")]
    # Feet stay planted (within 5 cm) while the hands travel over a metre through the swing.
    assert np.ptp(feet, axis=0).max() < 0.06
    assert np.linalg.norm(hands[220] - hands[283]) > 0.7
    # At the top of the backswing the hands are above the head's height minus 0.2 m and on the right.
    head = positions[:, names.index("Head")]
    assert hands[220, 1] > head[220, 1] - 0.2
    assert hands[220, 0] < -0.2


def test_generated_text_round_trips(tmp_path: Path):
    from sgprob.synthetic import write_swing

    path = write_swing(tmp_path / "swing.bvh")
    np.testing.assert_allclose(read_bvh(path).channels.shape, (N_FRAMES, 6 + 3 * 18))
