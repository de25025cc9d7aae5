"""The dashboard in a real browser: Playwright driving Debian's Chromium against a real `tcsm
serve`."""

from __future__ import annotations

import re
import signal
import time
from pathlib import Path

import httpx
import needs
import numpy as np
import pytest
from server_process import ServerProcess

from tcsm.client import MapClient
from tcsm.schemas.api import AGENT_MIN_CONFIDENCE, AGENT_OBJECT_MIN_VOXELS
from tcsm.schemas.codec import array_from_wire
from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.palette import agent_colour, class_colours
from tcsm.schemas.voxels import VoxelObservation

# screenshots, kept after the run (gitignored)
ARTIFACTS = Path(__file__).resolve().parent.parent / "artifacts"

VOXEL_M = 0.05
FLOOR, WALL, CHAIR, TABLE = range(4)
NAMES = ["floor", "wall", "chair", "table"]


def room_voxels(agent_seq: int, *, chair_at=(40, 40)) -> dict:
    """A 4 m x 4 m floor, walls on two sides, a chair (and its voxels' confidence)."""
    i, j = np.meshgrid(np.arange(80), np.arange(80), indexing="ij")
    floor = np.stack([i.ravel(), j.ravel(), np.zeros(i.size, int)], axis=1)
    wall = np.array(
        [(a, 0, k) for a in range(80) for k in range(1, 30)]
        + [(0, b, k) for b in range(80) for k in range(1, 30)]
    )
    cx, cy = chair_at
    chair = np.array(
        [(cx + a, cy + b, k) for a in range(8) for b in range(8) for k in range(1, 18)]
    )
    index = np.concatenate([floor, wall, chair]).astype(np.int32)
    labels = np.concatenate(
        [np.full(len(floor), FLOOR), np.full(len(wall), WALL), np.full(len(chair), CHAIR)]
    )
    return voxel_observation(index, labels, agent_seq)


def voxel_observation(
    index: np.ndarray, labels: np.ndarray, agent_seq: int, agent_id: str = "robot-1"
):
    n = len(index)
    return VoxelObservation(
        index.astype(np.int32),
        labels.astype(np.uint16),
        np.ones(n, np.uint32),
        np.full(n, 0.8),
        np.zeros(n),
        VOXEL_M,
        "weighted",
        0.2,
        agent_id,
        agent_seq,
        time.time(),
    )


def register(client: MapClient, map_id: str) -> None:
    ids = client.register_labels(map_id, NAMES)
    # a fresh map numbers them in order
    assert [ids[n] for n in NAMES] == [FLOOR, WALL, CHAIR, TABLE]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    process = ServerProcess(tmp_path_factory.mktemp("dashboard") / "tcsm.db")
    yield process
    process.stop()


@pytest.fixture(scope="module")
def browser():
    executable = needs.chromium()
    playwright = needs.module("playwright.sync_api", "pip install -e '.[test]'")
    with playwright.sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=executable, args=["--no-sandbox"])
        yield chromium
        chromium.close()


def label_counts(page) -> dict[str, int]:
    return {
        li.get_attribute("data-label"): int(li.inner_text().split()[-1].replace(",", ""))
        for li in page.locator("#legend li").all()
    }


def canvas_checksum(page) -> int:
    return page.evaluate("""() => {
        const c = document.getElementById('map-canvas');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let h = 0;
        for (let p = 0; p < d.length; p += 4)
            h = (h * 31 + d[p] + 7 * d[p + 1] + 13 * d[p + 2]) >>> 0;
        return h; }""")


def drawn_pixels(page) -> int:
    """How many canvas pixels are not the background."""
    return page.evaluate("""() => {
        const c = document.getElementById('map-canvas');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0;
        for (let p = 0; p < d.length; p += 4) if (d[p + 3] > 0) n++;
        return n; }""")


