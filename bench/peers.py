"""Frame streams side by side: tcsm's map against Open3D's voxel maps on the same frames.

`tcsm bench --frames {bench,real,all}` fuses two kinds of stream and `--peers` puts Open3D 0.20's
tensor `VoxelBlockGrid` and its legacy `ScalableTSDFVolume` beside tcsm on the same frames in the
same run:

- **bench**: the map benchmark's stream (`tcsm.bench.frames`: the simulator's camera touring its
  apartment, 640x480, the `glee-like` segmentation noise), its first frames into a fresh map per
  pass. Most pixels land in voxels an earlier frame created.
- **real**: real Kinect frames (3DMatch seq-01 of the repository's `tests/data/3dmatch-sample`, or
  any recording `tcsm ingest` reads), depth 0.1-4 m, each pass into a fresh map: most of a pass's
  voxels are created by its first frame, so this stream measures voxel creation. The recordings
  carry no segmentation; each pixel gets the class of the 0.4 m world cube its point falls in
  (`REAL_CLASSES` classes, one confidence per cube), so labels are consistent across frames and
  change along surfaces as a segmenter's would.

Passes are interleaved (each pass runs every system once, in a rotating order), so a load that
comes and goes on a shared machine falls on all of them; read the ratios. Beside them, in the same
run: the key-computation lower bound (tcsm's `frame_keys` kernel alone: every pixel's voxel key,
one thread) and the cost of creating voxels (the same frame into a fresh map, then again into the
map that now holds its voxels).
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from tcsm.client.progress import Progress
from tcsm.schemas.camera import backproject
from tcsm.schemas.frame import Frame
from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings
from tcsm.server.reduction import frame_keys

REAL_FRAMES_DIR = Path(__file__).resolve().parents[1] / "tests" / "data" / "3dmatch-sample"
REAL_MIN_DEPTH_M = 0.1
REAL_MAX_DEPTH_M = 4.0  # a Kinect's reliable range
REAL_LABEL_CELL_M = 0.4
REAL_CLASSES = 12
BENCH_STREAM_FRAMES = 200
# Open3D's settings: 8^3 blocks (as tcsm's), a truncation of 8 voxels (VoxelBlockGrid's default).
VBG_BLOCK_RESOLUTION = 8
VBG_INITIAL_BLOCKS = 20_000  # the hash map grows beyond it when a stream needs more
TRUNCATION_VOXELS = 8.0
EMPTY_PEER_FRACTION = 0.1
INSTALL_PEERS = "pip install 'tcsm[peers]'  (Open3D, about 400 MB)"

WHAT_EACH_COMPUTES = {
    "tcsm": "the TCSM update per pixel (Eq. 1-2: a class -> confidence dictionary per voxel, hits, "
    "last "
    "seq) of the surface voxels every valid pixel falls in; the voxel keys in 8 row bands by a "
    "helper thread and the caller ahead of the pixel pass (2 threads), the pass on one",
    "VoxelBlockGrid": "Open3D tensor VoxelBlockGrid (CPU): TSDF + weight per voxel of the 8^3 "
    "blocks within "
    "the truncation band (8 voxels) of the frame's surface, voxel-centric (each voxel projected "
    "into the depth image); a float32 label attribute is allocated beside them, which Open3D's "
    "integrate kernel does not update (it has no semantic update)",
    "ScalableTSDFVolume": "Open3D legacy ScalableTSDFVolume (CPU): TSDF + weight in 16^3 volume "
    "units, units allocated from every 4th depth pixel, truncation 8 voxels, no labels",
}


class PeersMissing(RuntimeError):
    """`--peers` asked for without Open3D installed."""


def open3d_module():
    try:
        import open3d
    except ModuleNotFoundError:
        raise PeersMissing(
            f"--peers runs Open3D beside tcsm, and Open3D is not installed: {INSTALL_PEERS}"
        ) from None
    except ImportError as error:  # installed, but a library it links is not on this machine
        from tcsm.bench.system_libraries import missing_library_hint

        hint = missing_library_hint(error)
        raise PeersMissing(
            f"--peers runs Open3D beside tcsm, and Open3D is installed but cannot load ({error})"
            + (f": {hint}" if hint else "")
        ) from None
    return open3d


# ---------------------------------------------------------------------------------- streams
def real_frames(path: Path | str = REAL_FRAMES_DIR) -> list[Frame]:
    """The recording's frames with depth limited to 0.1-4 m and world-cube labels (see above)."""
    from tcsm.client.recordings import open_source

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"no real frames at {path}: pass --real-frames DIR (a 3DMatch, 7-Scenes, TUM or "
            "ScanNet folder, as `tcsm ingest` reads)"
        )
    frames = []
    for frame in open_source(path).frames():
        frame = replace(frame, min_depth_m=REAL_MIN_DEPTH_M, max_depth_m=REAL_MAX_DEPTH_M)
        labels, confidences = _world_cube_labels(frame)
        frames.append(replace(frame, labels=labels, confidences=confidences))
    return frames


