"""`tcsm eval --cluster ADDRESS`: the evaluation's units as the tasks of a Ray cluster.

A unit is independent of every other (its own house, task sequence and maps), so on a cluster
each runs as one Ray task that starts its own `tcsm serve` on a fresh database in the node's
temporary directory, runs the unit against it and returns its episode records. The driver (the
`tcsm eval` process) records each unit as it comes back, in the same results database as a
local run, so an interrupted cluster run resumes as a local one does (and a run may go on
locally where a cluster run stopped, or the other way round).

Every node needs tcsm installed at the driver's version, with the `cluster` extra
(`pip install 'tcsm[cluster]'`): a task refuses to run on a node whose `code_version()` differs
from the driver's, since its episodes would be another code's.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

from tcsm.agent.eval.experiments import Unit
from tcsm.agent.eval.results import code_version
from tcsm.agent.eval.runner import run_unit
from tcsm.agent.nav.runner import local_server

CPUS_PER_UNIT = 1  # one agent process; its server mostly waits on it


class ClusterError(RuntimeError):
    """The cluster could not be reached or used; says why."""


def _ray():
    try:
        import ray
    except ImportError as error:
        raise ClusterError("--cluster needs Ray: pip install 'tcsm[cluster]'") from error
    return ray


def run_unit_alone(unit: Unit, driver_version: str) -> list[dict]:
    """One unit on this node, against a server of its own on a temporary database."""
    here = code_version()
    if here != driver_version:
        raise ClusterError(
            f"this node runs tcsm {here}, the driver {driver_version}: install the same version"
        )
    with tempfile.TemporaryDirectory(prefix="tcsm-eval-") as directory:
        with local_server(Path(directory) / "maps.db") as url:
            return run_unit(unit, url)


def run_on_cluster(address: str, todo: list[Unit]) -> Iterator[tuple[int, list[dict]]]:
    """Run the units on the Ray cluster at `address` (`host:port` of its head, `ray://host:port`
    for Ray Client, or `auto`); yields (index into `todo`, the unit's records) as each finishes.
    A failed unit raises (its error as the node raised it) after the units already done were
    yielded, so they are recorded."""
    ray = _ray()
    try:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise ClusterError(f"cannot join the Ray cluster at {address}: {error}") from error
    try:
        task = ray.remote(num_cpus=CPUS_PER_UNIT, max_retries=0)(run_unit_alone)
        version = code_version()
        pending = {task.remote(unit, version): index for index, unit in enumerate(todo)}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                index = pending.pop(ref)
                try:
                    rows = ray.get(ref)
                except ray.exceptions.RayTaskError as error:
                    for other in pending:
                        ray.cancel(other, force=True)
                    raise ClusterError(
                        f"unit {todo[index].key} failed on the cluster: "
                        f"{getattr(error, 'cause', error)!r}"
                    ) from error
                yield index, rows
    finally:
        ray.shutdown()
