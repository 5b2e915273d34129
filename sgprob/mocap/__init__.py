"""Motion capture: skeletons, motions, file readers (ASF/AMC, BVH, GPmat) and the pose layout.

All readers return metres and radians; see ARCHITECTURE.md and shared/spec/formats.md for the
joint-naming and rotation conventions.
"""

from .asf import read_amc, read_asf
from .bvh import read_bvh
from .gpmat import read_gpmat_mat
from .layout import PoseLayout
from .motion import Motion, load_motion
from .skeleton import Channel, Skeleton

__all__ = [
    "Channel",
    "Motion",
    "PoseLayout",
    "Skeleton",
    "load_motion",
    "read_amc",
    "read_asf",
    "read_bvh",
    "read_gpmat_mat",
]
