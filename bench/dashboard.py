"""`tcsm bench --dashboard`: the dashboard in Chromium against a real `tcsm serve`.

1. A map of about 188k voxels (the bench's frames of the simulator's apartment), then the page
  opened on it:
   time from navigation to the first complete draw (all five requests answered, the image painted,
   the canvas drawn), and the page's own draw time (`window.tcsmDashboard.lastRenderMs`), over
   several reloads.
2. The 3-D view on the same map: from its button to the voxels drawn (fetched, built, rendered and
   finished), over the reloads, and frames per second while the camera orbits for `orbit_s`.
3. Four agents stream frames at once (each its own connection, as fast as acknowledgements come),
   for `stream_s` seconds: the updates the page draws per second, from its own counter.
Needs Playwright's Python package and a Chromium (`/usr/bin/chromium`; Debian's `chromium`)."""

from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import numpy as np

from tcsm.client.progress import Progress

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


def bench_dashboard(
    house,
    directory: Path,
    *,
    target_voxels: int = 188_000,
    max_frames: int = 800,
    reloads: int = 5,
    agents: int = 4,
    stream_s: float = 10.0,
    orbit_s: float = 5.0,
    progress: bool = False,
) -> dict:
    import httpx
    from playwright.sync_api import sync_playwright

    from tcsm.agent.sim.scene import CATEGORIES
    from tcsm.bench.frames import frame_stream
    from tcsm.bench.http import MSGPACK, _compact, _stats_ms, start_server
    from tcsm.bench.map import RENDER_BATCH

    if not Path(CHROMIUM).exists():
        raise RuntimeError(f"no Chromium at {CHROMIUM}: apt-get install -y chromium")
    server = start_server(directory / "dashboard-bench.db")
    url = server.url
    try:
        with httpx.Client(base_url=url, timeout=60.0) as client:
            client.post("/v1/maps", json={"id": "bench", "voxel_size_m": 0.05}).raise_for_status()
            client.post(
                "/v1/maps/bench/labels", json={"names": list(CATEGORIES)}
            ).raise_for_status()
            stream = frame_stream(house)
            sent, voxels = 0, 0
            bar = Progress(
                total=target_voxels,
                desc="filling the map",
                unit="voxel",
                unit_scale=True,
                enabled=progress,
                leave=False,
            )
            while voxels < target_voxels and sent < max_frames:
                for k in range(RENDER_BATCH):
                    body = _compact(next(stream), "filler", sent + k)
                    client.post(
                        "/v1/maps/bench/observations", content=body, headers=MSGPACK
                    ).raise_for_status()
                sent += RENDER_BATCH
                voxels = client.get("/v1/maps/bench").json()["voxels"]
                bar.update(min(voxels, target_voxels) - bar.n)
            bar.close()
            client.post("/v1/maps/bench/checkpoint").raise_for_status()
            frames = [[next(stream) for _ in range(30)] for _ in range(agents)]

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            first_draw_s, page_draw_ms = [], []
            for _ in range(reloads + 1):
                started = time.perf_counter()
                page.goto(f"{url}/?map=bench")
                page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=60_000)
                first_draw_s.append(time.perf_counter() - started)
                page_draw_ms.append(page.evaluate("window.tcsmDashboard.lastRenderMs"))
            # the first load warms caches
            first_draw_s, page_draw_ms = first_draw_s[1:], page_draw_ms[1:]

            # The 3-D view: from the click to the voxels drawn (fetched, built, rendered and
            # finished), then frames per second while the camera orbits.
            draw_3d_ms = []
            for _ in range(reloads + 1):
                page.goto(f"{url}/?map=bench")
                page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=60_000)
                page.click("#view-3d")
                page.wait_for_function(
                    "() => window.tcsmDashboard.view3d.firstDrawMs !== null", timeout=120_000
                )
                draw_3d_ms.append(page.evaluate("window.tcsmDashboard.view3d.firstDrawMs"))
            draw_3d_ms = draw_3d_ms[1:]
            renderer = page.evaluate(
                "() => { const g = document.querySelector('#view3d canvas').getContext('webgl2'); "
                "const d = g.getExtension('WEBGL_debug_renderer_info'); "
                "return d ? g.getParameter(d.UNMASKED_RENDERER_WEBGL) : "
                "g.getParameter(g.RENDERER); }"
            )
            page.evaluate(
                "() => { const c = window.tcsm3d.view.controls; c.autoRotate = true; "
                "c.autoRotateSpeed = 20; }"
            )
            frames_before = page.evaluate("window.tcsmDashboard.view3d.frames")
            orbit_started = time.perf_counter()
            time.sleep(orbit_s)
            orbit_fps = (page.evaluate("window.tcsmDashboard.view3d.frames") - frames_before) / (
                time.perf_counter() - orbit_started
            )
            drawn_3d = page.evaluate("window.tcsmDashboard.view3d.drawn")
            page.goto(f"{url}/?map=bench")  # the streaming part watches the top view
            page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=60_000)

            # Four agents streaming; the page counts what it draws.
            stop = threading.Event()
            posted = [0] * agents

            def agent(a: int) -> None:
                with httpx.Client(base_url=url, timeout=60.0) as own:
                    k = 0
                    while not stop.is_set():
                        # a new seq: never a duplicate
                        body = _compact(frames[a][k % len(frames[a])], f"agent-{a}", k)
                        own.post(
                            "/v1/maps/bench/observations", content=body, headers=MSGPACK
                        ).raise_for_status()
                        posted[a] += 1
                        k += 1

            renders_before = page.evaluate("window.tcsmDashboard.renders")
            threads = [threading.Thread(target=agent, args=(a,)) for a in range(agents)]
            started = time.perf_counter()
            for thread in threads:
                thread.start()
            time.sleep(stream_s)
            renders = page.evaluate("window.tcsmDashboard.renders") - renders_before
            elapsed = time.perf_counter() - started
            stop.set()
            for thread in threads:
                thread.join()
            browser.close()
    finally:
        server.stop(timeout_s=60)
    return {
        "voxels": voxels,
        "frames": sent,
        "first_draw": _stats_ms(first_draw_s),
        "page_draw_ms": {
            "median_ms": float(np.median(page_draw_ms)),
            "max_ms": float(np.max(page_draw_ms)),
        },
        "view_3d": {
            "first_draw_ms": {
                "median_ms": float(np.median(draw_3d_ms)),
                "max_ms": float(np.max(draw_3d_ms)),
            },
            "voxels_drawn": drawn_3d,
            "orbit_fps": orbit_fps,
            "renderer": renderer,
        },
        "streaming": {
            "agents": agents,
            "seconds": elapsed,
            "observations": sum(posted),
            "observations_per_s": sum(posted) / elapsed,
            "updates_drawn": renders,
            "updates_per_s": renders / elapsed,
        },
    }


def format_dashboard(row: dict) -> str:
    s = row["streaming"]
    return "\n".join(
        [
            f"dashboard on a {row['voxels']:,}-voxel map:",
            f"  navigation to the first complete draw: median {row['first_draw']['median_ms']:.0f} "
            "ms, "
            f"p90 {row['first_draw']['p90_ms']:.0f} ms (target <= 1000 ms); the page's own draw "
            f"{row['page_draw_ms']['median_ms']:.0f} ms",
            f"  3-D view: first draw of {row['view_3d']['voxels_drawn']:,} voxels median "
            f"{row['view_3d']['first_draw_ms']['median_ms']:.0f} ms (target <= 1500 ms), orbiting "
            f"{row['view_3d']['orbit_fps']:.1f} fps (target >= 30; renderer "
            f"{row['view_3d']['renderer']})",
            f"  {s['agents']} agents streaming {s['observations_per_s']:.0f} observations/s: the "
            f"page drew {s['updates_per_s']:.1f} updates/s (target >= 5)",
        ]
    )