def test_the_page_draws_a_map_follows_it_live_and_finds_objects(server, browser):
    ARTIFACTS.mkdir(exist_ok=True)
    with MapClient.http(server.url) as client:
        client.create_map("home", voxel_size_m=VOXEL_M)
        register(client, "home")
        client.post_observation("home", room_voxels(1))
        for k in range(5):  # a walk along y: the agent's trail
            T = np.eye(4)
            T[:3, 3] = (1.0, 0.5 + 0.5 * k, 0.88)
            client.pose("home", "robot-1", T)
        client.checkpoint("home")  # gives the chair its object id
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{server.url}/?map=home")
        page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
        loaded_at = page.evaluate("window.tcsmDashboard.loadedAt")
        assert page.locator("#map-picker").input_value() == "home"
        # 80 x 80 floor, two walls of 80 columns sharing one, 29 voxels high; an 8 x 8 x 17 chair.
        assert label_counts(page) == {
            "floor": 6400,
            "wall": 29 * (80 + 80 - 1),
            "chair": 8 * 8 * 17,
        }
        before = drawn_pixels(page)
        assert before > 10_000  # the room fills a good part of the view
        page.wait_for_selector("#agents li[data-agent='robot-1']")

        # Observations through the API change the drawing and the counts within 2 s, with no reload.
        table = np.array(
            [(10 + a, 60 + b, k) for a in range(20) for b in range(10) for k in range(1, 15)]
        )
        drawing = canvas_checksum(page)
        started = time.monotonic()
        client.post_observation("home", voxel_observation(table, np.full(len(table), TABLE), 2))
        page.wait_for_function(
            "() => [...document.querySelectorAll('#legend li')]"
            ".some(li => li.dataset.label === 'table')",
            timeout=2_000,
        )
        assert time.monotonic() - started < 2.0
        assert label_counts(page)["table"] == 20 * 10 * 14
        assert canvas_checksum(page) != drawing  # the table is drawn
        # the same page: no reload
        assert page.evaluate("window.tcsmDashboard.loadedAt") == loaded_at
        assert page.evaluate("window.tcsmDashboard.updates") >= 1

        # Searching an object lists it; choosing it highlights (and centres) it.
        page.wait_for_function("window.tcsmDashboard.renders > 0")
        page.fill("#object-search", "chai")
        item = page.locator("#objects li[data-object]").first
        item.wait_for(timeout=5_000)
        assert (
            "chair" in item.inner_text() and page.locator("#objects li[data-object]").count() == 1
        )
        item.click()
        assert "selected" in page.locator("#objects li[data-object]").first.get_attribute("class")
        highlight = page.evaluate("""() => {
            const c = document.getElementById('map-canvas');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let p = 0; p < d.length; p += 4)
                if (d[p] === 255 && d[p + 1] === 204 && d[p + 2] === 51) n++;
            return n; }""")
        assert highlight > 20  # the yellow box around the chair
        page.screenshot(path=str(ARTIFACTS / "dashboard.png"))

        # The layers' toggles draw the planner's layers.
        plain = page.evaluate("window.tcsmDashboard.renders")
        page.check("[data-layer='wall']")
        page.wait_for_function(f"window.tcsmDashboard.renders > {plain}")
        health = page.locator("[data-health='voxels']").inner_text()
        assert health.replace(",", "").isdigit()
        assert not errors, errors
        page.close()


def test_the_page_and_its_assets_come_from_tcsm_itself(server):
    html = httpx.get(f"{server.url}/").text
    assert '<script src="/dashboard/dashboard.js">' in html
    for asset, kind in (("dashboard.js", "text/javascript"), ("dashboard.css", "text/css")):
        response = httpx.get(f"{server.url}/dashboard/{asset}")
        assert response.status_code == 200 and response.headers["content-type"].startswith(kind)
        assert "http://" not in response.text and "https://" not in response.text  # no CDN
    assert httpx.get(f"{server.url}/dashboard/secrets.txt").status_code == 404


def test_topdown_health_and_events_answer_what_the_page_draws(server):
    with MapClient.http(server.url) as client:
        client.create_map("plain", voxel_size_m=VOXEL_M)
        register(client, "plain")
        # z 60: above the default slice
        index = np.array([(0, 0, 0), (0, 0, 5), (3, 1, 2), (3, 1, 60)])
        client.post_observation(
            "plain", voxel_observation(index, np.array([FLOOR, CHAIR, TABLE, WALL]), 1)
        )
    top = httpx.get(f"{server.url}/v1/maps/plain/topdown").json()
    assert top["grid"] == {"origin_W": [0.0, 0.0], "resolution_m": VOXEL_M, "shape": [4, 2]}
    labels = array_from_wire(top["labels"])
    assert labels[0, 0] == CHAIR and labels[3, 1] == TABLE and (labels == 65535).sum() == 6
    low = array_from_wire(
        httpx.get(f"{server.url}/v1/maps/plain/topdown", params={"z_max_m": 0.1}).json()["labels"]
    )
    # the same extent
    assert low.shape == (4, 2) and low[0, 0] == FLOOR and (low == 65535).sum() == 7
    bad = httpx.get(f"{server.url}/v1/maps/plain/topdown", params={"z_min_m": 2, "z_max_m": 1})
    assert bad.status_code == 422 and "z_min_m <= z_max_m" in bad.json()["detail"]
    assert httpx.get(f"{server.url}/v1/maps/nope/topdown").status_code == 404
    health = httpx.get(f"{server.url}/v1/maps/plain/health").json()
    assert health["voxels"] == 4 and health["observations"] == 1 and health["ingest_ms_p50"] > 0
    # The event stream: one change at once, one more for each batch of observations applied.
    with httpx.stream("GET", f"{server.url}/v1/maps/plain/events", timeout=10) as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        lines = stream.iter_lines()
        assert next(lines) == "event: change" and '"seq": 1' in next(lines)
        with MapClient.http(server.url) as client:
            client.post_observation(
                "plain", voxel_observation(np.array([(9, 9, 3)]), np.array([CHAIR]), 2)
            )
        seen = [next(lines) for _ in range(3)]
        assert seen[0] == "" and seen[1] == "event: change" and '"seq": 2' in seen[2]


TOKENS = """
[[token]]
name = "admin"
secret = "admin-secret-0123456789"
scopes = ["read", "write", "admin"]
maps = ["*"]
[[token]]
name = "viewer"
secret = "viewer-secret-0123456789"
scopes = ["read"]
maps = ["*"]
"""


