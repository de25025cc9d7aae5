"""Recordings as streams of `Frame`s, for `tcsm ingest` and for a user's loop: RGB-D dataset
folders (TUM RGB-D, 7-Scenes / 3DMatch, ScanNet exports, tcsm's own layout) and ROS bags, read
with no glue.

    from tcsm.client.recordings import open_source

    source = open_source("rgbd_dataset_freiburg1_xyz")     # the format is detected from the path
    for frame in source.frames():                            # tcsm.schemas.Frame, geometry only
        client.post_frame("office", frame)
    source.skipped                                           # Counter: reason -> frames skipped

One module per format (`tum`, `sevenscenes`, `scannet`, `folder`, `rosbag`), what they share in
`base` (the `Source` protocol, `SourceOptions`, `SourceError`, depth PNGs, poses,
`FolderSource`), and the table that maps a format's name to its reader in `formats` (`FORMATS`,
`detect`, `open_source`, `register_format`). Importing this package imports no ROS library:
rosbags is imported when a bag is opened.
"""

from tcsm.client.recordings.base import LabelMap, Skips, Source, SourceError, SourceOptions
from tcsm.client.recordings.formats import FORMATS, Format, detect, open_source, register_format

__all__ = [
    "FORMATS",
    "Format",
    "LabelMap",
    "Skips",
    "Source",
    "SourceError",
    "SourceOptions",
    "detect",
    "open_source",
    "register_format",
]
