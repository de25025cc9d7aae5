"""Every Python snippet of the README, run as written from the README itself: in order, in one
namespace (a later snippet uses the frame of "Using the map from Python"), from a folder laid out
as the repository's root (its `tests/data`), against a real `tcsm serve` on the README's own
addresses (http://127.0.0.1:8000, zenoh tcp/127.0.0.1:7447), with a labelled bag `recording`
(the bag snippet's input)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import ros_samples as rs
from test_ingest import N_FRAMES, direct_frame

from tcsm.client import MapClient
from tcsm.client.local import LocalServer, wait_until
from tcsm.schemas.frame import UNLABELED
from tcsm.server.map import SemanticMap
from tcsm.server.store import Store

ROOT = Path(__file__).resolve().parent.parent


def readme_snippets() -> list[tuple[int, str]]:
    """(line, code) of every ```python block of the README."""
    readme = (ROOT / "README.md").read_text()
    return [(readme[:m.start()].count("\n") + 2, m.group(1)) for m in re.finditer(r"^```python\n(.*?)^```", readme,
                                                                                  re.M | re.S)]


def test_every_readme_snippet_runs_as_written_and_does_what_it_says(tmp_path, monkeypatch):
    snippets = readme_snippets()
    assert len(snippets) >= 7
    (tmp_path / "tests").symlink_to(ROOT / "tests")  # the snippets name the sample data from the root
    rs.write_bag(tmp_path / "recording", "mcap", rs.sample_messages(rs.sample_frames(), labelled=True))
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__readme__"}
    with LocalServer(tmp_path / "served.db", "--zenoh-listen", "tcp/127.0.0.1:7447", port=8000):
        for line, code in snippets:
            exec(compile(code, f"README.md, the snippet at line {line}", "exec"), namespace)  # as written
        with MapClient.http("http://127.0.0.1:8000") as client:
            # the three real frames of "Getting real data in", fused as integrating them directly
            direct = SemanticMap(voxel_size_m=0.05)
            for i in range(N_FRAMES):
                direct.integrate(direct_frame(i))
            wait_until(lambda: client.stats("office").observations == N_FRAMES, 30, "the snippet's frames")
            assert client.stats("office").voxels == direct.n_voxels
            # the labelled bag: its class ids registered (class-<id>: no label map), not refused nor dropped
            labels = client.labels("lab")
            assert labels and all(name.startswith("class-") for name in labels.values())
            lab = client.transport.call("voxels", "lab")
            assert len(lab["label"]) > 0 and set(np.unique(lab["label"]).tolist()) - {UNLABELED} <= set(labels)
            kitchen = client.stats("kitchen")  # the frame, then its voxels: the same agent_seq, a duplicate
            assert kitchen.seq == 1 and kitchen.per_class["chair"] > 0 and client.labels("kitchen")[0] == "chair"
            assert client.stats("home").seq == 1  # the httpx snippet's
    assert namespace["result"].voxels_updated > 0 and len(namespace["near"]) > 0  # the frame's class 0 near
    assert len(namespace["voxels"]["index"]) > 0  # the replica's copy
    with Store(tmp_path / "tcsm.db") as store:  # the store snippet's file
        assert store.labels("home") == {0: "refrigerator", 1: "tv_monitor"} and store.read("home", lambda m: m.seq) == 1