def test_with_tokens_the_page_asks_for_a_read_token_and_keeps_it_for_the_session(tmp_path, browser):
    (tmp_path / "tokens.toml").write_text(TOKENS)
    secured = ServerProcess(tmp_path / "tcsm.db", "--tokens-file", str(tmp_path / "tokens.toml"))
    try:
        with MapClient.http(secured.url, token="admin-secret-0123456789") as client:
            client.create_map("home", voxel_size_m=VOXEL_M)
            register(client, "home")
            client.post_observation("home", room_voxels(1))
        # The stream needs the token like every route.
        assert httpx.get(f"{secured.url}/v1/maps/home/events").status_code == 401
        page = browser.new_page()
        page.goto(f"{secured.url}/")
        page.wait_for_selector("#token-form:not([hidden])", timeout=10_000)
        assert "401" in page.locator("#status").inner_text()
        page.fill("#token", "viewer-secret-0123456789")
        page.click("#token-form button")
        page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
        assert label_counts(page)["chair"] == 8 * 8 * 17
        assert page.evaluate("sessionStorage.getItem('tcsm-token')") == "viewer-secret-0123456789"
        page.reload()  # a reload in the same tab keeps the session's token
        page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
        assert page.locator("#token-form").is_hidden()
        # The token expires: the server comes back with a tokens file that no longer has it.
        secured.stop(signal.SIGINT)
        (tmp_path / "tokens.toml").write_text(
            TOKENS.replace("viewer-secret-0123456789", "viewer-secret-renewed-4567")
        )
        secured = ServerProcess(
            tmp_path / "tcsm.db", "--tokens-file", str(tmp_path / "tokens.toml"), port=secured.port
        )
        page.wait_for_selector("#token-form:not([hidden])", timeout=20_000)
        page.wait_for_function(
            "() => document.getElementById('status').textContent.includes('401')", timeout=10_000
        )
        renders = page.evaluate("window.tcsmDashboard.renders")
        page.fill("#token", "viewer-secret-renewed-4567")
        page.click("#token-form button")
        page.wait_for_function(f"window.tcsmDashboard.renders > {renders}", timeout=15_000)
        assert page.locator("#token-form").is_hidden() and label_counts(page)["chair"] == 8 * 8 * 17
        page.close()
    finally:
        secured.stop()


def test_the_api_docs_load_with_every_address_but_the_servers_blocked(server, browser):
    # A robot with no internet: anything the pages ask of another address is refused (and noted).
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    elsewhere: list[str] = []

    def only_the_server(route):
        if route.request.url.startswith(server.url):
            route.continue_()
        else:
            elsewhere.append(route.request.url)
            route.abort()

    page.route("**/*", only_the_server)
    page.goto(f"{server.url}/docs")
    page.wait_for_selector(".swagger-ui .info .title", timeout=15_000)
    assert "tcsm" in page.locator(".swagger-ui .info .title").inner_text()
    page.wait_for_selector(
        ".opblock-summary-path[data-path='/v1/maps/{map_id}/observations']", timeout=15_000
    )
    page.screenshot(path=str(ARTIFACTS / "docs-offline.png"))
    page.goto(f"{server.url}/redoc")
    page.wait_for_selector("h1", timeout=15_000)
    assert "tcsm" in page.locator("h1").first.inner_text()
    page.wait_for_function(
        "() => document.body.innerText.includes('/v1/maps/{map_id}/observations')", timeout=15_000
    )
    assert elsewhere == [], elsewhere
    page.close()
    assert httpx.get(f"{server.url}/docs-assets/nothing.js").status_code == 404


def test_the_page_colours_classes_and_agents_with_the_servers_palette(server, browser):
    with MapClient.http(server.url) as client:
        client.create_map("palette", voxel_size_m=VOXEL_M)
        register(client, "palette")
        client.post_observation("palette", room_voxels(1))
        labels = httpx.get(f"{server.url}/v1/maps/palette/labels").json()
        assert labels["colours"] == {
            str(k): list(v) for k, v in class_colours(dict(enumerate(NAMES))).items()
        }
        agents = httpx.get(f"{server.url}/v1/maps/palette/agents").json()["agents"]
        assert [a["colour"] for a in agents] == [list(agent_colour(0))]
        assert agents[0]["colour"] not in labels["colours"].values()
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(f"{server.url}/?map=palette")
        page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
        # (Asked of the page as it is: a live update may rebuild the legend at any moment.)
        expected = "rgb({}, {}, {})".format(*labels["colours"][str(CHAIR)])
        page.wait_for_function(
            """(expected) => {
            const swatch = document.querySelector("#legend li[data-label='chair'] .swatch");
            return swatch && getComputedStyle(swatch).backgroundColor === expected; }""",
            arg=expected,
            timeout=5_000,
        )
        # The drawn map uses the same colours: the chair's and the floor's are on the canvas.
        drawn = page.evaluate("""() => {
            const c = document.getElementById('map-canvas');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            const seen = new Set();
            for (let p = 0; p < d.length; p += 4)
                if (d[p + 3] === 255) seen.add(`${d[p]},${d[p + 1]},${d[p + 2]}`);
            return [...seen]; }""")
        for class_id in (FLOOR, CHAIR):
            assert ",".join(map(str, labels["colours"][str(class_id)])) in drawn
        page.close()


