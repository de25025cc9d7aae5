"""The zenoh key space of tcsm (docs/ARCHITECTURE.md "Zenoh key space"): every key is built here.

| key expression | who | what |
|---|---|---|
| `tcsm/<map>/obs/<agent>` | agents put | an observation (msgpack or JSON), best effort |
| `tcsm/<map>/ingest` | agents get | an observation; the reply: its ack, after the commit |
| `tcsm/<map>/delta` | the owner publishes | voxels changed in seq_from..seq_to |
| `tcsm/<map>/q/<query>` | the owner answers | the queries (`QUERIES`) |
| `tcsm/<map>/admin/<op>` | the owner answers | the admin operations (`ADMIN_OPS`) |
| `tcsm/<map>/agents/<agent>/pose` | agents put | a pose heartbeat |
| `tcsm/<map>/alive/<agent>` | agents declare | a liveliness token: the agent is up |
| `tcsm/@/maps` | every server answers | the maps it owns |
| `tcsm/@/servers/<server>` | servers declare | a liveliness token: the server is up |

The queries and admin operations are those of the operation table (`tcsm.schemas.operations`). Map
and agent ids are zenoh key chunks (`tcsm.schemas.api.check_id`). A server owns the maps that match
its patterns (shell globs like `lab-*`), declared as key expressions (`lab-$*`)."""

from __future__ import annotations

from tcsm.schemas.api import check_id
from tcsm.schemas.operations import OPERATIONS

ROOT = "tcsm"
# The operation table's queries and admin operations, in its order.
QUERIES = tuple(op.key_kind[1] for op in OPERATIONS.values() if op.key_kind[0] == "q")
ADMIN_OPS = tuple(op.key_kind[1] for op in OPERATIONS.values() if op.key_kind[0] == "admin")
MAPS = f"{ROOT}/@/maps"
SERVERS = f"{ROOT}/@/servers/*"  # every server's liveliness token


def observations(map_id: str, agent_id: str) -> str:
    return f"{ROOT}/{check_id(map_id)}/obs/{check_id(agent_id, 'agent id')}"


def ingest(map_id: str) -> str:
    return f"{ROOT}/{check_id(map_id)}/ingest"


def delta(map_id: str) -> str:
    return f"{ROOT}/{check_id(map_id)}/delta"


def query(map_id: str, name: str) -> str:
    if name not in QUERIES:
        raise ValueError(f"unknown query {name!r}; queries: {', '.join(QUERIES)}")
    return f"{ROOT}/{check_id(map_id)}/q/{name}"


def admin(map_id: str, op: str) -> str:
    if op not in ADMIN_OPS:
        raise ValueError(f"unknown admin operation {op!r}; operations: {', '.join(ADMIN_OPS)}")
    return f"{ROOT}/{check_id(map_id)}/admin/{op}"


def pose(map_id: str, agent_id: str) -> str:
    return f"{ROOT}/{check_id(map_id)}/agents/{check_id(agent_id, 'agent id')}/pose"


def alive(map_id: str, agent_id: str) -> str:
    return f"{ROOT}/{check_id(map_id)}/alive/{check_id(agent_id, 'agent id')}"


def server(server_id: str) -> str:
    return f"{ROOT}/@/servers/{check_id(server_id, 'server id')}"


def map_pattern(glob: str) -> str:
    """A key chunk matching the map ids of a shell glob: `*` -> `*`, `lab-*` -> `lab-$*`."""
    if glob == "*":
        return "*"
    if any(c in glob for c in "?[]"):
        raise ValueError(f"map pattern {glob!r}: only '*' is supported as a wildcard")
    check_id(glob.replace("*", "x"), "map pattern")
    return glob.replace("*", "$*")


def owner_keys(chunk: str) -> dict[str, str]:
    """What the owner of the maps matching a `map_pattern` chunk declares: its queryables
    (queries, admin, ingest) and its subscriptions (observations, poses, liveliness)."""
    return {
        "queries": f"{ROOT}/{chunk}/q/*",
        "admin": f"{ROOT}/{chunk}/admin/*",
        "ingest": f"{ROOT}/{chunk}/ingest",
        "observations": f"{ROOT}/{chunk}/obs/*",
        "poses": f"{ROOT}/{chunk}/agents/*/pose",
        "alive": f"{ROOT}/{chunk}/alive/*",
    }


def token_keys(chunk: str, agent: str = "*") -> dict[str, str]:
    """What a client of the maps matching a `map_pattern` chunk follows (deltas, every agent's
    poses and liveliness) and, as agent `agent` (`*`: any), puts (its observations and pose) and
    declares (its liveliness): the key expressions of the bus's access rules."""
    return {
        "delta": f"{ROOT}/{chunk}/delta",
        "poses": f"{ROOT}/{chunk}/agents/*/pose",
        "alive": f"{ROOT}/{chunk}/alive/*",
        "observations_of": f"{ROOT}/{chunk}/obs/{agent}",
        "pose_of": f"{ROOT}/{chunk}/agents/{agent}/pose",
        "alive_of": f"{ROOT}/{chunk}/alive/{agent}",
    }


# every tcsm key but the listing (`**` matches no verbatim chunk such as `@`)
EVERYTHING = f"{ROOT}/**"


def parse(key: str) -> tuple[str, str, tuple[str, ...]]:
    """(map id, kind, rest) of a tcsm key, e.g. ("home", "q", ("stats",)); ValueError otherwise."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"{key!r} is not a tcsm key")
    return parts[1], parts[2], tuple(parts[3:])
