"""`tcsm sim`: make a house, look at it from above, render a view, list episodes.

A SCENE argument is a tcsm scene file (`tcsm sim house -o FILE` writes one), a ProcTHOR house
JSON (with `--assets` pointing at ProcTHOR's asset database), `seed:N` for the procedural
apartment of seed N, or `seed:N:large` for the large home of seed N
(`tcsm.agent.sim.scene_spec.load_scene` reads them).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from tcsm.agent.sim.generator import HOUSE_KINDS, generate_house
from tcsm.agent.sim.procthor import load_house
from tcsm.agent.sim.scene import CATEGORIES, Scene, SceneFormatError
from tcsm.agent.sim.scene_spec import load_scene


def top_down_png(scene: Scene, out: Path) -> None:
    """Rooms (by type), walls, doors and objects (by category, named) seen from above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from tcsm.agent.sim.simulator import PALETTE

    low, high = scene.bounds_xy()
    size = high - low
    fig, ax = plt.subplots(figsize=(max(6.0, size[0] * 0.8), max(5.0, size[1] * 0.8)))
    types = sorted({r.type for r in scene.rooms})
    for room in scene.rooms:
        shade = 0.92 - 0.08 * types.index(room.type) / max(1, len(types) - 1)
        ax.add_patch(
            Polygon(room.polygon, closed=True, facecolor=(shade, shade, 0.96), edgecolor="none")
        )
        centre = room.polygon.mean(axis=0)
        ax.text(
            centre[0],
            centre[1],
            room.type.replace("_", " "),
            ha="center",
            va="center",
            fontsize=9,
            color="0.45",
        )
    for wall in scene.walls:
        ax.plot(*np.stack([wall.start, wall.end]).T, color="0.15", lw=2.5, solid_capstyle="butt")
        direction = (wall.end - wall.start) / max(wall.length_m, 1e-9)
        for a, b in wall.openings:
            door = np.stack([wall.start + direction * a, wall.start + direction * b])
            ax.plot(*door.T, color="white", lw=3.5)
    for obj in scene.objects:
        colour = PALETTE[CATEGORIES.index(obj.category) % len(PALETTE)] / 255.0
        for k in range(0, len(obj.footprint_corners()), 4):
            corners = obj.footprint_corners()[k : k + 4]
            ax.add_patch(Polygon(corners, closed=True, facecolor=colour, edgecolor="0.2", lw=0.5))
        if obj.category != "object":
            centre = obj.footprint_corners().mean(axis=0)
            ax.text(
                centre[0],
                centre[1],
                obj.category.replace("_", " "),
                ha="center",
                va="center",
                fontsize=6,
            )
    ax.set_xlim(low[0] - 0.5, high[0] + 0.5)
    ax.set_ylim(low[1] - 0.5, high[1] + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{scene.name}: {len(scene.rooms)} rooms, {len(scene.objects)} objects")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def view_files(view, labels: np.ndarray, prefix: Path) -> list[Path]:
    """A rendered view as a frame of tcsm's folder layout (docs/DATA.md "Getting real data in"), so
    that
    `tcsm ingest` reads it: PREFIX-depth.png (16-bit millimetres, 0 = nothing), PREFIX-labels.png
    (16-bit class ids), PREFIX-pose.txt (T_W_S), and beside them intrinsics.json and labels.json;
    plus pictures for people: PREFIX-depth-colour.png, PREFIX-rgb.png, PREFIX-labels-colour.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from tcsm.agent.sim.simulator import CAMERA, MAX_DEPTH_M, PALETTE
    from tcsm.schemas.frame import UNLABELED

    prefix = Path(prefix)
    paths = [
        Path(f"{prefix}-{name}")
        for name in (
            "depth.png",
            "labels.png",
            "pose.txt",
            "depth-colour.png",
            "rgb.png",
            "labels-colour.png",
        )
    ]
    paths += [prefix.parent / "intrinsics.json", prefix.parent / "labels.json"]
    depth_mm = np.clip(np.round(np.nan_to_num(view.depth_m, nan=0.0) * 1000.0), 0, 65535).astype(
        np.uint16
    )
    Image.fromarray(depth_mm).save(paths[0])
    Image.fromarray(labels.astype(np.uint16)).save(paths[1])
    np.savetxt(paths[2], view.T_W_S, fmt="%.9f")
    depth = np.where(view.depth_m > 0, view.depth_m, np.nan)
    plt.imsave(paths[3], depth, cmap="viridis", vmin=0.0, vmax=MAX_DEPTH_M)
    plt.imsave(paths[4], view.rgb)
    coloured = np.where((labels == UNLABELED)[..., None], 0, PALETTE[labels % len(PALETTE)]).astype(
        np.uint8
    )
    plt.imsave(paths[5], coloured)
    paths[6].write_text(json.dumps({**CAMERA.as_dict(), "depth_scale": 1000}, indent=1))
    paths[7].write_text(json.dumps({str(i): name for i, name in enumerate(CATEGORIES)}, indent=1))
    return paths


def run_sim(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except (ValueError, SceneFormatError, OSError) as error:
        print(f"tcsm sim {args.sim_command}: {error}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if args.sim_command == "house":
        if args.procthor:
            if not args.assets:
                raise ValueError("--procthor needs --assets, ProcTHOR's asset-database.json")
            scene = load_house(args.procthor, args.assets)
        else:
            if args.rooms is not None and args.kind != "apartment":
                raise ValueError(
                    "--rooms is for apartments: a large home's seed chooses its 12-20 rooms"
                )
            scene = (
                generate_house(args.seed, args.rooms)
                if args.kind == "apartment"
                else HOUSE_KINDS[args.kind](args.seed)
            )
        scene = _changed(scene, args)
        scene.save(args.output)
        counts = {
            c: len(scene.instances_of(c))
            for c in ("chair", "bed", "plant", "toilet", "tv_monitor", "sofa")
        }
        print(
            f"{scene.name}: {len(scene.rooms)} rooms ({', '.join(r.type for r in scene.rooms)}), "
            f"{len(scene.doors)} doors, {len(scene.objects)} objects; goals {counts}; written to "
            f"{args.output}"
        )
        return 0
    scene = _changed(load_scene(args.scene, args.assets), args)
    if args.sim_command == "show":
        top_down_png(scene, args.output)
        print(f"top view of {scene.name} written to {args.output}")
        return 0
    from tcsm.agent.sim.simulator import Simulator

    sim = Simulator(scene)
    if args.sim_command == "view":
        from tcsm.agent.sim.noise import SegmentationNoise

        body = sim.spawn(args.x, args.y, math.radians(args.yaw_deg))
        view = sim.render(body)
        labels, _ = SegmentationNoise(args.noise, seed=args.seed)(
            view.instance, view.class_id, view.depth_m
        )
        paths = view_files(view, labels, args.output)
        print(
            f"view from ({args.x}, {args.y}) at {args.yaw_deg} deg written to "
            f"{', '.join(map(str, paths))}"
        )
        return 0
    from tcsm.agent.sim.episodes import make_episodes

    if args.sim_command == "bench":
        return _bench(scene, sim, args)
    episodes = make_episodes(scene, sim.grid, args.count, args.seed)
    print("| id | goal | start x, y (m) | yaw (deg) | geodesic (m) |\n|---|---|---|---|---|")
    for e in episodes:
        print(
            f"| {e.episode_id} | {e.goal} | {e.start_xy[0]:.2f}, {e.start_xy[1]:.2f} | "
            f"{math.degrees(e.start_yaw_rad):.0f} | {e.geodesic_m:.2f} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps([e.to_json() for e in episodes], indent=1))
        print(f"episodes written to {args.json}", file=sys.stderr)
    return 0


def _changed(scene: Scene, args: argparse.Namespace) -> Scene:
    """The scene as `--change SEED` (with `--move/--remove/--add`) changes it, printing what
    changed."""
    if args.change is None:
        return scene
    from tcsm.agent.sim.changes import change_scene

    changed, record = change_scene(
        scene, args.change, move=args.move, remove=args.remove, add=args.add
    )
    print(
        f"{scene.name} changed with seed {args.change}: {len(record.of_kind('moved'))} moved, "
        f"{len(record.of_kind('removed'))} removed, {len(record.of_kind('added'))} added"
    )
    for change in record.changes:
        print(f"  {change.describe()}")
    return changed


def _bench(scene: Scene, sim, args: argparse.Namespace) -> int:
    """Frames rendered from episode starts, 12 headings each: render alone, and with the noise
    model."""
    import time

    from tcsm.agent.sim.episodes import make_episodes
    from tcsm.agent.sim.noise import SegmentationNoise
    from tcsm.agent.sim.simulator import BodyState

    noise = SegmentationNoise(args.noise, seed=0)
    render_ms, noise_ms = [], []
    for episode in make_episodes(scene, sim.grid, max(1, args.frames // 12), seed=0):
        for turn in range(12):
            body = BodyState(*episode.start_xy, turn * math.pi / 6)
            start = time.perf_counter()
            view = sim.render(body)
            middle = time.perf_counter()
            noise(view.instance, view.class_id, view.depth_m)
            render_ms.append((middle - start) * 1e3)
            noise_ms.append((time.perf_counter() - middle) * 1e3)
    render_ms, noise_ms = render_ms[1:], noise_ms[1:]  # the first builds the ray bundle
    result = {
        "scene": scene.name,
        "frames": len(render_ms),
        "triangles": sim.renderer.n_triangles,
        "render_ms_median": float(np.median(render_ms)),
        "render_ms_p90": float(np.percentile(render_ms, 90)),
        "noise_ms_median": float(np.median(noise_ms)),
        "noise_ms_p90": float(np.percentile(noise_ms, 90)),
        "noise": args.noise,
    }
    print(
        f"{scene.name}: {result['frames']} frames of 640x480, {result['triangles']} triangles; "
        "render "
        f"{result['render_ms_median']:.1f} ms median ({result['render_ms_p90']:.1f} p90), noise "
        "model "
        f"'{args.noise}' {result['noise_ms_median']:.1f} ms ({result['noise_ms_p90']:.1f} p90)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "sim",
        help="the simulator: make, show and render houses, list episodes",
        description=__doc__.split("\n\n")[0],
    )
    commands = parser.add_subparsers(dest="sim_command", metavar="SIM_COMMAND", required=True)
    house = commands.add_parser(
        "house", help="make a procedural apartment or large home (or convert a ProcTHOR house)"
    )
    house.add_argument("--seed", type=int, default=0, help="the house's seed (default 0)")
    house.add_argument(
        "--kind",
        choices=tuple(HOUSE_KINDS),
        default="apartment",
        help="apartment (3-10 rooms, seed:N) or large (HM3D's scale: 12-20 rooms off a corridor, "
        "150-300 m², seed:N:large) or hm3d (that home furnished as HM3D's: seed:N:hm3d); "
        "default apartment",
    )
    house.add_argument(
        "--rooms",
        type=int,
        default=None,
        help="an apartment's 3-10 rooms (default: the seed chooses)",
    )
    house.add_argument("--procthor", type=Path, help="convert this ProcTHOR house instead")
    house.add_argument("--assets", help="ProcTHOR's asset-database.json (with --procthor)")
    house.add_argument("-o", "--output", type=Path, required=True, help="the scene file to write")
    _change_options(house)
    for name, help_text in (
        ("show", "a top-down PNG of rooms, walls, doors and objects"),
        ("view", "render a view: a frame of tcsm's folder layout, and pictures"),
        ("episodes", "list ObjectNav episodes"),
        ("bench", "time the camera and the noise model"),
    ):
        sub = commands.add_parser(name, help=help_text)
        sub.add_argument(
            "scene",
            metavar="SCENE",
            help="a scene file, a ProcTHOR house, seed:N, seed:N:large or seed:N:hm3d",
        )
        sub.add_argument("--assets", help="ProcTHOR's asset-database.json (for a ProcTHOR house)")
        _change_options(sub)
        if name == "show":
            sub.add_argument("-o", "--output", type=Path, required=True, help="the PNG to write")
        if name == "view":
            sub.add_argument("--x", type=float, required=True, help="camera x (m)")
            sub.add_argument("--y", type=float, required=True, help="camera y (m)")
            sub.add_argument(
                "--yaw-deg", type=float, default=0.0, help="heading, degrees from +x (default 0)"
            )
            sub.add_argument(
                "--noise", default="glee-like", help="segmentation noise preset (default glee-like)"
            )
            sub.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
            sub.add_argument(
                "-o",
                "--output",
                type=Path,
                required=True,
                help="file prefix: PREFIX-depth.png (16-bit mm), PREFIX-labels.png (class ids), "
                "PREFIX-pose.txt, pictures PREFIX-{depth-colour,rgb,labels-colour}.png, and "
                "intrinsics.json, labels.json beside them: a folder `tcsm ingest` reads",
            )
        if name == "bench":
            sub.add_argument(
                "--frames", type=int, default=240, help="frames to render (default 240)"
            )
            sub.add_argument(
                "--noise", default="glee-like", help="segmentation noise preset (default glee-like)"
            )
            sub.add_argument("--json", help="also write the results as JSON to this path")
        if name == "episodes":
            sub.add_argument("--count", type=int, default=10, help="episodes to make (default 10)")
            sub.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
            sub.add_argument("--json", help="also write them as JSON to this path")
    parser.set_defaults(func=run_sim)


def _change_options(parser) -> None:
    parser.add_argument(
        "--change",
        type=int,
        default=None,
        metavar="SEED",
        help="change the house first, deterministically from SEED (tcsm.agent.sim.changes)",
    )
    parser.add_argument(
        "--move", type=int, default=2, help="with --change: objects to move (default 2)"
    )
    parser.add_argument(
        "--remove", type=int, default=0, help="with --change: objects to remove (default 0)"
    )
    parser.add_argument(
        "--add", type=int, default=0, help="with --change: goal objects to add (default 0)"
    )