def test_the_object_list_shows_what_an_agent_considers_grouped_by_class(server, browser):
    with MapClient.http(server.url) as client:
        client.create_map("inventory", voxel_size_m=VOXEL_M)
        register(client, "inventory")
        client.post_observation("inventory", room_voxels(1, chair_at=(20, 20)))
        chair = np.array(
            [(50 + a, 50 + b, k) for a in range(8) for b in range(8) for k in range(1, 18)]
        )
        # 8 voxels
        speck = np.array(
            [(30 + a, 60 + b, k) for a in range(2) for b in range(2) for k in range(1, 3)]
        )
        client.post_observation(
            "inventory",
            voxel_observation(
                np.concatenate([chair, speck]),
                np.concatenate([np.full(len(chair), CHAIR), np.full(len(speck), TABLE)]),
                2,
            ),
        )
        client.checkpoint("inventory")
        everything = client.objects("inventory", min_confidence=0.3, structure=True).objects
        considered = client.objects("inventory", min_confidence=AGENT_MIN_CONFIDENCE).objects
        # the server left out structure
        considered = [o for o in considered if o.voxels >= AGENT_OBJECT_MIN_VOXELS]
        assert {o.label_name for o in everything} >= {"floor", "wall", "chair", "table"}
        # what the navigator would take
        assert sorted(o.label_name for o in considered) == ["chair", "chair"]
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(f"{server.url}/?map=inventory")
        page.wait_for_selector("#objects li[data-group='chair']", timeout=15_000)

        def groups() -> dict[str, int]:
            return {
                g.get_attribute("data-group"): int(g.locator(":scope > .count").inner_text())
                for g in page.locator("#objects li.group").all()
            }

        assert groups() == {"chair": 2}
        assert page.locator("#object-count").inner_text() == "2"
        assert page.locator("#objects li[data-group='chair'] li[data-object]").count() == 2
        page.check("#all-objects")
        page.wait_for_selector("#objects li[data-group='floor']", timeout=5_000)
        shown = groups()
        expected: dict[str, int] = {}
        for o in everything:
            expected[o.label_name] = expected.get(o.label_name, 0) + 1
        assert shown == expected and shown["table"] == 1
        page.uncheck("#all-objects")
        page.wait_for_function(
            "() => !document.querySelector(\"#objects li[data-group='floor']\")", timeout=5_000
        )
        assert groups() == {"chair": 2}
        page.close()


def colour_pixels(page, rgb) -> int:
    """How many canvas pixels have exactly this colour."""
    return page.evaluate(
        """(rgb) => {
        const c = document.getElementById('map-canvas');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0;
        for (let p = 0; p < d.length; p += 4)
            if (d[p] === rgb[0] && d[p + 1] === rgb[1] && d[p + 2] === rgb[2]) n++;
        return n; }""",
        list(rgb),
    )


def test_an_unknown_map_says_so_and_shows_no_other(server, browser):
    with MapClient.http(server.url) as client:
        client.create_map("elsewhere", voxel_size_m=VOXEL_M)
        register(client, "elsewhere")
        client.post_observation("elsewhere", room_voxels(1))
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(f"{server.url}/?map=nosuchmap")
    page.wait_for_function(
        "() => document.getElementById('status').textContent.includes(\"no map 'nosuchmap'\")",
        timeout=15_000,
    )
    assert "elsewhere" in page.locator("#status").inner_text() and "error" in page.locator(
        "#status"
    ).get_attribute("class")
    assert page.locator("#map-picker").input_value() == "" and drawn_pixels(page) == 0
    # choosing one opens it, and the address says which
    page.select_option("#map-picker", "elsewhere")
    page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
    assert page.url.endswith("?map=elsewhere") and drawn_pixels(page) > 10_000
    page.close()


