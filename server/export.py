"""`tcsm export` and `tcsm import`: a map out of the store as a PLY point cloud, a rerun recording
or a SQLite file, and a SQLite export back into a store.

All read the database with their own connection, so they work while a server writes it (WAL): the
PLY and the recording hold the map as the database holds it (blocks plus replayed log), the SQLite
export is a consistent snapshot taken through SQLite's backup API."""

from __future__ import annotations

import argparse
import sqlite3
import sys
from pathlib import Path

import numpy as np

from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.palette import UNLABELED_GREY, agent_colour, colour_table
from tcsm.schemas.rerun_log import log_classes, log_voxels
from tcsm.server.map import SemanticMap
from tcsm.server.objects import find_objects
from tcsm.server.store import DEFAULT_PATH, Store, StoreError, read_map
from tcsm.server.store.claim import Claim
from tcsm.server.store.schema import read_state

FORMATS = ("ply", "sqlite", "rrd")
RERUN_MISSING = "a rerun recording needs the rerun-sdk package: pip install 'tcsm[rerun]'"
PER_MAP_TABLES = ("labels", "blocks", "observations", "agents", "objects")
# int32 labels: Open3D's tensor reader drops ushort properties; int32 is read by it, trimesh and
# plyfile.
PLY_DTYPE = np.dtype(
    [
        ("x", "<f8"),
        ("y", "<f8"),
        ("z", "<f8"),
        ("label", "<i4"),
        ("confidence", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
    ]
)


def write_ply(semantic_map: SemanticMap, path: Path, names: dict[int, str]) -> int:
    """Every voxel centre with its label, confidence and class colour (`tcsm.schemas.palette`), as
    binary PLY with the class names in the header's comments; the count."""
    cloud = semantic_map.voxels()
    vertices = np.empty(len(cloud), PLY_DTYPE)
    for axis, name in enumerate("xyz"):
        vertices[name] = cloud.centers_W[:, axis]
    vertices["label"] = cloud.label
    vertices["confidence"] = cloud.confidence
    table = np.vstack(
        [colour_table(names, missing=UNLABELED_GREY), np.array([UNLABELED_GREY], np.uint8)]
    )
    rows = np.where(
        cloud.label == UNLABELED, len(table) - 1, np.minimum(cloud.label, len(table) - 2)
    )
    colours = table[rows]
    for axis, name in enumerate(("red", "green", "blue")):
        vertices[name] = colours[:, axis]
    classes = "".join(
        f"comment class {class_id} {name}\n" for class_id, name in sorted(names.items())
    )
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"comment tcsm map, voxel_size_m {semantic_map.settings.voxel_size_m}, seq "
        f"{semantic_map.seq}\n"
        f"comment label {UNLABELED} = geometry without a class; the class names follow as 'class "
        f"<id> <name>'\n{classes}element vertex {len(vertices)}\n"
        "property double x\nproperty double y\nproperty double z\nproperty int label\nproperty "
        "float confidence\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as out:
        out.write(header.encode("utf-8"))
        out.write(vertices.tobytes())
    return len(vertices)


def write_rrd(
    semantic_map: SemanticMap, path: Path, names: dict[int, str], agents=(), *, map_id: str = "map"
) -> int:
    """A rerun recording of the map (`rerun-sdk`, the `rerun` extra): the voxels as
    `tcsm.schemas.rerun_log` draws them (a point entity per class, the palette's names and
    colours, each point's confidence), the objects as labelled boxes, each agent's last pose as a
    point and an arrow along its heading, in a Z-up world frame; the count of voxels."""
    try:
        import rerun as rr
    except ImportError as error:
        raise ImportError(RERUN_MISSING) from error
    cloud = semantic_map.voxels()
    recording = rr.RecordingStream("tcsm", recording_id=f"{map_id}-seq-{semantic_map.seq}")
    recording.save(str(path))
    log_classes(recording, names)
    log_voxels(
        recording,
        cloud.centers_W,
        cloud.label,
        cloud.confidence,
        names,
        semantic_map.settings.voxel_size_m,
        static=True,
    )
    objects = find_objects(semantic_map)
    if objects:
        low = np.array([o.bbox_min_W for o in objects])
        high = np.array([o.bbox_max_W for o in objects])
        recording.log(
            "map/objects",
            rr.Boxes3D(
                centers=(low + high) / 2,
                half_sizes=(high - low) / 2,
                class_ids=[o.label for o in objects],
                labels=[f"{names.get(o.label, o.label)} {o.max_confidence:.2f}" for o in objects],
            ),
            static=True,
        )
    for k, agent in enumerate(sorted(agents, key=lambda a: a.agent_id)):
        if agent.T_W_S is None:
            continue
        T = np.asarray(agent.T_W_S, float)
        entity = f"map/agents/{agent.agent_id}"
        recording.log(
            entity,
            rr.Points3D([T[:3, 3]], colors=[agent_colour(k)], radii=0.15, labels=[agent.agent_id]),
            rr.Arrows3D(origins=[T[:3, 3]], vectors=[0.5 * T[:3, 2]], colors=[agent_colour(k)]),
            static=True,
        )
    recording.flush()
    recording.disconnect()
    return len(cloud)


def export_sqlite(db_path: Path, map_id: str | None, out_path: Path) -> None:
    """A consistent snapshot of the database (through the backup API), reduced to one map if asked,
    without the server's signing key (a store that opens the file makes its own)."""
    if out_path.exists():
        raise FileExistsError(f"{out_path} exists; choose another file or remove it")
    source = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    target = sqlite3.connect(out_path)
    try:
        source.backup(target)
        # the server's signing key is its alone: whoever holds it can sign as the server
        with target:
            target.execute("DELETE FROM server")
        if map_id is not None:
            if target.execute("SELECT 1 FROM maps WHERE id = ?", (map_id,)).fetchone() is None:
                raise KeyError(f"no map {map_id!r} in {db_path}")
            with target:
                for table in PER_MAP_TABLES:
                    target.execute(f"DELETE FROM {table} WHERE map_id != ?", (map_id,))
                target.execute("DELETE FROM maps WHERE id != ?", (map_id,))
        target.execute("VACUUM")  # the deleted rows' pages too
    except BaseException:
        target.close()
        out_path.unlink(missing_ok=True)
        raise
    finally:
        source.close()
    target.close()


def import_sqlite(
    db_path: Path, source_path: Path, map_id: str | None, as_id: str | None
) -> list[str]:
    """Copy maps (all, or one, optionally renamed) of an exported file into a database that no
    server has open (DatabaseInUse naming the server otherwise: it would not see the imported maps,
    and its checkpoints would write over them)."""
    Store(db_path).close()  # creates or upgrades the schema, refuses a newer one
    Store(source_path).close()
    claim = Claim(db_path)  # held while this writes, so that no server starts meanwhile
    connection = sqlite3.connect(db_path)
    try:
        connection.execute("ATTACH DATABASE ? AS source", (f"file:{source_path}?mode=ro",))
        ids = [r[0] for r in connection.execute("SELECT id FROM source.maps ORDER BY id")]
        if map_id is not None:
            if map_id not in ids:
                raise KeyError(
                    f"no map {map_id!r} in {source_path}; maps: {', '.join(ids) or 'none'}"
                )
            ids = [map_id]
        if as_id is not None and len(ids) != 1:
            raise ValueError("--as renames one map: give --map too")
        imported = []
        with connection:
            for source_id in ids:
                new_id = as_id or source_id
                if connection.execute("SELECT 1 FROM main.maps WHERE id = ?", (new_id,)).fetchone():
                    raise StoreError(
                        f"map {new_id!r} exists in {db_path}; import it --as another id"
                    )
                for table in ("maps", *PER_MAP_TABLES):
                    key = "id" if table == "maps" else "map_id"
                    columns = [r[1] for r in connection.execute(f"PRAGMA main.table_info({table})")]
                    select = ", ".join("?" if c == key else c for c in columns)
                    connection.execute(
                        f"INSERT INTO main.{table} ({', '.join(columns)}) SELECT {select} "
                        f"FROM source.{table} WHERE {key} = ?",
                        (new_id, source_id),
                    )
                imported.append(new_id)
        return imported
    finally:
        connection.close()
        claim.release()


def run_export(args: argparse.Namespace) -> int:
    db_path, out_path = Path(args.db), Path(args.output)
    if not db_path.exists():
        print(f"tcsm export: no database {db_path}", file=sys.stderr)
        return 1
    try:
        if args.format == "ply":
            connection = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
            try:
                semantic_map, _ = read_map(connection, args.map)
                names = dict(
                    connection.execute(
                        "SELECT class_id, name FROM labels WHERE map_id = ? AND name IS NOT NULL",
                        (args.map,),
                    )
                )
            finally:
                connection.close()
            count = write_ply(semantic_map, out_path, names)
            print(
                f"{count} voxels of map {args.map!r} (seq {semantic_map.seq}) written to "
                f"{out_path}",
                file=sys.stderr,
            )
        elif args.format == "rrd":
            connection = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
            try:
                state = read_state(connection, args.map)
            finally:
                connection.close()
            count = write_rrd(
                state.map, out_path, state.labels, state.agents.values(), map_id=args.map
            )
            print(
                f"{count} voxels of map {args.map!r} (seq {state.map.seq}) written to {out_path} "
                f"(open it with `rerun {out_path}`)",
                file=sys.stderr,
            )
        else:
            export_sqlite(db_path, args.map, out_path)
            print(
                f"snapshot of {'map ' + repr(args.map) if args.map else 'every map'} written to "
                f"{out_path}",
                file=sys.stderr,
            )
    except (KeyError, FileExistsError, StoreError, sqlite3.Error, ImportError) as error:
        print(
            f"tcsm export: {error.args[0] if isinstance(error, KeyError) else error}",
            file=sys.stderr,
        )
        return 1
    return 0


def run_import(args: argparse.Namespace) -> int:
    source = Path(args.file)
    if not source.exists():
        print(f"tcsm import: no file {source}", file=sys.stderr)
        return 1
    try:
        imported = import_sqlite(Path(args.db), source, args.map, args.as_id)
    except (KeyError, ValueError, StoreError, sqlite3.Error) as error:
        print(
            f"tcsm import: {error.args[0] if isinstance(error, KeyError) else error}",
            file=sys.stderr,
        )
        return 1
    print(f"imported map(s) {', '.join(imported)} into {args.db}", file=sys.stderr)
    return 0


def register_export(subparsers) -> None:
    parser = subparsers.add_parser(
        "export",
        help="write a map as a PLY point cloud, a rerun recording or a SQLite snapshot",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument("--db", default=DEFAULT_PATH, help=f"the database (default {DEFAULT_PATH})")
    parser.add_argument(
        "--map",
        help="the map to export (required for ply and rrd; sqlite exports every map without it)",
    )
    parser.add_argument(
        "--format",
        choices=FORMATS,
        default="ply",
        help="ply (default), rrd (a rerun recording: pip install 'tcsm[rerun]') or sqlite",
    )
    parser.add_argument("-o", "--output", required=True, help="the file to write")
    parser.set_defaults(
        func=lambda args: (
            run_export(args)
            if args.map or args.format == "sqlite"
            else parser.error(f"--map is required for --format {args.format}")
        )
    )


def register_import(subparsers) -> None:
    parser = subparsers.add_parser(
        "import",
        help="copy maps from a `tcsm export --format sqlite` file into a database",
        description=import_sqlite.__doc__,
    )
    parser.add_argument("file", help="the exported SQLite file")
    parser.add_argument(
        "--db", default=DEFAULT_PATH, help=f"the database to import into (default {DEFAULT_PATH})"
    )
    parser.add_argument("--map", help="import only this map")
    parser.add_argument("--as", dest="as_id", help="import the map under this id")
    parser.set_defaults(func=run_import)
