"""`tcsm bench`: the map rows of the paper's Table 5, measured on rendered frames of furnished
rooms.

This module is the command line: its options, which benchmark runs, the machine it ran on and the
JSON report. The map's figures are measured by `tcsm.bench.map`; `--http`, `--zenoh`, `--dashboard`
and `--fleet` run `tcsm.bench.http`, `tcsm.bench.zenoh`, `tcsm.bench.dashboard` and
`tcsm.bench.fleet` instead."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

from tcsm.bench.map import (
    PAPER_VOXELS,
    bench_flatness,
    bench_free_space,
    bench_store,
    bench_voxel_size,
    format_table,
)


def machine() -> dict:
    import numba

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "platform": platform.platform(),
    }


def resident_bytes() -> int | None:
    try:
        import psutil
    except ImportError:
        return None
    return int(psutil.Process().memory_info().rss)


def _voxel_sizes(text: str) -> list[float]:
    try:
        sizes = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"voxel sizes must be numbers separated by commas, got {text!r}"
        ) from None
    if not sizes or any(not 0.005 <= s <= 1.0 for s in sizes):
        raise argparse.ArgumentTypeError(f"voxel sizes must be in [0.005, 1] metres, got {text!r}")
    return sizes


def _count(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not 0.1 <= value <= 3600:
        raise argparse.ArgumentTypeError(f"must be in [0.1, 3600] seconds, got {value}")
    return value


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="measure the map: update per frame, queries, memory (the paper's Table 5 rows)",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument(
        "--voxel-sizes",
        type=_voxel_sizes,
        default=None,
        help="comma-separated voxel sizes in metres (default 0.02,0.05,0.08,0.10; with --frames or "
        "--peers 0.05,0.02)",
    )
    parser.add_argument(
        "--max-frames",
        type=_count(1),
        default=800,
        help="stop a voxel size after this many frames even below its voxel count "
        "(default 800: about two tours of the apartment)",
    )
    parser.add_argument(
        "--reference-frames",
        type=_count(0),
        default=2,
        help="frames to time the literal reference implementation on, per voxel size (default 2)",
    )
    parser.add_argument(
        "--flat-voxels",
        type=_count(0),
        default=1_200_000,
        help="voxels of the large map in the cost-vs-map-size check at 0.05 m; 0 skips it "
        "(default 1200000)",
    )
    parser.add_argument(
        "--probe-frames",
        type=_count(1),
        default=30,
        help="frames timed in the cost-vs-map-size check (default 30)",
    )
    parser.add_argument(
        "--store",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also stream each voxel size through the store (durable frames/s, file bytes per "
        "voxel, restart time); --no-store skips it",
    )
    parser.add_argument(
        "--store-dir",
        default=".",
        help="where the store benchmark writes its databases (default .)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the apartment and the noise (default 0)"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="a short run: 0.05 and 0.10 m, 1 reference frame, a 400k-voxel large map",
    )
    parser.add_argument(
        "--http",
        action="store_true",
        help="instead, measure the REST service over loopback: a real `tcsm serve`, frame "
        "acknowledgement latency, query latency, 4 clients at once (databases in --store-dir)",
    )
    parser.add_argument(
        "--zenoh",
        action="store_true",
        help="instead, measure the zenoh bus: a real `tcsm serve`, acknowledgement-to-delta "
        "latency, voxel observations per second from 4 clients, queries over zenoh beside REST",
    )
    parser.add_argument(
        "--dashboard",
        action="store_true",
        help="instead, measure the dashboard in Chromium: a 188k-voxel map's first draw, updates "
        "drawn per second with 4 agents streaming (needs playwright and chromium)",
    )
    parser.add_argument(
        "--fleet",
        action="store_true",
        help="instead, a fleet's load with faults: agents posting over REST and zenoh at once, a "
        "dashboard watching, heavy queries, replicas following, the server SIGKILLed and "
        "restarted; checks that no acknowledged observation is lost (databases in --store-dir)",
    )
    parser.add_argument(
        "--fleet-agents",
        type=_count(1),
        default=16,
        help="agents of --fleet, half over REST, half over zenoh (default 16)",
    )
    parser.add_argument(
        "--fleet-kills", type=_count(0), default=10, help="SIGKILLs of --fleet (default 10)"
    )
    parser.add_argument(
        "--fleet-kill-every-s",
        type=_seconds,
        default=6.0,
        help="mean seconds of load between --fleet's kills (default 6)",
    )
    parser.add_argument(
        "--noisy",
        action="store_true",
        help="instead, measure readers against the writer on a noisy 2M-voxel map built from voxel "
        "observations: the objects query cold and warm, checkpoints, ingest latency alone and "
        "beside a heavy query and checkpoints (database in --store-dir; --quick: 300k voxels)",
    )
    parser.add_argument(
        "--fleet-capacity",
        action="store_true",
        help="instead, a server's fleet capacity: N agents post whole frames and voxel "
        "observations at a set total rate over REST and zenoh, and the search finds the highest "
        "rate acknowledged with p99 under 100 ms and nothing lost, with the server's and the "
        "agents' cores and the server's time per stage, each configuration on a server of its "
        "own in --store-dir, whose disk is probed first (an acknowledgement waits for an fsync: "
        "a disk that stalls fails every rate, and each failing trial's slow commits are "
        "counted) (tcsm.bench.capacity; --quick: 1 and 4 agents, 3 s trials)",
    )
    parser.add_argument(
        "--capacity-agents",
        type=lambda text: tuple(_count(1)(n) for n in text.split(",")),
        default=(1, 4, 16, 64),
        metavar="N,N,...",
        help="the fleet sizes of --fleet-capacity (default 1,4,16,64)",
    )
    parser.add_argument(
        "--readers",
        action="store_true",
        help="instead, ingest latency over REST and zenoh while 8 clients ask for the heaviest "
        "queries (topdown, layers of the whole map) of a 4M-voxel map, without and with "
        "admission by cost (database in --store-dir; --quick: 1M voxels)",
    )
    parser.add_argument(
        "--frames",
        choices=("bench", "real", "all"),
        default=None,
        help="instead, fuse frame streams with fresh maps, passes interleaved: `bench` (the "
        "apartment stream's first --stream-frames frames), `real` (real Kinect frames, "
        "creation-heavy: see --real-frames) or `all`; with the key-computation bound and the "
        "cost of creating voxels (default with --peers: all)",
    )
    parser.add_argument(
        "--peers",
        action="store_true",
        help="with --frames: run Open3D's VoxelBlockGrid and ScalableTSDFVolume on the same frames "
        "in the same run and report ratios (needs the extra: pip install 'tcsm[peers]')",
    )
    parser.add_argument(
        "--real-frames",
        metavar="DIR",
        default=None,
        help="the recording --frames real replays (any folder `tcsm ingest` reads; default the "
        "repository's tests/data/3dmatch-sample: three frames of 3DMatch seq-01)",
    )
    parser.add_argument(
        "--passes",
        type=_count(1),
        default=5,
        help="timed passes of --frames over each stream, interleaved across systems (default 5)",
    )
    parser.add_argument(
        "--stream-frames",
        type=_count(1),
        default=200,
        help="frames of the bench stream in --frames bench (default 200)",
    )
    parser.add_argument(
        "--json", metavar="PATH", help="also write the results as JSON to PATH ('-' for stdout)"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tcsm.bench.frames import bench_house

    if args.noisy:  # no rendering: the map is built from voxel observations
        from tcsm.bench.noisy import bench_noisy

        directory = Path(args.store_dir)
        directory.mkdir(parents=True, exist_ok=True)
        row = bench_noisy(
            directory,
            target_voxels=300_000 if args.quick else 2_000_000,
            seed=args.seed,
            progress=lambda line: print(line, file=sys.stderr),
        )
        _write_json(
            args.json,
            {"command": "tcsm " + " ".join(sys.argv[1:]), "machine": machine(), "noisy": row},
        )
        return 0

    if args.readers:
        from tcsm.bench.readers import bench_readers, format_readers

        directory = Path(args.store_dir)
        directory.mkdir(parents=True, exist_ok=True)
        row = bench_readers(
            directory, target_voxels=1_000_000 if args.quick else 4_000_000, seed=args.seed
        )
        print(format_readers(row))
        _write_json(
            args.json,
            {"command": "tcsm " + " ".join(sys.argv[1:]), "machine": machine(), "readers": row},
        )
        return 0

    if args.frames or args.peers:
        return _frames_bench(args)
    voxel_sizes = args.voxel_sizes or [0.02, 0.05, 0.08, 0.10]
    reference_frames, flat_voxels, probe_frames = (
        args.reference_frames,
        args.flat_voxels,
        args.probe_frames,
    )
    if args.quick:
        voxel_sizes, reference_frames, flat_voxels, probe_frames = [0.05, 0.10], 1, 400_000, 10
    progress = True  # tcsm.client.progress: a bar on a terminal, plain lines in a log
    result: dict = {"command": "tcsm " + " ".join(sys.argv[1:]), "machine": machine()}
    if args.fleet:  # synthetic observations: no frames to render
        from tcsm.bench.fleet import format_fleet, run_fleet

        directory = Path(args.store_dir)
        directory.mkdir(parents=True, exist_ok=True)
        kills, every_s = (3, 3.0) if args.quick else (args.fleet_kills, args.fleet_kill_every_s)
        result["fleet"] = row = run_fleet(
            directory,
            agents=args.fleet_agents,
            kills=kills,
            kill_every_s=every_s,
            seed=args.seed,
            progress=progress,
        )
        print(format_fleet(row))
        _write_json(args.json, result)
        return 1 if row["violations"] else 0
    house = bench_house(seed=args.seed)
    if args.fleet_capacity:
        from tcsm.bench.capacity import format_capacity, run_capacity

        directory = Path(args.store_dir)
        directory.mkdir(parents=True, exist_ok=True)
        agents, trial_s = ((1, 4), 3.0) if args.quick else (args.capacity_agents, 5.0)
        result["capacity"] = row = run_capacity(
            house, directory, agents=agents, trial_s=trial_s, progress=progress
        )
        print(format_capacity(row))
        _write_json(args.json, result)
        return 0
    result.update(rows=[], flatness=None, store=[])
    if args.dashboard or args.zenoh or args.http:
        name, row, report = _service_bench(args, house, progress)
        result[name] = row
        print(report)
        _write_json(args.json, result)
        return 0
    built_at_5cm = None
    for voxel_size_m in voxel_sizes:
        row, semantic_map = bench_voxel_size(
            house,
            voxel_size_m,
            max_frames=args.max_frames,
            reference_frames=reference_frames,
            query_repeats=20,
            progress=progress,
        )
        result["rows"].append(row)
        print(
            f"{voxel_size_m:.2f} m: {row['voxels']} voxels after {row['frames']} frames, "
            f"{row['update_ms_median']:.2f} ms per frame",
            file=sys.stderr,
        )
        if abs(voxel_size_m - 0.05) < 1e-9:
            built_at_5cm = semantic_map
        del semantic_map
    if flat_voxels > 0:
        if built_at_5cm is None:
            row, built_at_5cm = bench_voxel_size(
                house,
                0.05,
                max_frames=args.max_frames,
                reference_frames=0,
                query_repeats=1,
                progress=progress,
            )
        result["flatness"] = bench_flatness(
            house,
            built_at_5cm,
            small_voxels=PAPER_VOXELS[0.10],
            large_voxels=flat_voxels,
            probe_frames=probe_frames,
            progress=progress,
        )
        result["flatness_decay"] = bench_flatness(
            house,
            built_at_5cm,
            small_voxels=PAPER_VOXELS[0.10],
            large_voxels=flat_voxels,
            probe_frames=probe_frames,
            progress=progress,
            free_space="decay",
        )
    result["free_space"] = row = bench_free_space(
        house, 0.05, frames=60 if args.quick else 200, progress=progress
    )
    print(
        f"free space 0.05 m: off {row['off_ms_median']:.2f} ms, decay {row['decay_ms_median']:.2f} "
        f"ms per frame ({row['ratio']:.2f}x), a new map's (decay, labels dropped at depth edges) "
        f"{row['default_ms_median']:.2f} ms ({row['default_ratio']:.2f}x)",
        file=sys.stderr,
    )
    if args.store:
        directory = Path(args.store_dir)
        directory.mkdir(parents=True, exist_ok=True)
        for voxel_size_m in voxel_sizes:
            row = bench_store(
                house, voxel_size_m, directory, max_frames=args.max_frames, progress=progress
            )
            result["store"].append(row)
            print(
                f"store {voxel_size_m:.2f} m: {row['durable_frames_per_s']:.0f} durable frames/s, "
                f"{row['file_bytes_per_voxel']:.1f} file bytes/voxel, restart "
                f"{row['restart_s']:.2f} s (databases in {directory})",
                file=sys.stderr,
            )
    result["resident_bytes"] = resident_bytes()
    print(format_table(result))
    _write_json(args.json, result)
    return 0


def _frames_bench(args: argparse.Namespace) -> int:
    """--frames / --peers: the streams side by side (tcsm.bench.peers)."""
    from tcsm.bench import peers

    if args.peers:
        try:
            peers.open3d_module()
        except peers.PeersMissing as missing:
            print(f"tcsm bench: {missing}", file=sys.stderr)
            return 1
    which = args.frames or "all"
    streams = {}
    if which in ("real", "all"):
        try:
            streams["real"] = peers.real_frames(args.real_frames or peers.REAL_FRAMES_DIR)
        except (FileNotFoundError, ValueError) as error:
            print(f"tcsm bench: {error}", file=sys.stderr)
            return 1
    if which in ("bench", "all"):
        streams["bench"] = peers.bench_stream_frames(args.stream_frames, seed=args.seed)
    passes = 1 if args.quick else args.passes
    result = {"command": "tcsm " + " ".join(sys.argv[1:]), "machine": machine(), "frames": []}
    for voxel_size_m in args.voxel_sizes or [0.05, 0.02]:
        for name, frames in streams.items():
            row = peers.compare_stream(name, frames, voxel_size_m, passes=passes, peers=args.peers)
            result["frames"].append(row)
            print(
                f"{name} {voxel_size_m:.2f} m: tcsm {row['ms_per_frame']['tcsm']:.2f} ms per frame"
                + "".join(
                    f", {other} {ms:.2f}"
                    for other, ms in row["ms_per_frame"].items()
                    if other != "tcsm"
                ),
                file=sys.stderr,
            )
    print(peers.format_peers(result["frames"]))
    _write_json(args.json, result)
    return 0


def _service_bench(args: argparse.Namespace, house, progress: bool) -> tuple[str, dict, str]:
    """The one of --dashboard, --zenoh and --http asked for (in that order): its name, its
    results and its report."""
    directory = Path(args.store_dir)
    directory.mkdir(parents=True, exist_ok=True)
    if args.dashboard:
        from tcsm.bench.dashboard import bench_dashboard, format_dashboard

        row = bench_dashboard(
            house,
            directory,
            max_frames=args.max_frames,
            progress=progress,
            reloads=2 if args.quick else 5,
            stream_s=5.0 if args.quick else 10.0,
        )
        return "dashboard", row, format_dashboard(row)
    if args.zenoh:
        from tcsm.bench.zenoh import bench_zenoh, format_zenoh

        row = bench_zenoh(house, directory, frames=40 if args.quick else 200, progress=progress)
        return "zenoh", row, format_zenoh(row)
    from tcsm.bench.http import bench_http, format_http

    row = bench_http(
        house,
        directory,
        max_frames=args.max_frames,
        progress=progress,
        concurrent_frames=40 if args.quick else 160,
        query_repeats=5 if args.quick else 20,
    )
    return "http", row, format_http(row)


def _write_json(destination: str | None, result: dict) -> None:
    if not destination:
        return
    text = json.dumps(result, indent=2)
    if destination == "-":
        print(text)
    else:
        Path(destination).write_text(text + "\n")
        print(f"results written to {destination}", file=sys.stderr)