def test_legend_hides_and_solos_a_class_the_cursor_reads_the_column_and_the_bar_is_to_scale(
    server, browser
):
    with MapClient.http(server.url) as client:
        client.create_map("legend", voxel_size_m=VOXEL_M)
        register(client, "legend")
        client.post_observation("legend", room_voxels(1, chair_at=(40, 40)))
    colours = {
        name: tuple(c)
        for name, c in zip(NAMES, class_colours(dict(enumerate(NAMES))).values(), strict=True)
    }
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(f"{server.url}/?map=legend")
    page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
    # no live redraws from here: a still page
    page.evaluate("() => { state.stream && state.stream.abort(); }")
    assert (
        colour_pixels(page, colours["chair"]) > 100 and colour_pixels(page, colours["wall"]) > 100
    )

    # and wait for the server's answer without the hidden classes
    def click(label: str, **options) -> None:
        renders = page.evaluate("window.tcsmDashboard.renders")
        page.click(f"#legend li[data-label='{label}']", **options)
        page.wait_for_function(f"window.tcsmDashboard.renders > {renders}", timeout=10_000)

    click("chair")
    assert colour_pixels(page, colours["chair"]) == 0  # really gone from the drawing
    assert "hidden" in page.locator("#legend li[data-label='chair']").get_attribute("class")
    click("chair")
    assert colour_pixels(page, colours["chair"]) > 100
    click("floor", modifiers=["Shift"])  # the floor alone
    assert colour_pixels(page, colours["floor"]) > 1000
    assert colour_pixels(page, colours["chair"]) == 0 and colour_pixels(page, colours["wall"]) == 0
    click("floor", modifiers=["Shift"])  # and back to every class
    assert colour_pixels(page, colours["wall"]) > 100

    # The cursor over the chair's middle: world coordinates, and its column's top voxel as the
    # map's own voxel answer gives it.
    x, y = (40 + 4) * VOXEL_M + 0.01, (40 + 4) * VOXEL_M + 0.01
    sx, sy, ratio = page.evaluate(f"() => [...toScreen({x}, {y}), window.devicePixelRatio || 1]")
    box = page.locator("#map-canvas").bounding_box()
    page.mouse.move(box["x"] + sx / ratio, box["y"] + sy / ratio)
    page.wait_for_function(
        "window.tcsmDashboard.hover !== null && window.tcsmDashboard.hover !== undefined",
        timeout=5_000,
    )
    hover = page.evaluate("window.tcsmDashboard.hover")
    top = (17 + 0.5) * VOXEL_M  # the chair's voxels are k = 1..17: its top voxel's centre
    answer = httpx.get(
        f"{server.url}/v1/maps/legend/voxel", params={"x": x, "y": y, "z": top}
    ).json()
    assert (
        hover["index"] == answer["index"] and answer["index"][2] == 17 and hover["label"] == "chair"
    )
    assert hover["confidence"] == pytest.approx(answer["classes"][str(CHAIR)])
    assert hover["hits"] == answer["hits"] and hover["last_seq"] == answer["last_seq"]
    assert hover["z_m"] == pytest.approx(answer["center_W"][2])
    cursor = page.locator("#cursor").inner_text()
    shown = [float(v) for v in re.findall(r"[-\d.]+(?= m)", cursor)]
    assert shown == pytest.approx([x, y], abs=VOXEL_M)
    assert "chair" in page.locator("#column").inner_text()

    # The scale bar's length is its metres at the drawing's scale.
    bar = page.evaluate("window.tcsmDashboard.scaleBar")
    one_metre = page.evaluate("() => toScreen(1, 0)[0] - toScreen(0, 0)[0]")
    assert (
        bar["pixels"] == pytest.approx(bar["metres"] * one_metre) and str(bar["metres"])[0] in "125"
    )
    page.close()


@pytest.mark.parametrize("size", [(800, 600), (1920, 1080)])
def test_the_controls_and_panels_never_cover_the_map(server, browser, size):
    with MapClient.http(server.url) as client:
        if "layout" not in {m.id for m in client.list_maps()}:
            client.create_map("layout", voxel_size_m=VOXEL_M)
            register(client, "layout")
            client.post_observation("layout", room_voxels(1))
    width, height = size
    page = browser.new_page(viewport={"width": width, "height": height})
    page.goto(f"{server.url}/?map=layout")
    page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
    canvas = page.locator("#map-canvas").bounding_box()

    def overlaps(a, b) -> bool:
        return not (
            a["x"] + a["width"] <= b["x"]
            or b["x"] + b["width"] <= a["x"]
            or a["y"] + a["height"] <= b["y"]
            or b["y"] + b["height"] <= a["y"]
        )

    for selector in ("#controls", "aside", "header"):
        assert not overlaps(page.locator(selector).bounding_box(), canvas), (selector, size)
    # the map keeps most of the window
    assert canvas["width"] * canvas["height"] >= 0.4 * width * height, canvas
    page.screenshot(path=str(ARTIFACTS / f"dashboard-{width}x{height}.png"))
    page.close()


def test_the_page_says_when_the_server_is_gone_and_recovers_when_it_is_back(tmp_path, browser):
    db = tmp_path / "restart.db"
    first = ServerProcess(db)
    with MapClient.http(first.url) as client:
        client.create_map("home", voxel_size_m=VOXEL_M)
        register(client, "home")
        client.post_observation("home", room_voxels(1))
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(f"{first.url}/?map=home")
    page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
    first.stop(signal.SIGINT)
    page.wait_for_function(
        "() => document.getElementById('status').textContent.includes('does not answer')",
        timeout=15_000,
    )
    renders = page.evaluate("window.tcsmDashboard.renders")
    again = ServerProcess(db, port=first.port)
    try:
        with MapClient.http(again.url) as client:
            client.post_observation(
                "home", voxel_observation(np.array([(5, 5, 1)]), np.array([TABLE]), 2)
            )
        page.wait_for_function(f"window.tcsmDashboard.renders > {renders}", timeout=20_000)
        page.wait_for_function(
            "() => !document.getElementById('status').classList.contains('error')", timeout=20_000
        )
        # The first render after the restart may be of seq 1 (fetched before the post): the page
        # must then follow the map to seq 2 by itself.
        page.wait_for_function(
            "() => document.getElementById('status').textContent.includes('home: seq 2')",
            timeout=20_000,
        )
        assert "table" in label_counts(page)
    finally:
        page.close()
        again.stop()


