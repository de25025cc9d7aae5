"""The rate of `tcsm ingest`'s path (read a folder, voxelize, post through MapClient) into a fresh
`tcsm serve`, against the same frames read beforehand and posted from memory, and the folder
reading alone: the measurement behind docs/PERFORMANCE.md "Ingest from a folder".

    python scripts/ingest_rate.py --frames 30 --dir /tmp/ingest-rate

The folder is tests/data/3dmatch-sample's three real 640x480 Kinect frames, repeated in tcsm's
own layout to `--frames` frames (each its own agent_seq, so none is a duplicate).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from PIL import Image

from tcsm.client import MapClient
from tcsm.client.ingest import ingest
from tcsm.client.local import LocalServer
from tcsm.client.recordings import open_source

SAMPLE = Path(__file__).resolve().parent.parent / "tests" / "data" / "3dmatch-sample"


def write_folder(folder: Path, n_frames: int) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    K = np.loadtxt(SAMPLE / "camera-intrinsics.txt")
    (folder / "intrinsics.json").write_text(
        json.dumps(
            {
                "fx": K[0, 0],
                "fy": K[1, 1],
                "cx": K[0, 2],
                "cy": K[1, 2],
                "width": 640,
                "height": 480,
            }
        )
    )
    for n in range(n_frames):
        i = n % 3
        Image.open(SAMPLE / "seq-01" / f"frame-{i:06d}.depth.png").save(
            folder / f"f{n:05d}-depth.png"
        )
        (folder / f"f{n:05d}-pose.txt").write_text(
            (SAMPLE / "seq-01" / f"frame-{i:06d}.pose.txt").read_text()
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument(
        "--dir", type=Path, required=True, help="where the folder and the database go"
    )
    args = parser.parse_args()
    folder = args.dir / "room"
    write_folder(folder, args.frames)
    with LocalServer(args.dir / "rate.db") as server, MapClient.http(server.url) as client:
        # numba
        ingest(
            open_source(folder, agent_id="warm-up", stride=max(1, args.frames // 2)),
            client,
            "warm-up",
        )
        start = time.perf_counter()
        ingest(open_source(folder, agent_id="folder"), client, "from-folder")
        folder_s = time.perf_counter() - start
        start = time.perf_counter()
        frames = list(open_source(folder, agent_id="memory").frames())
        read_s = time.perf_counter() - start
        client.create_map("from-memory")
        start = time.perf_counter()
        for frame in frames:
            client.post_voxels("from-memory", frame)
        memory_s = time.perf_counter() - start
    print(
        f"{args.frames} frames of 640x480: from the folder {args.frames / folder_s:.1f} frames/s; "
        "the same "
        f"frames from memory {args.frames / memory_s:.1f} frames/s; reading the folder alone "
        f"{args.frames / read_s:.0f} frames/s"
    )


if __name__ == "__main__":
    main()
