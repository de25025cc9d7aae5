"""The ingest rate of a rosbag2 into a server against the same frames posted from memory, so the
bag's reading and decoding overhead is visible (docs/PERFORMANCE.md, "Recordings in").

    python scripts/bench_rosbag_ingest.py [--frames 60] [--storage mcap]

The bag is the test suite's (tests/ros_samples.py: the three real Kinect frames of
tests/data/3dmatch-sample, repeated with later stamps and the same poses, depth 16UC1, labels
mono8, confidences 32FC1, /tf interpolated), written with rosbags' writer. Each run posts into a
fresh map of one `tcsm serve` (REST, a temporary database) through `tcsm.client.ingest.ingest`,
the code of `tcsm ingest`; "from memory" posts the frames the bag gave, already decoded, with the
same call.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

# the bag and its frames are the test suite's, so the figure is of what the tests check
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import ros_samples as rs  # noqa: E402

from tcsm.client import MapClient  # noqa: E402
from tcsm.client.ingest import ingest  # noqa: E402
from tcsm.client.local import LocalServer  # noqa: E402
from tcsm.client.recordings import LabelMap  # noqa: E402
from tcsm.client.recordings.rosbag import RosbagSource  # noqa: E402


class MemorySource:
    """Frames already in memory, as a Source."""

    format, path = "memory", Path("memory")

    def __init__(self, frames) -> None:
        self._frames, self.skipped = frames, {}

    def __len__(self) -> int:
        return len(self._frames)

    def frames(self):
        return iter(self._frames)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--storage", choices=["sqlite3", "mcap"], default="mcap")
    args = parser.parse_args()
    sample = rs.sample_frames()
    frames = [
        replace(sample[i % 3], stamp_ns=rs.FIRST_STAMP_NS + i * rs.FRAME_PERIOD_NS)
        for i in range(args.frames)
    ]
    labels = LabelMap({i: name for i, name in enumerate(rs.CLASS_NAMES)})
    with tempfile.TemporaryDirectory() as tmp:
        bag = rs.write_bag(Path(tmp) / "bag", args.storage, rs.sample_messages(frames))
        size_mb = bag.stat().st_size / 1e6
        started = time.perf_counter()
        decoded = list(RosbagSource(bag).frames())
        read_s = time.perf_counter() - started
        with LocalServer(Path(tmp) / "tcsm.db") as server, MapClient.http(server.url) as client:
            # compiles the reduction
            ingest(MemorySource(decoded[:3]), client, "warm-up", label_map=labels)
            rates = {}
            for name, source in (
                ("from memory", MemorySource(decoded)),
                ("from the bag", RosbagSource(bag)),
                ("from memory again", MemorySource(decoded)),
                ("from the bag again", RosbagSource(bag)),
            ):
                map_id = name.replace(" ", "-")
                summary = ingest(source, client, map_id, label_map=labels)
                assert summary.frames == args.frames, summary
                rates[name] = summary.frames / summary.elapsed_s
    print(f"{args.frames} frames of 640x480, {args.storage} bag of {size_mb:.0f} MB")
    print(f"reading and decoding the bag alone: {args.frames / read_s:.1f} frames/s")
    for name, rate in rates.items():
        print(f"ingest {name}: {rate:.1f} frames/s")


if __name__ == "__main__":
    main()
