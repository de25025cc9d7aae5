"""`tcsm bench --fleet`: a fleet's load with faults, against a real `tcsm serve` killed and
restarted.

Agents (threads, half over REST, half over zenoh, each its own `MapClient` and zenoh session) post
small voxel observations as fast as they are acknowledged, while a dashboard watches the map's
server-sent events, a planner asks heavy queries (objects, layers, line of sight) every few seconds
and replicas follow the delta stream. Every few seconds the server is SIGKILLed and restarted on the
same database and ports. Everyone retries what failed, observations with the same `agent_seq`
(retries are harmless by design), and every reply is classified.

Each observation of agent `a` with agent_seq `k` touches `VOXELS_PER_OBSERVATION` voxels nobody else
touches, one hit each, so its presence is checkable: after every kill (the server dead) the
database's log holds seqs 1..N without a gap, each (agent, agent_seq) once, every acknowledged
observation under its acknowledged seq; after every restart the served map holds each acknowledged
observation's voxels with `last_seq` = its seq and one hit. At the end the log holds exactly the
acknowledged observations and every replica equals the server's snapshot.

`run_fleet` returns the figures and a list of `violations` (empty when every promise held); the test
runs it with CI sizes, `tcsm bench --fleet` with full ones."""

from __future__ import annotations

import itertools
import json
import random
import signal
import sqlite3
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from tcsm.client import MapClient, MapReplica, NoReplyError, TcsmError
from tcsm.client.local import LocalServer, free_port, wait_until
from tcsm.client.progress import Progress
from tcsm.schemas.voxels import VoxelObservation, pack_keys

MAP_ID = "fleet"
VOXEL_SIZE_M = 0.1
NAMES = ["wall", "chair", "sofa", "table", "bed", "plant", "tv_monitor", "sink"]
VOXELS_PER_OBSERVATION = 8
STRIP_VOXELS = VOXELS_PER_OBSERVATION + 2  # an agent's strip in x, with a gap to the next one's
ROWS = 200  # an agent's observations fill rows in y, then the next layer up in z
# doubled on every failed attempt up to RETRY_PAUSE_MAX_S, as a polite client does:
RETRY_PAUSE_S = 0.05
RETRY_PAUSE_MAX_S = 0.5  # a fleet retrying flat out would slow the restart it waits for
OBSERVATION_DEADLINE_S = 90.0  # an agent gives up on one observation after this (a violation)
# ok; no reply (the server was down, starting, or killed with the request in flight); the
# server's documented 503; a stream cut by the kill. Anything else is a violation.
EXPECTED_OUTCOMES = ("ok", "no reply", "503", "disconnected")