def test_an_agent_is_drawn_from_its_frames_poses_and_a_deleted_map_says_so(server, browser):
    import store_child

    with MapClient.http(server.url) as client:
        client.create_map("frames", voxel_size_m=store_child.SETTINGS.voxel_size_m)
        client.register_labels("frames", store_child.NAMES)
        for i in range(4):  # frames alone (no pose calls): their T_W_S are the agent's poses
            client.post_frame("frames", store_child.stream_frame(i))
        agents = client.agents("frames").agents
        assert [a.agent_id for a in agents] == ["robot-1"] and len(agents[0].trail_W) == 4
        colour = tuple(agents[0].colour)
        assert colour not in {
            tuple(c) for c in class_colours(dict(enumerate(store_child.NAMES))).values()
        }
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(f"{server.url}/?map=frames")
        page.wait_for_selector("#agents li[data-agent='robot-1']", timeout=15_000)
        page.evaluate("() => { state.stream && state.stream.abort(); }")
        assert colour_pixels(page, colour) > 30  # its trail and its disc, in its own colour
        client.delete_map("frames")
        page.evaluate("() => refresh()")
        page.wait_for_function(
            "() => document.getElementById('status').textContent.includes(\"map 'frames' is "
            'gone")',
            timeout=10_000,
        )
        page.close()


def test_a_geometry_only_map_is_drawn_grey_by_height_in_the_legend_and_read_by_name(
    server, browser
):
    # Most real recordings have no segmenter: every voxel is geometry (label 65535).
    with MapClient.http(server.url) as client:
        client.create_map("bare", voxel_size_m=VOXEL_M)
        index = room_voxels(1).voxel_index
        client.post_observation("bare", voxel_observation(index, np.full(len(index), UNLABELED), 1))
        voxels = client.stats("bare").voxels
        # and the planner's layers read its geometry by height: the floor navigable, the walls walls
        layers = client.layers("bare", box=(0.0, 0.0, 3.95, 3.95))
        wall, navigable, obstacle = (
            np.asarray(layers[name]) for name in ("wall", "navigable", "obstacle")
        )
        assert wall[0, :].all() and wall[:, 0].all() and navigable[20:35, 20:35].all()
        # the chair's column, not the floor
        assert obstacle[40:48, 40:48].all() and not obstacle[20:35, 20:35].any()
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(f"{server.url}/?map=bare")
    page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
    page.evaluate("() => { state.stream && state.stream.abort(); }")
    assert label_counts(page) == {"geometry": voxels}
    # the floor's columns dark (their top at 0.025 m), the walls' and the chair's lighter (higher)
    floor_grey, wall_grey = page.evaluate("() => [geometryShade(0), geometryShade(29)]")
    assert floor_grey[0] < wall_grey[0]
    assert colour_pixels(page, floor_grey) > 10_000 and colour_pixels(page, wall_grey) > 100
    page.screenshot(path=str(ARTIFACTS / "dashboard-geometry-only.png"))
    # hidden like any class (the server leaves class 65535 out), then back
    for shown in (False, True):
        renders = page.evaluate("window.tcsmDashboard.renders")
        page.click("#legend li[data-label='geometry']")
        page.wait_for_function(f"window.tcsmDashboard.renders > {renders}", timeout=10_000)
        if shown:
            assert colour_pixels(page, floor_grey) > 10_000
        else:
            assert colour_pixels(page, floor_grey) == 0 and colour_pixels(page, wall_grey) == 0
    x, y = 20 * VOXEL_M + 0.01, 20 * VOXEL_M + 0.01  # over the floor
    sx, sy, ratio = page.evaluate(f"() => [...toScreen({x}, {y}), window.devicePixelRatio || 1]")
    box = page.locator("#map-canvas").bounding_box()
    page.mouse.move(box["x"] + sx / ratio, box["y"] + sy / ratio)
    page.wait_for_function(
        "window.tcsmDashboard.hover !== null && window.tcsmDashboard.hover !== undefined",
        timeout=5_000,
    )
    assert page.evaluate("window.tcsmDashboard.hover")["label"] == "geometry"
    assert page.locator("#column").inner_text().startswith("geometry, ")
    page.close()


