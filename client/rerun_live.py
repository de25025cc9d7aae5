"""`tcsm rerun MAP` (this module: `tcsm.client.rerun_live`): a live map in a rerun viewer, from the
server's delta stream.

A `MapReplica` follows the map over zenoh (its snapshot, then every delta); a few times a second,
when the map's seq has moved, the voxels are logged to rerun on the `seq` timeline (points of their
class: the palette as an annotation context, each point with its confidence), and the agents'
positions and trails from the agents answer. The viewer is spawned (rerun-sdk ships it), or reached
at `--viewer URL`, or the stream is saved to `--save FILE.rrd`. `--for-s` stops it after that long
(default: until Ctrl-C). Needs the rerun extra: `pip install 'tcsm[rerun]'`."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from tcsm.client.map_client import MapClient
from tcsm.client.replica import MapReplica
from tcsm.client.transports import TcsmError
from tcsm.schemas.rerun_log import log_classes, log_voxels
from tcsm.schemas.zenoh_config import DEFAULT_SERVER_ENDPOINT

RERUN_MISSING = "tcsm rerun needs the rerun-sdk package: pip install 'tcsm[rerun]'"
DEFAULT_ENDPOINT = DEFAULT_SERVER_ENDPOINT


def stream(
    map_id: str,
    recording,
    *,
    connect: list[str],
    token: str | None = None,
    every_s: float = 0.5,
    for_s: float | None = None,
    progress=print,
) -> int:
    """Log the map to `recording` (a rerun RecordingStream) each time its seq moves, for `for_s`
    seconds (None: until interrupted); the number of map states logged."""
    import rerun as rr

    client = MapClient.zenoh(connect=connect, token=token)
    logged, names, last_seq, entities = 0, None, -1, set()
    started = time.monotonic()
    voxel_size_m = client.stats(map_id).voxel_size_m
    with client, MapReplica(map_id, connect=connect, token=token) as replica:
        try:
            while for_s is None or time.monotonic() - started < for_s:
                state = replica.voxels()
                if state["seq"] != last_seq:
                    last_seq = state["seq"]
                    labels = client.labels(map_id)
                    if labels != names:  # a class registered since: name and colour it
                        names = labels
                        log_classes(recording, names)
                    recording.set_time("seq", sequence=last_seq)
                    centres = (state["index"].astype(np.float64) + 0.5) * voxel_size_m
                    entities = log_voxels(
                        recording,
                        centres,
                        state["label"],
                        state["confidence"],
                        names,
                        voxel_size_m,
                        static=False,
                        previous=entities,
                    )
                    for agent in client.agents(map_id).agents:
                        entity = f"map/agents/{agent.agent_id}"
                        if agent.trail_W:
                            recording.log(
                                f"{entity}/trail",
                                rr.LineStrips3D([agent.trail_W], colors=[agent.colour]),
                            )
                            recording.log(
                                entity,
                                rr.Points3D(
                                    [agent.trail_W[-1]],
                                    colors=[agent.colour],
                                    radii=0.15,
                                    labels=[agent.agent_id],
                                ),
                            )
                    logged += 1
                    progress(f"tcsm rerun: {map_id} at seq {last_seq}, {len(centres)} voxels")
                time.sleep(every_s)
        except KeyboardInterrupt:
            pass
    return logged


def run(args: argparse.Namespace) -> int:
    try:
        import rerun as rr
    except ImportError:
        print(f"tcsm rerun: {RERUN_MISSING}", file=sys.stderr)
        return 1
    recording = rr.RecordingStream("tcsm", recording_id=f"tcsm-live-{args.map}")
    if args.save:
        recording.save(args.save)
    elif args.viewer:
        recording.connect_grpc(args.viewer)
    else:
        recording.spawn()
    try:
        count = stream(
            args.map,
            recording,
            connect=args.connect or [DEFAULT_ENDPOINT],
            token=args.token,
            every_s=args.every_s,
            for_s=args.for_s,
            progress=(lambda line: print(line, file=sys.stderr, flush=True))
            if not args.quiet
            else (lambda _: None),
        )
    except TcsmError as error:
        print(f"tcsm rerun: {error}", file=sys.stderr)
        return 1
    finally:
        recording.flush()
        recording.disconnect()
    print(
        f"tcsm rerun: logged {count} states of map {args.map}"
        + (f" to {args.save}" if args.save else ""),
        file=sys.stderr,
    )
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "rerun",
        help="follow a live map in a rerun viewer (pip install 'tcsm[rerun]')",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument("map", help="the map to follow")
    parser.add_argument(
        "--connect",
        action="append",
        help=f"the server's zenoh endpoint (default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--token", default=None, help="an access token, for a server with a tokens file"
    )
    sink = parser.add_mutually_exclusive_group()
    sink.add_argument(
        "--save", metavar="FILE.rrd", help="save the stream to a recording instead of a viewer"
    )
    sink.add_argument(
        "--viewer",
        metavar="URL",
        help="a running viewer's gRPC URL (rerun+http://127.0.0.1:9876/proxy)",
    )
    parser.add_argument(
        "--every-s", type=float, default=0.5, help="how often to look for a new seq (default 0.5)"
    )
    parser.add_argument(
        "--for-s", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)"
    )
    parser.add_argument("--quiet", action="store_true", help="no line per logged state")
    parser.set_defaults(func=run)