def observation_voxels(agent: np.ndarray, agent_seq: np.ndarray) -> np.ndarray:
    """The voxels (N * VOXELS_PER_OBSERVATION, 3) of observations `agent_seq` of agents `agent`
    (arrays of N): a row of each agent's own strip, one layer up every ROWS observations."""
    j = np.arange(VOXELS_PER_OBSERVATION)
    x = (np.asarray(agent)[:, None] * STRIP_VOXELS + j).ravel()
    y = np.repeat(np.asarray(agent_seq) % ROWS, VOXELS_PER_OBSERVATION)
    z = np.repeat(np.asarray(agent_seq) // ROWS, VOXELS_PER_OBSERVATION)
    return np.stack([x, y, z], axis=1).astype(np.int32)


def observation(agent: int, agent_seq: int, class_id: int) -> VoxelObservation:
    """Observation `agent_seq` of agent `agent`: one hit on each of its own voxels."""
    index = observation_voxels(np.array([agent]), np.array([agent_seq]))
    count = len(index)
    confidence = np.random.default_rng([agent, agent_seq]).uniform(0.5, 1.0, count)
    return VoxelObservation(
        index,
        np.full(count, class_id, np.uint16),
        np.ones(count, np.uint32),
        confidence,
        np.zeros(count),
        VOXEL_SIZE_M,
        "weighted",
        0.2,
        f"agent-{agent:02d}",
        agent_seq,
        stamp_s=float(agent_seq),
    )


def outcome_of(error: TcsmError) -> str:
    """How a failed call is counted: `no reply` (the client's NoReplyError: nothing answered in
    time; with retries=0 every attempt is seen), `503` (the server said it cannot serve now:
    documented, retry), or `<status>` (a violation)."""
    return "no reply" if isinstance(error, NoReplyError) else str(error.status)


def percentiles_ms(seconds: list[float]) -> dict:
    if not seconds:
        return {"n": 0}
    ms = np.asarray(seconds) * 1e3
    return {
        "n": len(ms),
        "p50_ms": float(np.percentile(ms, 50)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


class Ledger:
    """What every participant saw, under one lock: acknowledgements, outcomes, violations."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        # (agent, agent_seq) -> (seq, when, who)
        self.acks: dict[tuple[str, int], tuple[int, float, str]] = {}
        self.duplicates = 0
        self.outcomes: dict[str, Counter] = {}  # who -> outcome -> count
        self.latency_s: dict[str, list[float]] = {}  # who -> one successful call each
        self.until_ack_s: list[float] = []  # first attempt -> acknowledgement, retries included
        self.violations: list[str] = []
        self.unexpected: list[str] = []
        self.acknowledged_lost = 0  # the most acknowledged observations any check found missing

    def count(self, who: str, outcome: str, detail: str = "") -> None:
        with self.lock:
            self.outcomes.setdefault(who, Counter())[outcome] += 1
            if outcome not in EXPECTED_OUTCOMES:
                self.unexpected.append(f"{who}: {outcome} {detail[:200]}")

    def timed(self, who: str, seconds: float) -> None:
        with self.lock:
            self.latency_s.setdefault(who, []).append(seconds)

    def acknowledged(
        self, who: str, agent_id: str, agent_seq: int, seq: int, duplicate: bool, first_try: float
    ) -> None:
        now = time.monotonic()
        with self.lock:
            known = self.acks.get((agent_id, agent_seq))
            if known is not None and known[0] != seq:
                self.violations.append(
                    f"{agent_id}/{agent_seq} acknowledged as seq {known[0]}, then as {seq}"
                )
            self.acks.setdefault((agent_id, agent_seq), (seq, now, who))
            self.duplicates += bool(duplicate)
            self.until_ack_s.append(now - first_try)

    def violation(self, text: str) -> None:
        with self.lock:
            self.violations.append(text)

    def checked(self, when: str, problems: list[str], lost: int) -> None:
        with self.lock:
            self.violations.extend(f"{when}: {problem}" for problem in problems)
            self.acknowledged_lost = max(self.acknowledged_lost, lost)

    def acked_now(self) -> dict[tuple[str, int], int]:
        with self.lock:
            return {key: seq for key, (seq, _, _) in self.acks.items()}


def run_agent(
    client: MapClient,
    who: str,
    agent: int,
    class_id: int,
    ledger: Ledger,
    stop: threading.Event,
    max_observations: int | None,
) -> None:
    """Post observations 0, 1, ... until told to stop; each until it is acknowledged."""
    agent_seq = 0
    while not stop.is_set() and (max_observations is None or agent_seq < max_observations):
        obs = observation(agent, agent_seq, class_id)
        first_try = time.monotonic()
        for attempt in itertools.count():
            start = time.monotonic()
            try:
                ack = client.post_observation(MAP_ID, obs)
            except TcsmError as error:
                outcome = outcome_of(error)
                ledger.count(who, outcome, error.detail)
                if outcome not in ("no reply", "503"):
                    # a refusal: retrying would not change it (the ledger has it as a violation)
                    break
                if time.monotonic() - first_try > OBSERVATION_DEADLINE_S:
                    ledger.violation(
                        f"{obs.agent_id}/{agent_seq} not acknowledged within "
                        f"{OBSERVATION_DEADLINE_S} s"
                    )
                    return
                time.sleep(min(RETRY_PAUSE_S * 2**attempt, RETRY_PAUSE_MAX_S))
                continue
            ledger.count(who, "ok")
            ledger.timed(who, time.monotonic() - start)
            ledger.acknowledged(who, obs.agent_id, agent_seq, ack.seq, ack.duplicate, first_try)
            break
        agent_seq += 1


def watch_dashboard(url: str, ledger: Ledger, stop: threading.Event, state: dict) -> None:
    """The dashboard's side of the protocol: follow the map's server-sent events, reconnecting
    whenever the stream ends or breaks; the seq it shows never goes back (a committed
    observation survives a restart)."""
    import httpx

    with httpx.Client(base_url=url, timeout=httpx.Timeout(5.0, read=15.0)) as http:
        while not stop.is_set():
            try:
                with http.stream("GET", f"/v1/maps/{MAP_ID}/events") as response:
                    if response.status_code != 200:
                        response.read()
                        ledger.count("dashboard", str(response.status_code), response.text)
                        stop.wait(0.2)
                        continue
                    ledger.count("dashboard", "ok")
                    state["connects"] += 1
                    event = None
                    for line in response.iter_lines():
                        if stop.is_set():
                            return
                        if line.startswith("event:"):
                            event = line.split(":", 1)[1].strip()
                        elif line.startswith("data:") and event == "change":
                            seq = int(json.loads(line.split(":", 1)[1])["seq"])
                            if seq < state["seq"]:
                                ledger.violation(
                                    f"the dashboard saw seq {seq} after {state['seq']}"
                                )
                            state["seq"] = max(state["seq"], seq)
                            state["events"] += 1
            except httpx.ConnectError:
                ledger.count("dashboard", "no reply")
            except (httpx.RemoteProtocolError, httpx.ReadError, httpx.ReadTimeout):
                ledger.count("dashboard", "disconnected")  # the server was killed mid-stream
            stop.wait(0.2)


def heavy_queries(
    clients: dict[str, MapClient],
    agents: int,
    every_s: float,
    ledger: Ledger,
    stop: threading.Event,
) -> None:
    """A planner's heavy queries every `every_s`, over each transport in turn: the object
    inventory, layers of the whole fleet's area, pairwise line of sight across it."""
    width_m, depth_m = agents * STRIP_VOXELS * VOXEL_SIZE_M, ROWS * VOXEL_SIZE_M
    box = (-1.0, -1.0, width_m + 1.0, depth_m + 1.0)
    rng = np.random.default_rng(0)
    points = rng.uniform((0.0, 0.0, 0.5), (width_m, depth_m, 0.5), (64, 3))
    calls = {
        "objects": lambda c: c.objects(MAP_ID),
        "layers": lambda c: c.layers(MAP_ID, box, agent_xy_W=(0.0, -0.5)),
        "los": lambda c: c.los(MAP_ID, points[:32], points[32:]),
    }
    turn = 0
    while not stop.wait(every_s):
        transport = list(clients)[turn % len(clients)]
        turn += 1
        for name, call in calls.items():
            who = f"query {name} {transport}"
            start = time.monotonic()
            try:
                call(clients[transport])
            except TcsmError as error:
                ledger.count(who, outcome_of(error), error.detail)
                continue
            ledger.count(who, "ok")
            ledger.timed(who, time.monotonic() - start)


def read_log(db: Path) -> tuple[str, list[tuple[str, int, int]]]:
    """The database's integrity and its log of the map (agent, agent_seq, seq) in seq order, read
    with SQLite itself (the server is dead or stopped)."""
    with sqlite3.connect(db) as connection:
        integrity = connection.execute("PRAGMA integrity_check").fetchone()[0]
        rows = connection.execute(
            "SELECT agent_id, agent_seq, seq FROM observations WHERE map_id = ? ORDER BY seq",
            (MAP_ID,),
        ).fetchall()
    connection.close()
    return integrity, rows


def check_log(db: Path, acked: dict[tuple[str, int], int], *, exact: bool) -> tuple[list[str], int]:
    """The log's promises: intact, seqs 1..N without gap, each (agent, agent_seq) once, every
    acknowledged observation under its seq (and, `exact`, nothing else). The problems, and how
    many acknowledged observations are missing."""
    integrity, rows = read_log(db)
    problems = [] if integrity == "ok" else [f"integrity_check says {integrity}"]
    if [seq for _, _, seq in rows] != list(range(1, len(rows) + 1)):
        problems.append(f"the log's seqs are not 1..{len(rows)} without a gap")
    logged = {(agent, agent_seq): seq for agent, agent_seq, seq in rows}
    if len(logged) != len(rows):
        problems.append("an (agent, agent_seq) is logged twice")
    lost = [key for key, seq in acked.items() if logged.get(key) != seq]
    if lost:
        problems.append(
            f"{len(lost)} acknowledged observations missing from the log or under another seq: "
            f"{lost[:5]}"
        )
    if exact and len(logged) != len(acked):
        problems.append(
            f"the log holds {len(logged)} observations but {len(acked)} were acknowledged"
        )
    return problems, len(lost)


def check_served(client: MapClient, acked: dict[tuple[str, int], int]) -> tuple[list[str], int]:
    """Every acknowledged observation is in the served map: each of its voxels there, with its
    seq as the last seq and one hit (a retry applied twice would make two). The problems, and
    how many acknowledged observations are missing."""
    if not acked:
        return [], 0
    answer = call_until_answered(
        lambda: client.voxels(MAP_ID, fields=("index", "hits", "last_seq"))
    )
    served = pack_keys(answer["index"])
    order = np.argsort(served)
    served, hits, last_seq = served[order], answer["hits"][order], answer["last_seq"][order]
    agent = np.array([int(agent_id.split("-")[1]) for agent_id, _ in acked])
    wanted = pack_keys(observation_voxels(agent, np.array([agent_seq for _, agent_seq in acked])))
    seqs = np.repeat(np.array(list(acked.values())), VOXELS_PER_OBSERVATION)
    position = np.minimum(np.searchsorted(served, wanted), len(served) - 1)
    present = served[position] == wanted
    problems = []
    if not present.all():
        problems.append(
            f"{int((~present).sum())} voxels of acknowledged observations are not in the served map"
        )
    wrong_seq = present & (last_seq[position] != seqs)
    if wrong_seq.any():
        problems.append(
            f"{int(wrong_seq.sum())} voxels of acknowledged observations have another last_seq"
        )
    wrong_hits = present & (hits[position] != 1)
    if wrong_hits.any():
        problems.append(
            f"{int(wrong_hits.sum())} voxels of acknowledged observations have hits != 1"
        )
    lost = ~(present & ~wrong_seq).reshape(-1, VOXELS_PER_OBSERVATION).all(axis=1)
    return problems, int(lost.sum())


def call_until_answered(call, timeout_s: float = 60.0):
    """`call()` retried while the server is unreachable or says 503."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return call()
        except TcsmError as error:
            if outcome_of(error) not in ("no reply", "503") or time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def compare_replica(replica: MapReplica, snapshot: dict, seq: int, timeout_s: float) -> str | None:
    """None if the replica reached `seq` and holds exactly the snapshot's voxels, else what
    differs."""
    if not replica.wait_for(seq, timeout_s):
        return f"a replica stayed at seq {replica.seq}, the server is at {seq}"
    mine = replica.voxels()
    order = np.argsort(pack_keys(snapshot["index"]))
    for name in ("index", "label", "confidence"):
        if not np.array_equal(mine[name], np.asarray(snapshot[name])[order]):
            return f"a replica's {name} differs from the server's snapshot at seq {seq}"
    return None


def run_fleet(
    directory: Path,
    *,
    agents: int = 16,
    kills: int = 5,
    kill_every_s: float = 5.0,
    query_every_s: float = 3.0,
    replicas: int = 2,
    settle_s: float | None = None,
    request_timeout_s: float = 30.0,
    seed: int = 0,
    progress: bool = False,
) -> dict:
    """The fleet's run: load, `kills` SIGKILLs about `kill_every_s` apart (each restarted at once
    on the same database and ports), `settle_s` more load (default kill_every_s), then the final
    checks. `request_timeout_s` is every client's (a zenoh query taken by a server killed before
    it replied waits that long). Returns the figures and `violations`."""
    db = directory / "fleet-bench.db"
    for suffix in ("", "-wal", "-shm"):
        Path(f"{db}{suffix}").unlink(missing_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    flags = ("--zenoh-listen", endpoint)
    rng = random.Random(seed)
    ledger = Ledger()
    stop_load, stop_watchers = threading.Event(), threading.Event()
    # a pipe nobody reads could fill and stall it
    server = LocalServer(db, *flags, capture_output=False)
    port = server.port
    threads: list[threading.Thread] = []
    clients: list[MapClient] = []
    followers: list[MapReplica] = []
    restarts: list[dict] = []
    dashboard = {"connects": 0, "events": 0, "seq": 0}
    try:
        admin = MapClient.http(server.url, retries=0)
        clients.append(admin)
        admin.create_map(MAP_ID, voxel_size_m=VOXEL_SIZE_M)
        class_ids = admin.register_labels(MAP_ID, NAMES)
        followers = [MapReplica(MAP_ID, connect=[endpoint]) for _ in range(replicas)]
        for agent in range(agents):
            over = "rest" if agent % 2 == 0 else "zenoh"
            client = (
                MapClient.http(server.url, retries=0, timeout_s=request_timeout_s)
                if over == "rest"
                else MapClient.zenoh(connect=[endpoint], retries=0, timeout_s=request_timeout_s)
            )
            clients.append(client)
            threads.append(
                threading.Thread(
                    target=run_agent,
                    args=(
                        client,
                        f"agent {over}",
                        agent,
                        class_ids[NAMES[agent % len(NAMES)]],
                        ledger,
                        stop_load,
                        None,
                    ),
                    name=f"fleet-agent-{agent}",
                    daemon=True,
                )
            )
        planners = {
            "rest": MapClient.http(server.url, retries=0, timeout_s=request_timeout_s),
            "zenoh": MapClient.zenoh(connect=[endpoint], retries=0, timeout_s=request_timeout_s),
        }
        clients.extend(planners.values())
        watchers = [
            threading.Thread(
                target=watch_dashboard,
                args=(server.url, ledger, stop_watchers, dashboard),
                name="fleet-dashboard",
                daemon=True,
            ),
            threading.Thread(
                target=heavy_queries,
                args=(planners, agents, query_every_s, ledger, stop_watchers),
                name="fleet-queries",
                daemon=True,
            ),
        ]
        started = time.monotonic()
        for thread in threads + watchers:
            thread.start()
        # Kills land under load: both kinds of agent are acknowledged before the first (the
        # server's first observation loads its kernels, which a loaded machine makes slow).
        wait_until(
            lambda: _first_acks_after(ledger, started, min(agents, 2)),
            60.0,
            "the fleet's first acknowledgements",
        )
        with Progress(kills, "kills", "kill", enabled=progress, leave=False) as bar:
            for kill in range(kills):
                time.sleep(kill_every_s * rng.uniform(0.6, 1.4))
                killed_at = time.monotonic()
                server.stop(signal.SIGKILL)
                acked = ledger.acked_now()  # the server is dead: nothing more gets acknowledged
                ledger.checked(f"after kill {kill + 1}", *check_log(db, acked, exact=False))
                restarted_at = time.monotonic()
                server = LocalServer(db, *flags, port=port, capture_output=False)
                answering_s = time.monotonic() - restarted_at
                ledger.checked(f"after restart {kill + 1}", *check_served(admin, acked))
                first = wait_until(
                    lambda t=restarted_at: _first_acks_after(ledger, t, min(agents, 2)),
                    60.0,
                    "an acknowledgement over each transport after the restart",
                )
                restarts.append(
                    {
                        "acknowledged_before": len(acked),
                        "answering_s": answering_s,
                        **{
                            f"down_s {who}": when - killed_at for who, when in sorted(first.items())
                        },
                    }
                )
                bar.update()
        time.sleep(kill_every_s if settle_s is None else settle_s)
        # The watchers first, while events still flow: the dashboard's stream is idle once the
        # load stops, and would only notice the stop at its next heartbeat.
        stop_watchers.set()
        for thread in watchers:
            thread.join(timeout=60)
        stop_load.set()
        for thread in threads:
            thread.join(timeout=OBSERVATION_DEADLINE_S + 10)
        load_s = time.monotonic() - started

        # The load has stopped: the final seq, the replicas, the served map, then the log.
        final = call_until_answered(lambda: admin.stats(MAP_ID))
        snapshot = call_until_answered(lambda: planners["zenoh"].snapshot(MAP_ID))
        if snapshot["seq"] != final.seq:
            ledger.violation(
                f"the snapshot is at seq {snapshot['seq']}, the map at {final.seq}, with no load"
            )
        converged = 0
        for replica in followers:
            problem = compare_replica(replica, snapshot, final.seq, timeout_s=60.0)
            if problem:
                ledger.violation(problem)
            else:
                converged += 1
        resyncs = sum(r.resyncs for r in followers)
        acked = ledger.acked_now()
        ledger.checked("at the end", *check_served(admin, acked))
        if final.seq != len(acked):
            ledger.violation(
                f"the map is at seq {final.seq} but {len(acked)} observations were acknowledged"
            )
    finally:
        stop_load.set()
        stop_watchers.set()
        for replica in followers:
            replica.close()
        for client in clients:
            client.close()
        server.stop(timeout_s=60)
    ledger.checked("after the clean stop", *check_log(db, acked, exact=True))
    return _figures(
        ledger, agents, kills, load_s, final, restarts, dashboard, converged, replicas, resyncs, db
    )


def _first_acks_after(ledger: Ledger, moment: float, transports: int) -> dict[str, float] | None:
    """When each kind of agent got its first acknowledgement after `moment`, once all have."""
    first: dict[str, float] = {}
    with ledger.lock:
        for _, when, who in ledger.acks.values():
            if when > moment:
                first[who] = min(when, first.get(who, when))
    return first if len(first) == transports else None


def _figures(
    ledger: Ledger,
    agents: int,
    kills: int,
    load_s: float,
    final,
    restarts: list[dict],
    dashboard: dict,
    converged: int,
    replicas: int,
    resyncs: int,
    db: Path,
) -> dict:
    with ledger.lock:
        outcomes = {who: dict(counter) for who, counter in sorted(ledger.outcomes.items())}
        latency = {who: percentiles_ms(times) for who, times in sorted(ledger.latency_s.items())}
        acknowledged = len(ledger.acks)
        return {
            "agents": agents,
            "kills": kills,
            "load_s": load_s,
            "acknowledged": acknowledged,
            "acknowledged_per_s": acknowledged / load_s,
            "duplicates": ledger.duplicates,
            "acknowledged_lost": ledger.acknowledged_lost,
            "final_seq": final.seq,
            "voxels": final.voxels,
            "restarts": restarts,
            "restart_answering_s": percentiles_ms([r["answering_s"] for r in restarts]),
            **{
                f"restart_{key.replace(' ', '_')}": percentiles_ms([r[key] for r in restarts])
                for key in (restarts[0] if restarts else {})
                if key.startswith("down_s")
            },
            "outcomes": outcomes,
            "unexpected": list(ledger.unexpected),
            "server_503": sum(c.get("503", 0) for c in outcomes.values()),
            "latency": latency,
            "until_ack": percentiles_ms(ledger.until_ack_s),
            "dashboard": dashboard,
            "replicas": replicas,
            "replicas_converged": converged,
            "replica_resyncs": resyncs,
            "violations": list(ledger.violations),
            "path": str(db),
        }


def format_fleet(row: dict) -> str:
    lines = [
        f"{row['agents']} agents (half REST, half zenoh), {row['kills']} SIGKILLs and restarts in "
        f"{row['load_s']:.1f} s of load",
        f"acknowledged {row['acknowledged']} observations ({row['acknowledged_per_s']:.0f}/s over "
        f"the whole run, downtime included), {row['duplicates']} retries recognised as duplicates, "
        f"acknowledged-then-lost: {row['acknowledged_lost']}",
        f"map at the end: seq {row['final_seq']}, {row['voxels']} voxels; replicas converged "
        f"{row['replicas_converged']}/{row['replicas']} ({row['replica_resyncs']} resyncs); "
        f"dashboard: {row['dashboard']['connects']} streams, "
        f"{row['dashboard']['events']} change events",
        "restart (tcsm serve started -> answering /healthz): "
        f"{_ms(row['restart_answering_s'], 'p50_ms')} ms "
        f"p50, {_ms(row['restart_answering_s'], 'max_ms')} ms max",
        *(
            "SIGKILL -> the next acknowledgement, "
            f"{key.removeprefix('restart_down_s_').replace('_', ' ')}: "
            f"{_ms(stats, 'p50_ms')} ms p50, {_ms(stats, 'max_ms')} ms max"
            for key, stats in row.items()
            if key.startswith("restart_down_s_")
        ),
        "",
        "| calls | ok | no reply | 503 | stream broken | other |",
        "|---|---|---|---|---|---|",
    ]
    for who, counts in row["outcomes"].items():
        other = sum(v for k, v in counts.items() if k not in EXPECTED_OUTCOMES)
        lines.append(
            f"| {who} | {counts.get('ok', 0)} | {counts.get('no reply', 0)} | "
            f"{counts.get('503', 0)} | {counts.get('disconnected', 0)} | {other} |"
        )
    lines += [
        "",
        "| latency of a successful call | n | p50 ms | p90 ms | p99 ms | max ms |",
        "|---|---|---|---|---|---|",
    ]
    for who, stats in [
        *row["latency"].items(),
        ("observation, first try -> ack (retries included)", row["until_ack"]),
    ]:
        if stats["n"]:
            lines.append(
                f"| {who} | {stats['n']} | {stats['p50_ms']:.1f} | {stats['p90_ms']:.1f} | "
                f"{stats['p99_ms']:.1f} | {stats['max_ms']:.1f} |"
            )
    lines.append("")
    lines.append(
        "violations: none"
        if not row["violations"]
        else "violations:\n  " + "\n  ".join(row["violations"])
    )
    return "\n".join(lines)


def _ms(stats: dict, key: str) -> str:
    return f"{stats[key]:.0f}" if stats.get("n") else "-"