def _world_cube_labels(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    points_W = backproject(frame.depth_m(), frame.intrinsics, frame.T_W_S)
    cube = np.floor(
        np.nan_to_num(points_W, nan=0.0, posinf=0.0, neginf=0.0) / REAL_LABEL_CELL_M
    ).astype(np.int64)
    mixed = (cube[..., 0] * 73856093) ^ (cube[..., 1] * 19349663) ^ (cube[..., 2] * 83492791)
    labels = (np.abs(mixed) % REAL_CLASSES).astype(np.uint16)
    confidences = (153 + np.abs(mixed // REAL_CLASSES) % 90).astype(np.uint8)  # 0.6 .. 0.95 of 255
    return labels, confidences


def bench_stream_frames(frames: int = BENCH_STREAM_FRAMES, seed: int = 0) -> list[Frame]:
    from tcsm.bench.frames import bench_house, frame_stream

    stream = frame_stream(bench_house(seed=seed))
    return [next(stream) for _ in range(frames)]


# ---------------------------------------------------------------------------------- systems
class TcsmSystem:
    name = "tcsm"

    def __init__(self, voxel_size_m: float) -> None:
        # the paper's update
        self.settings = MapSettings(
            voxel_size_m=voxel_size_m, free_space="off", depth_edge_ratio=0.0
        )

    def fresh(self) -> None:
        self.map = SemanticMap(self.settings)

    def integrate(self, frame: Frame) -> None:
        self.map.integrate(frame)

    def extract(self) -> int:
        return len(self.map.voxels())

    def size(self) -> dict:
        return {"voxels": self.map.n_voxels, "map_bytes": self.map.nbytes}


class VoxelBlockGridSystem:
    name = "VoxelBlockGrid"

    def __init__(self, voxel_size_m: float, o3d) -> None:
        self.o3d, self.voxel_size_m = o3d, voxel_size_m
        self.device = o3d.core.Device("CPU:0")
        self._inputs: dict[int, tuple] = {}

    def fresh(self) -> None:
        c = self.o3d.core
        self.grid = self.o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "label"),
            attr_dtypes=(c.float32, c.float32, c.float32),
            attr_channels=((1), (1), (1)),
            voxel_size=self.voxel_size_m,
            block_resolution=VBG_BLOCK_RESOLUTION,
            block_count=VBG_INITIAL_BLOCKS,
            device=self.device,
        )

    def prepare(self, frame: Frame):
        """Open3D's inputs of a frame, made once before any clock runs (as tcsm gets its Frame)."""
        key = id(frame)
        if key not in self._inputs:
            c = self.o3d.core
            depth = c.Tensor(_peer_depth_m(frame))
            K = frame.intrinsics
            intrinsic = c.Tensor(
                np.array([[K.fx, 0.0, K.cx], [0.0, K.fy, K.cy], [0.0, 0.0, 1.0]]), c.float64
            )
            extrinsic = c.Tensor(np.linalg.inv(frame.T_W_S), c.float64)  # world -> camera
            self._inputs[key] = (
                self.o3d.t.geometry.Image(depth),
                intrinsic,
                extrinsic,
                frame.max_depth_m,
            )
        return self._inputs[key]

    def integrate(self, frame: Frame) -> None:
        depth, intrinsic, extrinsic, depth_max = self.prepare(frame)
        blocks = self.grid.compute_unique_block_coordinates(
            depth, intrinsic, extrinsic, 1.0, depth_max, TRUNCATION_VOXELS
        )
        self.grid.integrate(blocks, depth, intrinsic, extrinsic, 1.0, depth_max, TRUNCATION_VOXELS)

    def extract(self) -> int:
        # every voxel integrated at least once (the default threshold, 3, leaves a 3-frame stream
        # empty, and Open3D 0.20 then fails setting the empty cloud's colours)
        return len(self.grid.extract_point_cloud(weight_threshold=1.0).point.positions)

    def size(self) -> dict:
        blocks = int(self.grid.hashmap().size())
        voxel_bytes = 3 * 4  # tsdf, weight, label: float32 each
        key_bytes = 3 * 4  # a block's int32 index
        block_bytes = VBG_BLOCK_RESOLUTION**3 * voxel_bytes + key_bytes
        # map_bytes counts the blocks in use only; Open3D allocates its capacity up front
        return {
            "voxels": blocks * VBG_BLOCK_RESOLUTION**3,
            "blocks": blocks,
            "map_bytes": blocks * block_bytes,
            "allocated_bytes": int(self.grid.hashmap().capacity()) * block_bytes,
        }


class ScalableTSDFSystem:
    name = "ScalableTSDFVolume"

    def __init__(self, voxel_size_m: float, o3d) -> None:
        self.o3d, self.voxel_size_m = o3d, voxel_size_m
        self._inputs: dict[int, tuple] = {}

    def fresh(self) -> None:
        integration = self.o3d.pipelines.integration
        self.volume = integration.ScalableTSDFVolume(
            voxel_length=self.voxel_size_m,
            sdf_trunc=TRUNCATION_VOXELS * self.voxel_size_m,
            color_type=integration.TSDFVolumeColorType.NoColor,
        )

    def prepare(self, frame: Frame):
        key = id(frame)
        if key not in self._inputs:
            geometry = self.o3d.geometry
            depth = geometry.Image(_peer_depth_m(frame))
            colour = geometry.Image(np.zeros((*frame.depth.shape, 3), np.uint8))
            rgbd = geometry.RGBDImage.create_from_color_and_depth(
                colour,
                depth,
                depth_scale=1.0,
                depth_trunc=frame.max_depth_m,
                convert_rgb_to_intensity=False,
            )
            K = frame.intrinsics
            intrinsic = self.o3d.camera.PinholeCameraIntrinsic(
                K.width, K.height, K.fx, K.fy, K.cx, K.cy
            )
            self._inputs[key] = (rgbd, intrinsic, np.linalg.inv(frame.T_W_S))
        return self._inputs[key]

    def integrate(self, frame: Frame) -> None:
        self.volume.integrate(*self.prepare(frame))

    def extract(self) -> int:
        return len(self.volume.extract_point_cloud().points)

    def size(self) -> dict:
        return {}


def _peer_depth_m(frame: Frame) -> np.ndarray:
    """Depth in metres, 0 where tcsm counts a pixel invalid (Open3D's convention for no reading)."""
    depth = frame.depth_m().astype(np.float32)
    valid = np.isfinite(depth) & (depth >= frame.min_depth_m) & (depth <= frame.max_depth_m)
    return np.ascontiguousarray(np.where(valid, depth, np.float32(0.0)))


# ---------------------------------------------------------------------------------- the bench
def compare_stream(
    stream: str,
    frames: list[Frame],
    voxel_size_m: float,
    *,
    passes: int,
    peers: bool,
    progress: bool = True,
) -> dict:
    """Every system over the whole stream, fresh maps each pass, passes interleaved; per-frame
    times, map sizes, extraction, and tcsm's key bound and creation cost, as a dict."""
    systems: list = [TcsmSystem(voxel_size_m)]
    if peers:
        o3d = open3d_module()
        systems += [VoxelBlockGridSystem(voxel_size_m, o3d), ScalableTSDFSystem(voxel_size_m, o3d)]
        for system in systems[1:]:
            for frame in frames:
                system.prepare(frame)
    times: dict[str, list[float]] = {s.name: [] for s in systems}
    extract_ms: dict[str, list[float]] = {s.name: [] for s in systems}
    sizes: dict[str, dict] = {}
    keys_ms: list[float] = []
    keys = np.empty(max(f.depth.size for f in frames), dtype=np.int64)
    bar = Progress(
        total=passes + 1,
        desc=f"{stream} {voxel_size_m:.2f} m",
        unit="run",
        enabled=progress,
        leave=False,
    )
    for warm_up in (True, False):  # the first pass compiles and warms every system, untimed
        for repetition in range(1 if warm_up else passes):
            order = systems[repetition % len(systems) :] + systems[: repetition % len(systems)]
            for system in order:
                system.fresh()
                for frame in frames:
                    start = time.perf_counter()
                    system.integrate(frame)
                    if not warm_up:
                        times[system.name].append(time.perf_counter() - start)
                start = time.perf_counter()
                points = system.extract()
                if not warm_up:
                    extract_ms[system.name].append((time.perf_counter() - start) * 1e3)
                sizes[system.name] = {**system.size(), "points_extracted": points}
            for frame in frames:
                start = time.perf_counter()
                frame_keys(frame, voxel_size_m, keys[: frame.depth.size])
                if not warm_up:
                    keys_ms.append((time.perf_counter() - start) * 1e3)
            bar.update(1)
    bar.close()
    ms = {name: float(np.median(t) * 1e3) for name, t in times.items()}
    row = {
        "stream": stream,
        "voxel_size_m": voxel_size_m,
        "frames": len(frames),
        "passes": passes,
        "pixels_per_frame": int(frames[0].depth.size),
        "ms_per_frame": ms,
        "ms_per_frame_p90": {name: float(np.percentile(t, 90) * 1e3) for name, t in times.items()},
        "extract_ms": {name: float(np.median(t)) for name, t in extract_ms.items()},
        "sizes": sizes,
        "key_bound_ms": float(np.median(keys_ms)),
        "tcsm_over_key_bound": ms["tcsm"] / float(np.median(keys_ms)),
        "creation": creation_cost(frames, voxel_size_m, repeats=max(3, passes)),
        "what_each_computes": {s.name: WHAT_EACH_COMPUTES[s.name] for s in systems},
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
    }
    if peers:
        tcsm_size = sizes["tcsm"]
        # A peer whose surface holds under a tenth of tcsm's surface voxels did not fuse the frames:
        # reported, not compared. (Open3D 0.20's pip wheel: ScalableTSDFVolume keeps almost
        # nothing, 11 points of the real frames at 0.05 m where VoxelBlockGrid extracts 3,816, and
        # none of a flat wall at 1 m, where UniformTSDFVolume gives 1,064.)
        row["empty_peers"] = [
            name
            for name in ms
            if name != "tcsm"
            and sizes[name]["points_extracted"] < EMPTY_PEER_FRACTION * tcsm_size["voxels"]
        ]
        row["ratios"] = {
            name: {
                "ms_per_frame": ms["tcsm"] / ms[name],
                "extract": row["extract_ms"]["tcsm"] / row["extract_ms"][name],
                **(
                    {"map_bytes": tcsm_size["map_bytes"] / sizes[name]["map_bytes"]}
                    if sizes[name].get("map_bytes")
                    else {}
                ),
            }
            for name in ms
            if name != "tcsm" and name not in row["empty_peers"]
        }
    return row


def creation_cost(frames: list[Frame], voxel_size_m: float, *, repeats: int) -> dict:
    """Per frame of the stream (up to 8, spread along it): integrate it into a fresh map (it
    creates every voxel it touches, and the pools grow from their initial size), then again into
    that map (it creates none). Medians over frames and repeats, and their ratio."""
    settings = MapSettings(voxel_size_m=voxel_size_m, free_space="off", depth_edge_ratio=0.0)
    chosen = frames[:: max(1, len(frames) // 8)][:8]
    creating, existing, created = [], [], []
    for _ in range(repeats):
        for frame in chosen:
            semantic_map = SemanticMap(settings)
            for times in (creating, existing):  # the first creates every voxel, the second none
                start = time.perf_counter()
                semantic_map.integrate(frame)
                times.append(time.perf_counter() - start)
            created.append(semantic_map.n_voxels)
    return {
        "frames": len(chosen),
        "creating_ms": float(np.median(creating) * 1e3),
        "existing_ms": float(np.median(existing) * 1e3),
        "voxels_created": int(np.median(created)),
        "ratio": float(np.median(creating) / np.median(existing)),
    }


def _ratio(ratios: dict, name: str, field: str = "ms_per_frame") -> str:
    return f"{ratios[name][field]:.2f}" if field in ratios.get(name, {}) else "(empty map)"


def format_peers(rows: list[dict]) -> str:
    lines = []
    peers = any("ratios" in row for row in rows)
    if peers:
        lines += [
            "| frames | voxel | tcsm ms/frame | VoxelBlockGrid ms/frame | ScalableTSDF ms/frame | "
            "tcsm / VBG | "
            "tcsm / ScalableTSDF | map memory tcsm / VBG | all voxels / VBG extract_point_cloud | "
            "key bound ms (tcsm / bound) | creating / existing (voxels) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
    else:
        lines += [
            "| frames | voxel | tcsm ms/frame | key bound ms (tcsm / bound) | creating / existing "
            "(voxels) |",
            "|---|---|---|---|---|",
        ]
    for row in rows:
        ms, creation = row["ms_per_frame"], row["creation"]
        stream = f"{row['stream']}, {row['frames']} frames x {row['passes']}"
        bound = f"{row['key_bound_ms']:.2f} ({row['tcsm_over_key_bound']:.1f}x)"
        create = f"{creation['ratio']:.2f} ({creation['voxels_created']:,})"
        if peers:
            ratios = row["ratios"]
            lines.append(
                f"| {stream} | {row['voxel_size_m']:.2f} m | {ms['tcsm']:.2f} | "
                f"{ms['VoxelBlockGrid']:.2f} | "
                f"{ms['ScalableTSDFVolume']:.2f} | {_ratio(ratios, 'VoxelBlockGrid')} | "
                f"{_ratio(ratios, 'ScalableTSDFVolume')} | "
                f"{_ratio(ratios, 'VoxelBlockGrid', 'map_bytes')} | "
                f"{_ratio(ratios, 'VoxelBlockGrid', 'extract')} | {bound} | {create} |"
            )
        else:
            lines.append(
                f"| {stream} | {row['voxel_size_m']:.2f} m | {ms['tcsm']:.2f} | {bound} | {create} "
                "|"
            )
    names = {name: text for row in rows for name, text in row["what_each_computes"].items()}
    lines += ["", "What each computes:"] + [f"- {name}: {text}" for name, text in names.items()]
    empty = sorted({name for row in rows for name in row.get("empty_peers", [])})
    if empty:
        lines.append(
            f"- not compared, {', '.join(empty)}: its map stayed (nearly) empty, under a tenth of "
            "tcsm's surface voxels extracted, so it did not do the work it was timed on"
        )
    return "\n".join(lines)
