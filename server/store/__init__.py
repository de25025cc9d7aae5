"""The store: every map lives in one SQLite file and survives kill -9 and restarts.

docs/ARCHITECTURE.md "The store": one database file, WAL, `synchronous=FULL` by default, one writer
thread, the schema created and upgraded by sqlite-utils migrations. By concern:
- `schema`: the tables, their migrations, and reading and writing a map's rows;
- `log_format`: the log's payloads (the compact form logged, the wire form of older logs read);
- `state`: `MapState`, what is kept in memory per map (the map, its labels, objects, agents,
  lock, checkpoint bookkeeping, pending count), `AgentInfo`, `Ack` and the errors;
- `writer`: the writer thread: group commit, apply after the commit, acknowledge, checkpoints;
- `claim`: `Claim`, one store per database file (an flock on the file itself; `<db>.lock` names its
  holder);
- `registry`: `Store`, the maps of one file and what callers may ask of them.

Write path: `ingest` hands the observation to the writer thread, which takes every observation
waiting (group commit), validates each completely, and in one transaction logs each under the map's
next seq; after the commit it applies them to the maps in memory and only then acknowledges each
with its seq. So an acknowledged observation is on disk, and one that is not acknowledged is either
wholly logged or absent: start-up loads the blocks and replays the log after the checkpoint, in seq
order.

Every map is written only by the writer thread, which holds the map's lock while it applies a batch;
`read` runs a function on a map under that lock in the caller's thread, so no reader sees a
half-applied observation, readers never wait for a commit's fsync, and readers of different maps run
in parallel (numba's kernels release the GIL)."""

from tcsm.server.store.claim import DatabaseInUse
from tcsm.server.store.registry import DEFAULT_PATH, SYNCHRONOUS, LabelInUse, Store, TooManyLabels
from tcsm.server.store.schema import migrate, read_map
from tcsm.server.store.state import TRAIL_POSES, Ack, AgentInfo, MapExists, MapState, StoreError

__all__ = [
    "DEFAULT_PATH",
    "SYNCHRONOUS",
    "TRAIL_POSES",
    "Ack",
    "AgentInfo",
    "DatabaseInUse",
    "LabelInUse",
    "MapExists",
    "MapState",
    "Store",
    "StoreError",
    "TooManyLabels",
    "migrate",
    "read_map",
]