@pytest.mark.parametrize("size", [(800, 600), (1920, 1080)])
def test_ago_advances_a_silent_agent_goes_down_a_click_picks_and_the_first_hover_moves_nothing(
    server, browser, size
):
    map_id = f"asked-{size[0]}"
    with MapClient.http(server.url) as client:
        client.create_map(map_id, voxel_size_m=VOXEL_M)
        register(client, map_id)
        client.post_observation(map_id, room_voxels(1, chair_at=(40, 40)))
        client.pose(map_id, "robot-1", np.eye(4))
        (chair,) = client.objects(map_id, "chair").objects
    width, height = size
    page = browser.new_page(viewport={"width": width, "height": height})
    page.clock.install()  # the page's clock, moved on below without waiting
    page.goto(f"{server.url}/?map={map_id}")
    page.wait_for_selector("#agents li[data-agent='robot-1']", timeout=15_000)
    # a still page: only the clock moves
    page.evaluate("() => { state.stream && state.stream.abort(); }")
    agent = page.locator("#agents li[data-agent='robot-1']")
    assert "up" in agent.inner_text() and re.search(r"\b[0-3] s ago", agent.inner_text()), (
        agent.inner_text()
    )
    page.clock.run_for(4_000)
    # with no event at all
    assert re.search(r"\b[4-7] s ago", agent.inner_text()), agent.inner_text()
    page.clock.run_for(10_000)
    assert "down" in agent.inner_text() and re.search(r"\b1[4-7] s ago", agent.inner_text()), (
        agent.inner_text()
    )

    # The first hover writes the readout: nothing around it moves.
    canvas_before = page.locator("#map-canvas").bounding_box()
    box = canvas_before
    sx, sy, ratio = page.evaluate(
        f"() => [...toScreen({44 * VOXEL_M}, {44 * VOXEL_M}), window.devicePixelRatio || 1]"
    )
    page.mouse.move(box["x"] + sx / ratio, box["y"] + sy / ratio)
    page.clock.run_for(200)
    page.wait_for_function("() => window.tcsmDashboard.hover", timeout=5_000)
    assert page.locator("#map-canvas").bounding_box() == canvas_before

    # A click on the chair picks it: selected in the list, outlined on the map; a click on bare
    # floor picks nothing.
    page.mouse.click(box["x"] + sx / ratio, box["y"] + sy / ratio)
    assert page.evaluate("window.tcsmDashboard.clicked.object") == chair.object_id
    assert (
        page.locator(f"#objects li[data-object='{chair.object_id}']").get_attribute("class")
        == "selected"
    )
    assert colour_pixels(page, (255, 204, 51)) > 20  # the selection's outline (#fc3)
    page.screenshot(path=str(ARTIFACTS / f"dashboard-picked-{width}x{height}.png"))
    fx, fy = page.evaluate(f"() => toScreen({10 * VOXEL_M}, {70 * VOXEL_M})")
    page.mouse.click(box["x"] + fx / ratio, box["y"] + fy / ratio)
    assert page.evaluate("window.tcsmDashboard.clicked.object") is None
    assert page.locator("#objects li.selected").count() == 0
    page.close()


def test_a_hidden_class_shows_what_lies_below_it(server, browser):
    with MapClient.http(server.url) as client:
        client.create_map("below", voxel_size_m=VOXEL_M)
        register(client, "below")
        client.post_observation("below", room_voxels(1, chair_at=(40, 40)))
    top = httpx.get(f"{server.url}/v1/maps/below/topdown").json()
    hidden = httpx.get(f"{server.url}/v1/maps/below/topdown", params={"hide": "chair"}).json()
    labels, under = array_from_wire(top["labels"]), array_from_wire(hidden["labels"])
    assert (labels == CHAIR).sum() == 64 and (under == CHAIR).sum() == 0
    assert np.all(under[labels == CHAIR] == FLOOR)  # the floor below the chair
    assert np.array_equal(under[labels != CHAIR], labels[labels != CHAIR])
    by_id = httpx.get(
        f"{server.url}/v1/maps/below/topdown", params={"hide": f"{CHAIR},{WALL}"}
    ).json()
    # the floor spans the map
    assert set(np.unique(array_from_wire(by_id["labels"])).tolist()) == {FLOOR}
    unknown = httpx.get(f"{server.url}/v1/maps/below/topdown", params={"hide": "sofa"})
    assert unknown.status_code == 404 and "no label 'sofa'" in unknown.json()["detail"]

    colours = {
        name: tuple(c)
        for name, c in zip(NAMES, class_colours(dict(enumerate(NAMES))).values(), strict=True)
    }
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(f"{server.url}/?map=below")
    page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
    page.evaluate("() => { state.stream && state.stream.abort(); }")
    floor_before, chair_before = (
        colour_pixels(page, colours["floor"]),
        colour_pixels(page, colours["chair"]),
    )
    renders = page.evaluate("window.tcsmDashboard.renders")
    page.click("#legend li[data-label='chair']")
    page.wait_for_function(f"window.tcsmDashboard.renders > {renders}", timeout=10_000)
    # where the chair was, the floor: no black hole
    assert colour_pixels(page, colours["chair"]) == 0
    assert colour_pixels(page, colours["floor"]) == pytest.approx(
        floor_before + chair_before, rel=0.02
    )
    page.close()


