"""numba's on-disk cache where neither the package's folder nor the user's cache folder can be
written (a package installed by root, run by a service user without a home): the kernels still
compile, cached in a private folder, with a warning (`tcsm.schemas.numba_cache`). The read-only
places are a tmpfs remounted read-only, which needs root (as tests/test_store_disk.py)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import needs
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
KERNEL = textwrap.dedent("""
    import numba
    {guard}
    @numba.njit(cache=True)
    def twice(x):
        return 2 * x
    """)


@pytest.fixture
def read_only_places(tmp_path):
    mount = tmp_path / "ro"
    mount.mkdir()
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
        check=False,
    )
    if result.returncode != 0:
        needs.missing(f"cannot mount a small tmpfs (needs root): {result.stderr.strip()}")
    try:
        (mount / "home").mkdir()
        guard = "from tcsm.schemas.numba_cache import ensure_cache\nensure_cache(__file__)"
        (mount / "guarded.py").write_text(KERNEL.format(guard=guard))
        (mount / "plain.py").write_text(KERNEL.format(guard=""))
        subprocess.run(["mount", "-o", "remount,ro", str(mount)], check=True)
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def run_kernel(mount: Path, module: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "XDG_"))}
    env["HOME"] = str(mount / "home")  # numba's user-wide cache: ~/.cache/numba, read-only here
    code = (
        f"import sys; sys.path.insert(0, {str(mount)!r}); import {module}; "
        f"print({module}.twice(21))"
    )
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )


def test_kernels_compile_where_no_cache_folder_can_be_written(read_only_places):
    plain = run_kernel(read_only_places, "plain")  # what numba does alone: refuses at import
    assert plain.returncode != 0 and "no locator available" in plain.stderr, plain.stderr[-500:]
    guarded = run_kernel(read_only_places, "guarded")
    assert guarded.returncode == 0 and guarded.stdout.strip() == "42", guarded.stderr[-500:]
    assert "cached in /" in guarded.stderr and "NUMBA_CACHE_DIR" in guarded.stderr


def test_every_module_that_caches_kernels_ensures_a_cache_first():
    for folder in ("schemas", "server", "client", "agent", "bench"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            text = path.read_text()
            cached = [m.start() for m in re.finditer(r"cache=True", text)]
            if not cached or path.name == "numba_cache.py":
                continue
            guard = text.find("\nensure_cache(__file__)")
            assert 0 <= guard < cached[0], (
                f"{path.relative_to(ROOT)} caches kernels without ensure_cache(__file__) first"
            )


def kernels_in(cache: Path) -> set[str]:
    """The kernels numba has compiled into `cache` (its index files,
    `<module>.<function>-<line>...`)."""
    return {p.name.split("-")[0] for p in cache.rglob("*.nbi")}


def test_the_server_compiles_its_kernels_before_it_answers_not_in_the_first_request(tmp_path):
    # A fresh install: nothing cached. The first real frame (a Kinect frame of the 3DMatch sample,
    # labelled) must find the ingest and query kernels compiled already, not compile them inside
    # its request (16 s here before, past httpx's default 5 s timeout).
    from test_ingest import direct_frame

    from tcsm.client import MapClient
    from tcsm.client.local import LocalServer

    cache = tmp_path / "numba-cache"
    cache.mkdir()
    with LocalServer(
        tmp_path / "m.db", env={"NUMBA_CACHE_DIR": str(cache)}, startup_timeout_s=300
    ) as server:
        before = kernels_in(cache)
        assert {
            "update.frame_keys",
            "update.integrate_rows",
            "free_space.free_space_image",
            "free_space.seen_through_rows",
            "free_space.decay_rows",
            "objects.link_components",
            "layers._columns",
        } <= before, sorted(before)
        with MapClient.http(server.url) as client:
            client.create_map("office")
            ids = client.register_labels("office", ["chair", "wall"])
            frame = direct_frame(0)
            columns = np.broadcast_to(np.arange(frame.depth.shape[1])[None, :], frame.depth.shape)
            labels = np.where(columns < 320, ids["chair"], ids["wall"])
            client.post_frame("office", direct_frame(0, labels.astype(np.uint16)))
            client.objects("office")
            client.semantic("office", "chair")
            client.layers("office", (-2, -2, 2, 2))
        compiled_in_requests = kernels_in(cache) - before
        assert not compiled_in_requests, sorted(compiled_in_requests)
        assert "compiled the map's kernels" in server.output()


def test_the_kernels_cached_with_an_older_pools_are_dropped(tmp_path):
    """Every kernel module inlines pools' helpers, and numba checks only a kernel's own file."""
    from tcsm.server.kernels.pools import drop_caches_compiled_with_other_helpers

    source, cache = tmp_path / "pools.py", tmp_path / "__pycache__"
    cache.mkdir()
    source.write_text("HELPER = 1\n")
    drop_caches_compiled_with_other_helpers(source, cache)  # the first stamp
    kept = [
        cache / "update.integrate_rows-1.py311.nbi",
        cache / "update.integrate_rows-1.py311.1.nbc",
    ]
    for compiled in kept:
        compiled.write_bytes(b"compiled")
    drop_caches_compiled_with_other_helpers(source, cache)  # pools unchanged: the kernels stay
    assert all(compiled.exists() for compiled in kept)
    source.write_text("HELPER = 2\n")
    drop_caches_compiled_with_other_helpers(source, cache)  # pools changed: they go
    assert not any(compiled.exists() for compiled in kept)
    assert (cache / "pools.sha256").exists()
