"""The README's walkthrough and every Python snippet of docs/, run as written from the files
themselves, each snippet in a namespace of its own (so none leans on a name another defined).

The walkthrough ("Connect your robot") runs block by block in order, from a folder laid out as the
repository's root (its `tests/data`) holding a labelled ROS 2 bag `recording`: the TOML block is
written as `tokens.toml`, `tcsm serve ...` is started as written (on the README's own addresses,
http://127.0.0.1:8000 and zenoh tcp/127.0.0.1:7447), every other `tcsm` line runs and must exit
0, and each Python block is executed. Then the docs' snippets run against a server without
tokens on the same addresses."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
import ros_samples as rs
from test_ingest import N_FRAMES, direct_frame

from tcsm.client import MapClient, TcsmError
from tcsm.client.local import LocalServer, wait_until
from tcsm.schemas.frame import UNLABELED
from tcsm.server.map import SemanticMap
from tcsm.server.store import Store

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
GUIDES = ("MAP.md", "DATA.md", "SERVER.md", "SIMULATION.md", "DEVELOPMENT.md")
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.M | re.S)


def blocks(text: str) -> list[tuple[int, str, str]]:
    """(line, language, code) of every fenced block of a markdown text, in order."""
    return [
        (text[: m.start()].count("\n") + 2, m.group(1), m.group(2)) for m in FENCE.finditer(text)
    ]


def section(text: str, title: str) -> str:
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert match, f"no '## {title}' section"
    return match.group(1)


def run_python(code: str, where: str) -> dict:
    namespace: dict = {"__name__": "__snippet__"}
    exec(compile(code, where, "exec"), namespace)  # as written
    return namespace


def tcsm_command(line: str) -> list[str]:
    words = shlex.split(line)
    assert words[0] == "tcsm", line
    return [sys.executable, "-m", "tcsm.schemas.cli", *words[1:]]


@pytest.fixture
def root_like(tmp_path, monkeypatch):
    """A folder laid out as the repository's root, with a labelled bag `recording`."""
    # the snippets name the sample data from the root
    (tmp_path / "tests").symlink_to(ROOT / "tests")
    rs.write_bag(
        tmp_path / "recording", "mcap", rs.sample_messages(rs.sample_frames(), labelled=True)
    )
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_the_readme_walkthrough_runs_as_written_and_does_what_it_says(root_like, capsys):
    walkthrough = blocks(section(README, "Connect your robot"))
    languages = [language for _, language, _ in walkthrough]
    assert languages.count("python") >= 2 and "toml" in languages and "bash" in languages
    server = None
    try:
        for line, language, code in walkthrough:
            where = f"README.md, the {language} block at line {line} of 'Connect your robot'"
            if language == "toml":
                (root_like / "tokens.toml").write_text(code)
            elif language == "bash":
                for command in (
                    c for c in code.splitlines() if c.strip() and not c.startswith("#")
                ):
                    if command.startswith("tcsm serve"):
                        log = (root_like / "serve.log").open("w")
                        server = subprocess.Popen(tcsm_command(command), stdout=log, stderr=log)
                        wait_until(lambda s=server: _answers("http://127.0.0.1:8000", s), 60, where)
                    else:
                        result = subprocess.run(
                            tcsm_command(command),
                            capture_output=True,
                            text=True,
                            timeout=300,
                            check=False,
                        )
                        assert result.returncode == 0, f"{where}: {command}\n{result.stderr}"
            elif language == "python":
                run_python(code, where)
        assert server is not None, "the walkthrough starts no server"
        printed = capsys.readouterr().out
        assert re.search(
            r"^chair \d+ at \[.*\]: \d+\.\d\d m \((path|straight)\)$", printed, re.M
        ), printed
        robot = MapClient.http("http://127.0.0.1:8000", token=_secret("robot-1"))
        home = robot.stats("home")
        assert home.observations == 1 + len(rs.sample_frames())  # the Python frame and the bag's
        assert home.per_class["chair"] > 0 and robot.nearest("home", "chair", (0.0, 0.0)).objects
        labels = set(robot.labels("home").values())
        assert {"chair", "sofa", "table"} <= labels and any(n.startswith("class-") for n in labels)
        with pytest.raises(TcsmError) as refused:  # the LAN server needs a token
            MapClient.http("http://127.0.0.1:8000", retries=0).stats("home")
        assert refused.value.status == 401
    finally:
        if server is not None:
            server.terminate()
            server.wait(timeout=60)


def _answers(url: str, server: subprocess.Popen) -> bool:
    if server.poll() is not None:
        raise RuntimeError(
            f"tcsm serve exited with {server.returncode}: {Path('serve.log').read_text()}"
        )
    try:
        return httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200
    except httpx.TransportError:
        return False


def _secret(name: str) -> str:
    tokens = Path("tokens.toml").read_text()
    return re.search(rf'name = "{name}"\nsecret = "([^"]+)"', tokens).group(1)


def test_every_python_snippet_of_the_docs_runs_on_its_own(root_like, monkeypatch):
    snippets = [
        (guide, line, code)
        for guide in GUIDES
        for line, language, code in blocks((ROOT / "docs" / guide).read_text())
        if language == "python"
    ]
    assert len(snippets) >= 6
    namespaces = {}
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with LocalServer(
        root_like / "served.db", "--zenoh-listen", "tcp/127.0.0.1:7447", port=8000, env=env
    ):
        for guide, line, code in snippets:
            namespaces[(guide, line)] = run_python(
                code, f"docs/{guide}, the snippet at line {line}"
            )
        with MapClient.http("http://127.0.0.1:8000") as client:
            # DATA.md's three real frames, fused as integrating them directly
            direct = SemanticMap(voxel_size_m=0.05)
            for i in range(N_FRAMES):
                direct.integrate(direct_frame(i))
            wait_until(
                lambda: client.stats("office").observations == N_FRAMES, 30, "the snippet's frames"
            )
            assert client.stats("office").voxels == direct.n_voxels
            # the labelled bag: its class ids registered (class-<id>: no label map), not refused nor
            # dropped
            labels = client.labels("lab")
            assert labels and all(name.startswith("class-") for name in labels.values())
            lab = client.transport.call("voxels", "lab")
            assert len(lab["label"]) > 0 and set(np.unique(lab["label"]).tolist()) - {
                UNLABELED
            } <= set(labels)
            # the frame, then its voxels: the same agent_seq, a duplicate
            kitchen = client.stats("kitchen")
            assert (
                kitchen.seq == 1
                and kitchen.per_class["chair"] > 0
                and client.labels("kitchen")[0] == "chair"
            )
            assert client.stats("home").seq == 1  # the httpx snippet's
    first = next(ns for (guide, _), ns in namespaces.items() if guide == "MAP.md")
    assert first["result"].voxels_updated > 0 and len(first["near"]) > 0  # the frame's class 0 near
    # the replica
    assert any(len(ns.get("voxels", {}).get("index", ())) > 0 for ns in namespaces.values())
    with Store(root_like / "tcsm.db") as store:  # the store snippet's file
        assert (
            store.labels("home") == {0: "refrigerator", 1: "tv_monitor"}
            and store.read("home", lambda m: m.seq) == 1
        )