@pytest.mark.parametrize("size", [(800, 600), (1920, 1080)])
def test_nearest_to_an_agent_or_a_clicked_point_is_the_servers_answer(server, browser, size):
    from test_nearest import NAMES as ROOM_NAMES
    from test_nearest import two_rooms

    map_id = f"walk-{size[0]}"
    with MapClient.http(server.url) as client:
        client.create_map(map_id, voxel_size_m=VOXEL_M)
        client.register_labels(map_id, ROOM_NAMES)
        client.post_observation(map_id, two_rooms())
        T = np.eye(4)
        T[:3, 3] = (2.5, 1.0, 0.9)
        client.pose(map_id, "robot-1", T)
        by_server = client.nearest(map_id, "chair", (2.5, 1.0))
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.goto(f"{server.url}/?map={map_id}")
    page.wait_for_selector(
        "#nearest-from option[value='agent:robot-1']", state="attached", timeout=15_000
    )
    page.evaluate("() => { state.stream && state.stream.abort(); }")
    page.fill("#nearest-label", "chair")
    page.select_option("#nearest-from", "agent:robot-1")
    page.click("#nearest-form button")
    page.wait_for_function("() => window.tcsmDashboard.nearest", timeout=10_000)
    items = page.locator("#nearest li").all_inner_texts()
    assert [int(re.search(r"#(\d+)", t).group(1)) for t in items] == [
        o.object_id for o in by_server.objects
    ]
    assert "walk" in items[0] and f"{by_server.objects[1].distance_m:.1f} m" in items[1]
    page.screenshot(path=str(ARTIFACTS / f"dashboard-nearest-{size[0]}x{size[1]}.png"))
    # From a point clicked east of the wall, the east chair comes first.
    box = page.locator("#map-canvas").bounding_box()
    sx, sy, ratio = page.evaluate("() => [...toScreen(5.5, 1.0), window.devicePixelRatio || 1]")
    page.mouse.click(box["x"] + sx / ratio, box["y"] + sy / ratio)
    page.select_option("#nearest-from", "click")
    page.evaluate("() => { window.tcsmDashboard.nearest = null; }")
    page.click("#nearest-form button")
    page.wait_for_function("() => window.tcsmDashboard.nearest", timeout=10_000)
    first = page.evaluate("window.tcsmDashboard.nearest.objects[0]")
    assert first["centroid_W"][0] > 3.0 and first["distance_by"] == "path"
    page.locator("#nearest li").first.click()  # picks it, as a click in the object list does
    assert page.evaluate("state.selected") == first["object_id"]
    page.close()


def webgl_pixels(page) -> int:
    """How many pixels of the 3-D view are not its background."""
    return page.evaluate("""() => {
        const gl = document.querySelector('#view3d canvas');
        const c = document.createElement('canvas'); c.width = gl.width; c.height = gl.height;
        const x = c.getContext('2d'); x.drawImage(gl, 0, 0);
        const d = x.getImageData(0, 0, c.width, c.height).data;
        let n = 0;
        for (let p = 0; p < d.length; p += 4)
            if (d[p] !== 14 || d[p + 1] !== 15 || d[p + 2] !== 18) n++;
        return n; }""")


@pytest.mark.parametrize("size", [(800, 600), (1920, 1080)])
def test_the_3d_view_draws_the_voxels_objects_and_agents_without_the_ceiling(server, browser, size):
    map_id = f"three-d-{size[0]}"
    with MapClient.http(server.url) as client:
        client.create_map(map_id, voxel_size_m=VOXEL_M)
        register(client, map_id)
        (ceiling_id,) = client.register_labels(map_id, ["ceiling"]).values()
        room = room_voxels(1)
        i, j = np.meshgrid(np.arange(80), np.arange(80), indexing="ij")
        ceiling = np.stack([i.ravel(), j.ravel(), np.full(i.size, 50)], axis=1)
        index = np.concatenate([room.voxel_index, ceiling])
        labels = np.concatenate([room.class_id, np.full(len(ceiling), ceiling_id)])
        client.post_observation(map_id, voxel_observation(index, labels, 1))
        T = np.eye(4)
        T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # looking along +x, level (optical axes)
        T[:3, 3] = (1.0, 2.0, 0.9)
        client.pose(map_id, "robot-1", T)
        total = client.stats(map_id).voxels
        chair_voxels = client.stats(map_id).per_class["chair"]
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.goto(f"{server.url}/?map={map_id}")
    page.wait_for_function("window.tcsmDashboard.renders > 0", timeout=15_000)
    page.evaluate("() => { state.stream && state.stream.abort(); }")
    page.click("#view-3d")
    page.wait_for_function("() => window.tcsmDashboard.view3d.firstDrawMs !== null", timeout=60_000)
    drawn = page.evaluate("window.tcsmDashboard.view3d")
    # the ceiling hidden by default
    assert drawn["voxels"] == total and drawn["drawn"] == total - len(ceiling)
    assert drawn["agents"] == 1 and drawn["objects"] >= 1
    assert page.locator("#map-canvas").is_hidden() and page.locator("#view3d canvas").is_visible()
    covered = webgl_pixels(page)
    assert covered > 0.1 * size[0] * size[1] * 0.5, covered
    page.screenshot(path=str(ARTIFACTS / f"dashboard-3d-{size[0]}x{size[1]}.png"))
    # The legend hides a class in 3-D too; the ceiling comes back when asked for.
    loads = page.evaluate("window.tcsmDashboard.view3d.lastLoadMs")
    page.click("#legend li[data-label='chair']")
    page.wait_for_function(
        f"() => window.tcsmDashboard.view3d.drawn === {total - len(ceiling) - chair_voxels}",
        timeout=30_000,
    )
    page.check("#show-ceiling")
    page.wait_for_function(
        f"() => window.tcsmDashboard.view3d.drawn === {total - chair_voxels}", timeout=30_000
    )
    assert loads is not None
    # It orbits: frames keep coming while the camera turns.
    frames = page.evaluate("window.tcsmDashboard.view3d.frames")
    box = page.locator("#view3d").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] / 2 + 120, box["y"] + box["height"] / 2, steps=10)
    page.mouse.up()
    page.wait_for_function(
        f"() => window.tcsmDashboard.view3d.frames > {frames + 5}", timeout=10_000
    )
    page.click("#view-3d")  # back to the top view
    assert page.locator("#map-canvas").is_visible() and page.locator("#view3d").is_hidden()
    page.close()
