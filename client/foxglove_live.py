"""`tcsm foxglove MAP` (this module: `tcsm.client.foxglove_live`): a live map in Foxglove, from the
server's delta stream, and an MCAP file of it.

A `MapReplica` follows the map over zenoh (its snapshot, then every delta); a few times a second,
when the map's seq has moved, it is logged to a Foxglove WebSocket server (foxglove-sdk; open
Foxglove, "Open connection", `ws://HOST:PORT`) and, with `--save FILE.mcap`, to an MCAP file:
- `/tcsm/voxels` (foxglove.PointCloud): every voxel's centre, its class colour from the palette
  (`red`, `green`, `blue`, `alpha`), its `label` (class id) and `confidence`;
- `/tcsm/objects` (foxglove.SceneUpdate): all earlier entities deleted, then each object as an
  entity `object/<id>` with a translucent cube over its box and its label name above it;
- `/tcsm/agents` (foxglove.SceneUpdate): each agent as `agent/<id>`: an arrow at its camera's
  pose (along the camera's view), its trail as a line strip in its colour, its name;
- `/tf` (foxglove.FrameTransforms): `map` -> `tcsm/<agent>` for every agent with a pose.
Everything is in the frame `map` (tcsm's W). `--once` logs the map as it is and stops (with
`--save` and `--no-server`: an MCAP export of the map). Needs the foxglove extra:
`pip install 'tcsm[foxglove]'`.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np

from tcsm.client.map_client import MapClient
from tcsm.client.replica import MapReplica
from tcsm.client.transports import TcsmError
from tcsm.schemas.palette import colour_table
from tcsm.schemas.zenoh_config import DEFAULT_SERVER_ENDPOINT

FOXGLOVE_MISSING = "tcsm foxglove needs the foxglove-sdk package: pip install 'tcsm[foxglove]'"
FRAME_ID = "map"
TOPICS = ("/tcsm/voxels", "/tcsm/objects", "/tcsm/agents", "/tf")
DEFAULT_PORT = 8765  # Foxglove's default WebSocket port
OBJECT_ALPHA = 0.4
TEXT_SIZE_M = 0.15
# PointCloud fields: (name, offset, numpy type); point stride 24 bytes
POINT_FIELDS = (
    ("x", 0, "<f4"),
    ("y", 4, "<f4"),
    ("z", 8, "<f4"),
    ("red", 12, "u1"),
    ("green", 13, "u1"),
    ("blue", 14, "u1"),
    ("alpha", 15, "u1"),
    ("label", 16, "<u4"),
    ("confidence", 20, "<f4"),
)
POINT_STRIDE = 24


def _timestamp(stamp_ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(sec=stamp_ns // 1_000_000_000, nsec=stamp_ns % 1_000_000_000)


def _pose(xyz, q_xyzw=(0.0, 0.0, 0.0, 1.0)):
    from foxglove.messages import Pose, Quaternion, Vector3

    return Pose(
        position=Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
        orientation=Quaternion(
            x=float(q_xyzw[0]), y=float(q_xyzw[1]), z=float(q_xyzw[2]), w=float(q_xyzw[3])
        ),
    )


def _colour(rgb, alpha: float = 1.0):
    from foxglove.messages import Color

    return Color(r=rgb[0] / 255.0, g=rgb[1] / 255.0, b=rgb[2] / 255.0, a=float(alpha))


def point_dtype() -> np.dtype:
    return np.dtype(
        {
            "names": [f for f, _, _ in POINT_FIELDS],
            "formats": [t for _, _, t in POINT_FIELDS],
            "offsets": [o for _, o, _ in POINT_FIELDS],
            "itemsize": POINT_STRIDE,
        }
    )


def voxel_cloud(
    index: np.ndarray,
    label: np.ndarray,
    confidence: np.ndarray,
    names: dict[int, str],
    voxel_size_m: float,
    stamp_ns: int,
):
    """A foxglove.PointCloud of voxels (index (N, 3), label, confidence): fields POINT_FIELDS."""
    from foxglove.messages import PackedElementField, PackedElementFieldNumericType, PointCloud

    kinds = {
        "<f4": PackedElementFieldNumericType.Float32,
        "u1": PackedElementFieldNumericType.Uint8,
        "<u4": PackedElementFieldNumericType.Uint32,
    }
    points = np.zeros(len(index), point_dtype())
    centres = (np.asarray(index, np.float64) + 0.5) * voxel_size_m
    points["x"], points["y"], points["z"] = centres[:, 0], centres[:, 1], centres[:, 2]
    label = np.asarray(label, np.int64)
    table = colour_table(names, missing=(64, 64, 64))
    rgb = np.full((len(label), 3), 64, np.uint8)
    known = label < len(table)
    rgb[known] = table[label[known]]
    points["red"], points["green"], points["blue"], points["alpha"] = (
        rgb[:, 0],
        rgb[:, 1],
        rgb[:, 2],
        255,
    )
    points["label"] = label
    points["confidence"] = confidence
    fields = [
        PackedElementField(name=name, offset=offset, type=kinds[kind])
        for name, offset, kind in POINT_FIELDS
    ]
    return PointCloud(
        timestamp=_timestamp(stamp_ns),
        frame_id=FRAME_ID,
        pose=_pose((0, 0, 0)),
        point_stride=POINT_STRIDE,
        fields=fields,
        data=points.tobytes(),
    )


def object_scene(objects, names: dict[int, str], stamp_ns: int):
    """A foxglove.SceneUpdate of an objects answer: every earlier entity deleted, then each object's
    box (translucent, its class colour) and label name."""
    from foxglove.messages import (
        CubePrimitive,
        SceneEntity,
        SceneEntityDeletion,
        SceneEntityDeletionType,
        SceneUpdate,
        TextPrimitive,
        Vector3,
    )

    table = colour_table(names, missing=(64, 64, 64))
    entities = []
    for k, o in enumerate(objects.objects):
        low, high = np.asarray(o.bbox_min_W, float), np.asarray(o.bbox_max_W, float)
        rgb = table[o.label] if o.label < len(table) else (64, 64, 64)
        size = np.maximum(high - low, 1e-3)
        name = o.label_name or f"class-{o.label}"
        entities.append(
            SceneEntity(
                timestamp=_timestamp(stamp_ns),
                frame_id=FRAME_ID,
                id=f"object/{o.object_id if o.object_id is not None else k}",
                cubes=[
                    CubePrimitive(
                        pose=_pose((low + high) / 2),
                        size=Vector3(x=size[0], y=size[1], z=size[2]),
                        color=_colour(rgb, OBJECT_ALPHA),
                    )
                ],
                texts=[
                    TextPrimitive(
                        pose=_pose(
                            ((low[0] + high[0]) / 2, (low[1] + high[1]) / 2, high[2] + TEXT_SIZE_M)
                        ),
                        billboard=True,
                        font_size=TEXT_SIZE_M,
                        scale_invariant=False,
                        color=_colour((255, 255, 255)),
                        text=f"{name} {o.max_confidence:.2f}",
                    )
                ],
            )
        )
    return SceneUpdate(
        deletions=[
            SceneEntityDeletion(
                timestamp=_timestamp(stamp_ns), type=SceneEntityDeletionType.All, id=""
            )
        ],
        entities=entities,
    )


def _quaternion_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return float(x), float(y), float(z), float(w)


def agent_scene(agents, stamp_ns: int):
    """A foxglove.SceneUpdate of the agents answer: per agent an arrow along its camera's view (the
    optical z axis), its trail in its colour and its name."""
    from foxglove.messages import (
        ArrowPrimitive,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        SceneEntity,
        SceneUpdate,
        TextPrimitive,
    )

    entities = []
    for agent in agents.agents:
        arrows, texts, lines = [], [], []
        if agent.T_W_S is not None:
            T = np.asarray(agent.T_W_S, float)
            forward = T[:3, 2]  # the optical axis; the arrow points along its own +x
            yaw = float(np.arctan2(forward[1], forward[0]))
            pitch = float(-np.arcsin(np.clip(forward[2], -1.0, 1.0)))
            R = _rotation_zy(yaw, pitch)
            arrows.append(
                ArrowPrimitive(
                    pose=_pose(T[:3, 3], _quaternion_xyzw(R)),
                    shaft_length=0.4,
                    shaft_diameter=0.05,
                    head_length=0.15,
                    head_diameter=0.12,
                    color=_colour(agent.colour),
                )
            )
            texts.append(
                TextPrimitive(
                    pose=_pose(T[:3, 3] + [0.0, 0.0, 0.3]),
                    billboard=True,
                    font_size=TEXT_SIZE_M,
                    scale_invariant=False,
                    color=_colour(agent.colour),
                    text=agent.agent_id,
                )
            )
        if len(agent.trail_W) >= 2:
            lines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip,
                    pose=_pose((0, 0, 0)),
                    thickness=0.05,
                    scale_invariant=False,
                    points=[Point3(x=p[0], y=p[1], z=p[2]) for p in agent.trail_W],
                    color=_colour(agent.colour),
                )
            )
        entities.append(
            SceneEntity(
                timestamp=_timestamp(stamp_ns),
                frame_id=FRAME_ID,
                id=f"agent/{agent.agent_id}",
                arrows=arrows,
                lines=lines,
                texts=texts,
            )
        )
    return SceneUpdate(entities=entities)


def _rotation_zy(yaw: float, pitch: float) -> np.ndarray:
    cz, sz, cy, sy = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return Rz @ Ry


def agent_transforms(agents, stamp_ns: int):
    """A foxglove.FrameTransforms: map -> tcsm/<agent> at each agent's camera pose."""
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3

    out = []
    for agent in agents.agents:
        if agent.T_W_S is None:
            continue
        T = np.asarray(agent.T_W_S, float)
        x, y, z, w = _quaternion_xyzw(T[:3, :3])
        out.append(
            FrameTransform(
                timestamp=_timestamp(stamp_ns),
                parent_frame_id=FRAME_ID,
                child_frame_id=f"tcsm/{agent.agent_id}",
                translation=Vector3(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                rotation=Quaternion(x=x, y=y, z=z, w=w),
            )
        )
    return FrameTransforms(transforms=out)


class FoxgloveChannels:
    """The four channels in one foxglove context (a server and an MCAP writer record it)."""

    def __init__(self, context) -> None:
        from foxglove.channels import FrameTransformsChannel, PointCloudChannel, SceneUpdateChannel

        self.voxels = PointCloudChannel("/tcsm/voxels", context=context)
        self.objects = SceneUpdateChannel("/tcsm/objects", context=context)
        self.agents = SceneUpdateChannel("/tcsm/agents", context=context)
        self.tf = FrameTransformsChannel("/tf", context=context)

    def log(
        self,
        client: MapClient,
        map_id: str,
        state: dict,
        names: dict[int, str],
        voxel_size_m: float,
    ) -> int:
        """One map state (a replica's voxels at a seq) on every channel; the number of voxels."""
        stamp_ns = time.time_ns()
        self.voxels.log(
            voxel_cloud(
                state["index"], state["label"], state["confidence"], names, voxel_size_m, stamp_ns
            ),
            log_time=stamp_ns,
        )
        self.objects.log(object_scene(client.objects(map_id), names, stamp_ns), log_time=stamp_ns)
        agents = client.agents(map_id)
        self.agents.log(agent_scene(agents, stamp_ns), log_time=stamp_ns)
        self.tf.log(agent_transforms(agents, stamp_ns), log_time=stamp_ns)
        return len(state["label"])


def _say(line: str) -> None:
    # at once, into a pipe too: the address line is what a user or a script waits for
    print(line, flush=True)


def stream(
    map_id: str,
    *,
    connect: list[str],
    token: str | None = None,
    host: str = "127.0.0.1",
    port: int | None = DEFAULT_PORT,
    save: str | None = None,
    every_s: float = 0.5,
    for_s: float | None = None,
    once: bool = False,
    progress=_say,
) -> int:
    """Serve (port None: no server) and/or record (`save`) the map each time its seq moves, for
    `for_s` seconds (None: until interrupted; `once`: the first state only); the states logged."""
    import foxglove

    context = foxglove.Context()
    channels = FoxgloveChannels(context)
    subscribed = threading.Event()

    class Listener(foxglove.ServerListener):
        # a newcomer gets the map as it is, not the next change
        def on_subscribe(self, client, channel) -> None:
            subscribed.set()

    server = (
        foxglove.start_server(
            name=f"tcsm {map_id}", host=host, port=port, context=context, server_listener=Listener()
        )
        if port is not None
        else None
    )
    writer = foxglove.open_mcap(save, allow_overwrite=True, context=context) if save else None
    if server is not None:
        progress(
            f"tcsm foxglove: {map_id} on ws://{host}:{server.port} (Foxglove: Open connection)"
        )
    logged, last_seq, names = 0, -1, {}
    started = time.monotonic()
    client = MapClient.zenoh(connect=connect, token=token)
    try:
        voxel_size_m = client.stats(map_id).voxel_size_m
        with client, MapReplica(map_id, connect=connect, token=token) as replica:
            # the map as it is first (its snapshot), not the replica's empty start
            replica.wait_for(client.stats(map_id).seq, timeout_s=30.0)
            while for_s is None or time.monotonic() - started < for_s:
                state = replica.voxels()
                if state["seq"] != last_seq or subscribed.is_set():
                    subscribed.clear()
                    last_seq = state["seq"]
                    names = client.labels(map_id)
                    count = channels.log(client, map_id, state, names, voxel_size_m)
                    logged += 1
                    progress(f"tcsm foxglove: {map_id} at seq {last_seq}, {count} voxels")
                    if once:
                        break
                time.sleep(every_s)
    finally:
        if writer is not None:
            writer.close()
        if server is not None:
            server.stop()
    return logged


def run(args: argparse.Namespace) -> int:
    try:
        import foxglove  # noqa: F401 - only to say what is missing before connecting
    except ImportError:
        print(FOXGLOVE_MISSING, file=sys.stderr)
        return 2
    if args.no_server and not args.save:
        print(
            "tcsm foxglove: --no-server needs --save FILE.mcap (else nothing would see the map)",
            file=sys.stderr,
        )
        return 2
    try:
        logged = stream(
            args.map,
            connect=args.connect or [DEFAULT_SERVER_ENDPOINT],
            token=args.token,
            host=args.host,
            port=None if args.no_server else args.port,
            save=args.save,
            every_s=args.every_s,
            for_s=args.for_s,
            once=args.once,
        )
    except TcsmError as error:
        print(f"tcsm foxglove: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    print(f"tcsm foxglove: {logged} map states logged" + (f" to {args.save}" if args.save else ""))
    return 0


def register(subparsers) -> None:
    import os

    parser = subparsers.add_parser(
        "foxglove",
        help="a live map in Foxglove (WebSocket) or an MCAP file of it",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument("map", metavar="MAP", help="the map to show")
    parser.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"the server's zenoh endpoint (repeatable; default {DEFAULT_SERVER_ENDPOINT})",
    )
    parser.add_argument(
        "--token",
        default=os.environ.get("TCSM_TOKEN"),
        help="the access token (default $TCSM_TOKEN)",
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="the WebSocket server's address (default 127.0.0.1; "
        "0.0.0.0 for Foxglove on another machine)",
    )
    parser.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help=f"its port (default {DEFAULT_PORT}; 0: any free port, printed)",
    )
    parser.add_argument(
        "--no-server", action="store_true", help="no WebSocket server (with --save: a file only)"
    )
    parser.add_argument(
        "--save",
        default=None,
        metavar="FILE.mcap",
        help="also record the channels to this MCAP file",
    )
    parser.add_argument(
        "--every-s",
        type=float,
        default=0.5,
        help="how often to look for a new map state (default 0.5)",
    )
    parser.add_argument(
        "--for-s", type=float, default=None, help="stop after this long (default: until Ctrl-C)"
    )
    parser.add_argument("--once", action="store_true", help="log the map as it is now and stop")
    parser.set_defaults(func=run)
