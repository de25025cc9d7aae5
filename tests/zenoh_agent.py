"""An agent in its own process: posts the crash-test stream to a map over zenoh, then prints a
JSON line with its acknowledgements.

    python tests/zenoh_agent.py ENDPOINT MAP FIRST COUNT [--voxels] [--put]

--voxels voxelizes locally (MapClient.post_voxels); --put sends best-effort puts on
tcsm/<map>/obs/<agent> instead of acknowledged ingests (and prints no seqs).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import store_child  # noqa: E402

from tcsm.client import MapClient  # noqa: E402
from tcsm.schemas import keys  # noqa: E402
from tcsm.schemas.codec import packb  # noqa: E402


def main(endpoint: str, map_id: str, first: int, count: int, flags: list[str]) -> None:
    with MapClient.zenoh(connect=[endpoint]) as client:
        seqs = []
        for i in range(first, first + count):
            frame = store_child.stream_frame(i)
            if "--put" in flags:
                client.transport.session.put(
                    keys.observations(map_id, frame.agent_id), packb(frame.to_wire())
                )
            elif "--voxels" in flags:
                seqs.append(client.post_voxels(map_id, frame).seq)
            else:
                seqs.append(client.post_frame(map_id, frame).seq)
        print(json.dumps({"seqs": seqs}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5:])
