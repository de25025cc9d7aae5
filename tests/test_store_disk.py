"""The store on a full disk and on a read-only disk: clear errors, no corruption, nothing lost.

The disks are small tmpfs mounts, which need root: without it the tests skip, saying so (they fail
instead where every test must run, as in .ci/run: tests/needs.py).
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
from pathlib import Path

import needs
import numpy as np
import pytest
import store_child

from tcsm.server.store import Store, StoreError


@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "disk"
    mount.mkdir()
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1536k", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
        check=False,
    )
    if result.returncode != 0:
        needs.missing(f"cannot mount a small tmpfs (needs root): {result.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def remount(mount: Path, options: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{options}", str(mount)], check=True)


def copy_out(mount: Path, target: Path) -> Path:
    target.mkdir()
    for name in os.listdir(mount):
        shutil.copy(mount / name, target / name)
    return target / "tcsm.db"


def test_a_full_disk_refuses_new_observations_and_keeps_the_acknowledged_ones(small_disk, tmp_path):
    store = Store(small_disk / "tcsm.db", checkpoint_every_observations=10_000)
    store_child.create_map(store, "crash")
    acked, error = [], None
    for i in range(2000):
        try:
            acked.append(store.ingest("crash", store_child.stream_frame(i)).seq)
        except StoreError as raised:
            error = raised
            break
    assert error is not None, "the disk never filled"
    assert "full" in str(error) and "nothing was written" in str(error)
    assert acked == list(range(1, len(acked) + 1)) and len(acked) > 5
    # The store still answers, and its map is the acknowledged prefix.
    assert store.read("crash", lambda m: m.seq) == len(acked)
    with pytest.raises(StoreError):
        store.ingest("crash", store_child.stream_frame(len(acked)))
    try:
        store.close()  # its checkpoint may not fit either: then it says so, and the log stays
    except StoreError as closing:
        assert "checkpoint" in str(closing)
    saved = copy_out(small_disk, tmp_path / "saved")
    with sqlite3.connect(saved) as connection:
        assert connection.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    with Store(saved) as reopened:
        assert reopened.read("crash", lambda m: m.seq) == len(acked)
        state = reopened.read("crash", lambda m: m.voxel_state())
    expected = store_child.reference_map(len(acked)).voxel_state()
    assert np.array_equal(state.index, expected.index) and np.array_equal(
        state.confidences, expected.confidences
    )


def test_a_read_only_disk_gives_a_clear_error_and_the_data_stays(small_disk):
    # (Linux refuses to remount a disk read-only while a store holds its file open for writing,
    # so the store meets the read-only disk when it starts.)
    with Store(small_disk / "tcsm.db") as store:
        store_child.create_map(store, "crash")
        for i in range(5):
            store.ingest("crash", store_child.stream_frame(i))
    remount(small_disk, "ro")
    try:
        with pytest.raises(
            StoreError,
            match=r"cannot open .*tcsm.db: .*(readonly|read-only|Read-only file system|unable to "
            r"open)",
        ):
            Store(small_disk / "tcsm.db")
    finally:
        remount(small_disk, "rw")
    with Store(small_disk / "tcsm.db") as reopened:
        assert reopened.read("crash", lambda m: m.seq) == 5
