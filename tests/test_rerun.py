"""`tcsm rerun MAP`: a live map streamed to rerun from the delta stream, read back with rerun's
API."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import rerun.chunk
import store_child
from server_process import ServerProcess, free_port

from tcsm.client import MapClient


def test_the_live_map_grows_in_the_recording_as_frames_arrive(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = ServerProcess(tmp_path / "tcsm.db", "--zenoh-listen", endpoint)
    out = tmp_path / "live.rrd"
    try:
        with MapClient.http(server.url) as client:
            client.create_map("home", voxel_size_m=store_child.SETTINGS.voxel_size_m)
            client.register_labels("home", store_child.NAMES)
            client.post_frame("home", store_child.stream_frame(0))
            follower = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "tcsm.schemas.cli",
                    "rerun",
                    "home",
                    "--connect",
                    endpoint,
                    "--save",
                    str(out),
                    "--for-s",
                    "12",
                    "--every-s",
                    "0.2",
                ],
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            # Frames arrive while it follows: once it has logged the map as it is (loading rerun and
            # connecting take a few seconds, more on a loaded machine).
            said_first = []
            for line in follower.stdout:
                said_first.append(line)
                if " at seq " in line:
                    break
            for i in range(1, 5):
                time.sleep(1.5)
                client.post_frame("home", store_child.stream_frame(i))
            final = client.stats("home")
            said, _ = follower.communicate(timeout=60)
            said = "".join(said_first) + said
            assert follower.returncode == 0, said
    finally:
        server.stop()
    assert f"to {out}" in said
    points_at: dict[int, int] = {}  # seq -> voxels logged at it, over the classes' entities
    for chunk in rerun.chunk.RrdReader(out).store().stream():
        if not str(chunk.entity_path).startswith("/map/voxels/"):
            continue
        batch = chunk.to_record_batch()
        (positions,) = [n for n in batch.schema.names if n.endswith("positions")]
        for row, seq in enumerate(batch.column("seq").to_pylist()):
            points_at[seq] = points_at.get(seq, 0) + len(batch.column(positions)[row])
    states = list(points_at.items())
    states.sort()
    assert len(states) >= 3, states  # the map logged as it grew, not once
    assert [s for s, _ in states] == sorted({s for s, _ in states})
    assert states[-1] == (final.seq, final.voxels), (states, final)
    assert states[0][1] < states[-1][1]  # it grew
    assert np.all(np.diff([n for _, n in states]) >= 0)
