"""The shared vocabulary of tcsm: camera model, frames, voxel indexing, voxel observations, codecs.

Everything both the server and the agents need lives here; it depends on numpy, pydantic and
msgpack only (and, lazily, zenoh for the session configs of `tcsm.schemas.zenoh_config`).
"""

from tcsm.schemas.camera import Intrinsics, PoseError, validate_pose
from tcsm.schemas.frame import UNLABELED, Frame, ObservationError
from tcsm.schemas.voxels import RULES, VoxelObservation

__all__ = [
    "RULES",
    "UNLABELED",
    "Frame",
    "Intrinsics",
    "ObservationError",
    "PoseError",
    "VoxelObservation",
    "validate_pose",
]
