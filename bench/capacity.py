"""`tcsm bench --fleet-capacity`: how many agents one server holds, per transport and per kind of
observation, and where the time goes.

For each transport (REST, zenoh), each kind of observation (`frame`: a whole 640 x 480 frame as a
robot sends it, depth uint16 millimetres, labels uint16, confidences uint8, 1.47 MiB; `voxels`:
the same frame reduced to its voxel observation on the robot) and each fleet size N, N agents
post to a real `tcsm serve` (synchronous=FULL, a fresh map) at a set total rate, spread evenly:
agent a's k-th post is due at t0 + (a + k N) / rate. A post that cannot go when due (the agent's
previous one is still unanswered) goes as soon as it can, and its latency counts from when it was
due, so a server that falls behind is seen (no coordinated omission). A rate holds when every post
is acknowledged (nothing refused, nothing lost) and the 99th percentile of the latencies is under
`P99_LIMIT_S`. The search doubles the rate from `start_rate_hz` until one does not hold (or
`max_rate_hz`), then bisects `refine` times; the capacity is the highest rate that held. Each
trial checkpoints the map halfway through, as a fleet's server does every 500 observations or
30 s: a checkpoint rewrites every block changed since the last. The agents stand for robots on
machines of their own, so this process's garbage collector is held off during a trial: one full
collection (110 ms) would stall them all at once and count as the server's latency.

Per trial, besides the rate and the latencies: the cores the server used (its CPU seconds over the
trial's wall seconds) and the cores the agents used (this process), and, from two scrapes of
/metrics' stage counters, the mean milliseconds per observation of each stage of the server's
path: `reduce` (decoding, validating and reducing the payload), the writer's `log`, `commit`
(the fsync) and `apply`, and the `queue` (waiting for the writer, less its stages; group commit
makes a batch's observations wait for each other). The rest of an acknowledgement's latency is
the transport (HTTP or zenoh, the body's bytes, the hand-offs between threads).

The disk is measured too, since an acknowledgement waits for its commit's fsync: before the
trials, `disk_fsync_tail` times fdatasync after appends the size of a voxel observation's log
bytes in the store's folder, and each trial counts the ingest commits slower than the p99 limit
(`tcsm_writer_commit_seconds`). A commit past the limit fails its trial whatever the server
does; the table shows, for the lowest rate that failed, its p99 and that count, so a failure
the disk made is told from one the server made.
"""

from __future__ import annotations

import gc
import itertools
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tcsm.client.progress import Progress
from tcsm.schemas.codec import packb, unpackb

P99_LIMIT_S = 0.1
# A trial stops scheduling once a post is this late: the rate is well past what holds.
GIVE_UP_LATENCY_S = 2.0
DRAIN_S = 15.0  # how long a trial waits for the posts in flight once its schedule ends
TRANSPORTS = ("rest", "zenoh")
KINDS = ("frame", "voxels")
DISTINCT_FRAMES = 12  # the agents cycle through these (rendered once)
ZENOH_SESSIONS = 4  # the agents over zenoh share this many sessions (a process holds few)
STAGES = ("reduce", "queue", "log", "commit", "apply")
DISK_PROBE_APPENDS = 400  # 10 s at 40 a second
CPU_PROBE_ITERATIONS = 50_000_000  # about 0.1 s a loop
# a configuration whose two-loop probe read above this ran on a machine short of its second core
SLOW_CPU_PAIR_RATIO = 1.3
SERVER_START_ATTEMPTS = 3


@dataclass
class Trial:
    """One rate, held or not."""

    rate_hz: float
    seconds: float
    sent: int = 0
    acknowledged: int = 0
    refused: int = 0
    latencies_s: list[float] = field(default_factory=list)
    server_cores: float = 0.0
    agent_cores: float = 0.0
    stages_ms: dict[str, float] = field(default_factory=dict)
    observations_per_commit: float = 0.0  # the writer's group commit: a batch's observations
    # ingest commits (their fsync) slower than P99_LIMIT_S: each holds its acknowledgements past
    # the limit by itself, whatever the server does (the disk's, not the server's, stall)
    slow_commits: int = 0
    gave_up: bool = False

    @property
    def p50_ms(self) -> float:
        return float(np.percentile(self.latencies_s, 50) * 1e3) if self.latencies_s else 0.0

    @property
    def p99_ms(self) -> float:
        return float(np.percentile(self.latencies_s, 99) * 1e3) if self.latencies_s else 0.0

    @property
    def holds(self) -> bool:
        return (
            not self.gave_up
            and self.sent > 0
            and self.acknowledged == self.sent
            and self.refused == 0
            and self.p99_ms < P99_LIMIT_S * 1e3
        )

    def row(self) -> dict:
        return {
            "rate_hz": self.rate_hz,
            "acknowledged_per_s": self.acknowledged / self.seconds if self.seconds else 0.0,
            "sent": self.sent,
            "acknowledged": self.acknowledged,
            "refused": self.refused,
            "lost": self.sent - self.acknowledged - self.refused,
            "p50_ms": self.p50_ms,
            "p99_ms": self.p99_ms,
            "server_cores": self.server_cores,
            "agent_cores": self.agent_cores,
            "stages_ms": self.stages_ms,
            "observations_per_commit": self.observations_per_commit,
            "slow_commits": self.slow_commits,
            "gave_up": self.gave_up,
            "holds": self.holds,
        }


def _stage_counters(text: str) -> dict[str, float]:
    """The stage counters of a /metrics text."""
    found = {}
    for name, stage, value in re.findall(
        r'^(tcsm_ingest_stage_seconds_total|tcsm_writer_seconds_total)\{stage="(\w+)"\} (\S+)$',
        text,
        re.M,
    ):
        found[f"{'writer_' if name.startswith('tcsm_writer') else ''}{stage}"] = float(value)
    for name in (
        "tcsm_ingests_total",
        "tcsm_writer_observations_total",
        "tcsm_writer_commits_total",
    ):
        match = re.search(rf"^{name} (\S+)$", text, re.M)
        found[name] = float(match.group(1)) if match else 0.0
    limit = re.search(
        rf'^tcsm_writer_commit_seconds_bucket\{{le="{P99_LIMIT_S!r}"\}} (\S+)$', text, re.M
    )
    count = re.search(r"^tcsm_writer_commit_seconds_count (\S+)$", text, re.M)
    found["commits_within_limit"] = float(limit.group(1)) if limit else 0.0
    found["commits_timed"] = float(count.group(1)) if count else 0.0
    return found


def _stages_ms(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    """Mean ms per observation of each stage, between two scrapes."""
    ingests = after["tcsm_ingests_total"] - before["tcsm_ingests_total"]
    logged = after["tcsm_writer_observations_total"] - before["tcsm_writer_observations_total"]
    if ingests <= 0 or logged <= 0:
        return {}

    def spent(key: str) -> float:
        return after.get(key, 0.0) - before.get(key, 0.0)

    writer = {
        stage: spent(f"writer_{stage}") / logged * 1e3 for stage in ("log", "commit", "apply")
    }
    wait = spent("wait") / ingests * 1e3
    # A batch's observations each wait for the whole batch: the writer's stages per batch are
    # shared, so the queue is what the wait holds beyond them.
    return {
        "reduce": spent("reduce") / ingests * 1e3,
        "queue": max(0.0, wait - sum(writer.values())),
        **writer,
        "wait": wait,
    }


class _Poster:
    """Posts one body and says whether it was acknowledged: over REST (a client per agent) or
    zenoh (a few shared sessions)."""

    def __init__(self, transport: str, server, map_id: str, agents: int, endpoint: str) -> None:
        self.transport = transport
        self.map_id = map_id
        if transport == "rest":
            import httpx

            self.clients = [
                httpx.Client(
                    base_url=server.url,
                    timeout=60.0,
                    headers={
                        "content-type": "application/msgpack",
                        "accept": "application/msgpack",
                    },
                )
                for _ in range(agents)
            ]
        else:
            import zenoh

            from tcsm.schemas import keys
            from tcsm.schemas.zenoh_config import zenoh_config

            self.key = keys.ingest(map_id)
            self.sessions = [
                zenoh.open(zenoh_config("client", connect=[endpoint]))
                for _ in range(min(agents, ZENOH_SESSIONS))
            ]

    def post(self, agent: int, body: bytes) -> bool:
        if self.transport == "rest":
            response = self.clients[agent].post(
                f"/v1/maps/{self.map_id}/observations", content=body
            )
            return response.status_code == 200
        import zenoh

        session = self.sessions[agent % len(self.sessions)]
        replies = list(
            session.get(zenoh.Selector(self.key, {"accept": "msgpack"}), payload=body, timeout=60)
        )
        return (
            bool(replies)
            and replies[0].ok is not None
            and "seq" in unpackb(replies[0].ok.payload.to_bytes())
        )

    def close(self) -> None:
        for client in getattr(self, "clients", ()):
            client.close()
        for session in getattr(self, "sessions", ()):
            session.close()


def _trial(
    poster: _Poster,
    bodies,
    seqs,
    agents: int,
    rate_hz: float,
    seconds: float,
    metrics,
    checkpoint,
    server,
):
    """Post at `rate_hz` in total for `seconds`, each post its own agent_seq from `seqs` (shared
    by a configuration's trials, so none is taken for a retry); the Trial."""
    import psutil

    posts = max(agents, round(rate_hz * seconds))
    per_agent = -(-posts // agents)
    next_seq = threading.Lock()
    trial = Trial(rate_hz, seconds)
    lock = threading.Lock()
    stop = threading.Event()
    server_process, own_process = psutil.Process(server.process.pid), psutil.Process()
    before = _stage_counters(metrics())
    server_cpu = sum(server_process.cpu_times()[:2])
    own_cpu = sum(own_process.cpu_times()[:2])
    t0 = time.perf_counter() + 0.2

    def agent_loop(agent: int) -> None:
        for k in range(per_agent):
            due = t0 + (agent + k * agents) / rate_hz
            if due > t0 + seconds or stop.is_set():
                return
            pause = due - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            with next_seq:
                agent_seq = next(seqs)
            body = bodies(agent, agent_seq)
            with lock:
                trial.sent += 1
            try:
                ok = poster.post(agent, body)
            except Exception:  # noqa: BLE001 - a post that fails is counted, not raised
                ok = False
            latency = time.perf_counter() - due
            with lock:
                if ok:
                    trial.acknowledged += 1
                    trial.latencies_s.append(latency)
                else:
                    trial.refused += 1
            if latency > GIVE_UP_LATENCY_S:
                trial.gave_up = True
                stop.set()

    def checkpoint_midway() -> None:
        # A fleet's server checkpoints every checkpoint_every_observations (500) observations or
        # 30 s, and a checkpoint rewrites every block changed since the last: each trial holds
        # one, so a rate holds only with the checkpoints a fleet at that rate would meet.
        time.sleep(max(0.0, t0 + seconds / 2 - time.perf_counter()))
        if not stop.is_set():
            checkpoint()

    threads = [threading.Thread(target=agent_loop, args=(a,), daemon=True) for a in range(agents)]
    threads.append(threading.Thread(target=checkpoint_midway, daemon=True))
    # The agents stand for robots, each on its own machine: a full collection of this process
    # (110 ms, measured) would stall all of them at once and count as the server's latency.
    gc.disable()
    try:
        for thread in threads:
            thread.start()
        deadline = t0 + seconds + DRAIN_S
        for thread in threads:
            thread.join(timeout=max(0.0, deadline - time.perf_counter()))
    finally:
        gc.enable()
    wall = time.perf_counter() - t0
    trial.seconds = min(seconds, wall)
    trial.server_cores = (sum(server_process.cpu_times()[:2]) - server_cpu) / wall
    trial.agent_cores = (sum(own_process.cpu_times()[:2]) - own_cpu) / wall
    after = _stage_counters(metrics())
    trial.stages_ms = _stages_ms(before, after)
    commits = after["tcsm_writer_commits_total"] - before["tcsm_writer_commits_total"]
    logged = after["tcsm_writer_observations_total"] - before["tcsm_writer_observations_total"]
    trial.observations_per_commit = logged / commits if commits > 0 else 0.0
    trial.slow_commits = round(
        (after["commits_timed"] - before["commits_timed"])
        - (after["commits_within_limit"] - before["commits_within_limit"])
    )
    return trial


def disk_fsync_tail(
    directory: Path, *, appends: int = DISK_PROBE_APPENDS, rate_hz: float = 40.0
) -> dict:
    """The disk under the store, as the writer meets it: `appends` appends of a voxel
    observation's log bytes (128 KiB) to a file in `directory`, each followed by fdatasync (what a
    commit in synchronous=FULL waits for), `rate_hz` a second; the fdatasync latencies' p50, p99
    and max in ms and how many exceeded the p99 limit. A disk whose fsync stalls past the limit
    now and then fails every rate: the stalled commits' acknowledgements are late whatever the
    server does."""
    import os

    path = Path(directory) / "disk-probe.bin"
    block = os.urandom(128 * 1024)
    latencies = []
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        for k in range(appends):
            os.write(fd, block)
            start = time.perf_counter()
            os.fdatasync(fd)
            latencies.append(time.perf_counter() - start)
            if k % 64 == 63:  # a WAL's size, not a growing file
                os.ftruncate(fd, 0)
                os.lseek(fd, 0, os.SEEK_SET)
            time.sleep(max(0.0, 1.0 / rate_hz - latencies[-1]))
    finally:
        os.close(fd)
        path.unlink(missing_ok=True)
    ms = np.asarray(latencies) * 1e3
    return {
        "appends": appends,
        "append_bytes": len(block),
        "fdatasync_p50_ms": float(np.percentile(ms, 50)),
        "fdatasync_p99_ms": float(np.percentile(ms, 99)),
        "fdatasync_max_ms": float(ms.max()),
        "over_limit": int((ms > P99_LIMIT_S * 1e3).sum()),
    }


def _search(run, start_rate_hz: float, max_rate_hz: float, refine: int) -> list[Trial]:
    """Trials by doubling from start_rate_hz until one fails, then `refine` bisections."""
    trials: list[Trial] = []
    rate, held, failed = start_rate_hz, None, None
    while rate <= max_rate_hz:
        trial = run(rate)
        trials.append(trial)
        if not trial.holds:
            failed = rate
            break
        held, rate = rate, rate * 2
    if held is None or failed is None:
        return trials
    for _ in range(refine):
        rate = (held + failed) / 2
        trial = run(rate)
        trials.append(trial)
        held, failed = (rate, failed) if trial.holds else (held, rate)
    return trials


def cpu_pair_ratio(loop_iterations: int = CPU_PROBE_ITERATIONS) -> float:
    """The time of two CPU-bound loops at once, one per thread, over one loop alone: about 1 when
    the machine gives both of its cores, up to 2 when the second runs slowly or not at all (a
    VM's vCPU without a core of its own). Taken before each configuration: a capacity measured at
    a ratio far above 1 is the machine's, not the server's."""
    from tcsm.bench.cpu_probe import spin

    spin(16)  # compiled (cached) before it is timed
    start = time.perf_counter()
    spin(loop_iterations)
    alone = time.perf_counter() - start
    threads = [threading.Thread(target=spin, args=(loop_iterations,)) for _ in range(2)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return (time.perf_counter() - start) / alone


def _configuration(
    transport: str, kind: str, n: int, trees: dict, directory: Path, search: dict
) -> dict:
    """One (transport, kind, N) on a server of its own (a fresh process and database, so no
    configuration inherits the maps, heap or WAL of the one before): its trials and capacity."""
    import httpx

    from tcsm.agent.sim.scene import CATEGORIES
    from tcsm.bench.http import start_server
    from tcsm.client.local import free_port

    map_id = f"capacity-{transport}-{kind}-{n}"
    for attempt in range(SERVER_START_ATTEMPTS):
        # A free port can be taken before the server binds it (the agents' zenoh sessions open
        # ephemeral ports meanwhile): the server exits, and a second start takes other ports.
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        try:
            server = start_server(directory / f"{map_id}.db", "--zenoh-listen", endpoint)
            break
        except RuntimeError:
            if attempt == SERVER_START_ATTEMPTS - 1:
                raise
    try:
        with httpx.Client(base_url=server.url, timeout=60.0) as rest:
            rest.post("/v1/maps", json={"id": map_id, "voxel_size_m": 0.05}).raise_for_status()
            rest.post(f"/v1/maps/{map_id}/labels", json={"names": list(CATEGORIES)})
            poster = _Poster(transport, server, map_id, n, endpoint)

            def bodies(agent: int, agent_seq: int) -> bytes:
                tree = trees[kind][agent_seq % DISTINCT_FRAMES]
                return packb(tree | {"agent_id": f"agent-{agent}", "agent_seq": agent_seq})

            try:
                # The map first holds the frames' voxels, as a house a fleet has mapped: the trials
                # measure the steady state, not a fresh map's first frames.
                for k in range(DISTINCT_FRAMES):
                    if not poster.post(0, bodies(0, k)):
                        raise RuntimeError(f"the warm-up observation {k} of {map_id} was refused")
                seqs = itertools.count(DISTINCT_FRAMES)
                cpu_ratio = cpu_pair_ratio()
                trials = _search(
                    lambda rate: _trial(
                        poster,
                        bodies,
                        seqs,
                        n,
                        rate,
                        search["trial_s"],
                        lambda: rest.get("/metrics").text,
                        lambda: rest.post(f"/v1/maps/{map_id}/checkpoint").raise_for_status(),
                        server,
                    ),
                    search["start_rate_hz"],
                    search["max_rate_hz"],
                    search["refine"],
                )
            finally:
                poster.close()
    finally:
        server.stop()
    held = [t for t in trials if t.holds]
    best = max(held, key=lambda t: t.rate_hz) if held else None
    return {
        "transport": transport,
        "kind": kind,
        "agents": n,
        "capacity_hz": best.rate_hz if best else 0.0,
        "at_capacity": best.row() if best else None,
        "cpu_pair_ratio": cpu_ratio,
        "trials": [t.row() for t in trials],
    }


def run_capacity(
    house,
    directory: Path,
    *,
    agents: tuple[int, ...] = (1, 4, 16, 64),
    transports: tuple[str, ...] = TRANSPORTS,
    kinds: tuple[str, ...] = KINDS,
    trial_s: float = 5.0,
    start_rate_hz: float = 4.0,
    max_rate_hz: float = 1024.0,
    refine: int = 2,
    disk_probe_appends: int = DISK_PROBE_APPENDS,
    progress: bool = False,
) -> dict:
    """The capacity of every (transport, kind, N): its trials and the highest rate that held."""
    from tcsm.bench.frames import frame_stream
    from tcsm.bench.http import _compact
    from tcsm.server.map_types import MapSettings
    from tcsm.server.reduction import reduce_frame

    disk = disk_fsync_tail(directory, appends=disk_probe_appends)
    stream = frame_stream(house)
    frames = [next(stream) for _ in range(DISTINCT_FRAMES)]
    settings = MapSettings(voxel_size_m=0.05)
    # The bodies as the robots would send them: encoded per post (each its own agent_seq), from
    # wire trees built once.
    compact = [unpackb(_compact(frame, "bench", 0)) for frame in frames]
    reduced = [reduce_frame(frame, settings).to_wire() for frame in frames]
    trees = {"frame": compact, "voxels": reduced}
    search = {
        "trial_s": trial_s,
        "start_rate_hz": start_rate_hz,
        "max_rate_hz": max_rate_hz,
        "refine": refine,
    }
    configurations = list(itertools.product(transports, kinds, agents))
    results = []
    with Progress(
        total=len(configurations), desc="fleet capacity", enabled=progress, leave=False
    ) as bar:
        for transport, kind, n in configurations:
            results.append(_configuration(transport, kind, n, trees, directory, search))
            bar.update()
    return {
        "p99_limit_ms": P99_LIMIT_S * 1e3,
        "trial_s": trial_s,
        "disk": disk,
        "configurations": results,
    }


def format_capacity(result: dict) -> str:
    """The markdown table of `run_capacity`'s result, with the disk it ran on before it and the
    configurations measured while a core ran slow after it."""
    lines = [
        f"Fleet capacity: the highest total rate acknowledged with p99 under "
        f"{result['p99_limit_ms']:.0f} ms and nothing lost ({result['trial_s']:.0f} s trials).",
        "",
    ]
    disk = result.get("disk")
    if disk:
        lines += [
            f"The store's disk: fdatasync after a {disk['append_bytes'] // 1024} KiB append, "
            f"p50 {disk['fdatasync_p50_ms']:.1f} ms, p99 {disk['fdatasync_p99_ms']:.1f}, max "
            f"{disk['fdatasync_max_ms']:.0f}; {disk['over_limit']} of {disk['appends']} over "
            f"{result['p99_limit_ms']:.0f} ms (each such commit fails a trial by itself).",
            "",
        ]
    lines += [
        "| transport | observation | agents | capacity obs/s | p50 / p99 ms | server cores "
        "| agent cores | reduce | queue | log | commit | apply ms | obs / commit "
        "| lowest rate failed: p99 ms, commits > limit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    slowed = []
    for c in result["configurations"]:
        failed = [t for t in c["trials"] if not t["holds"]]
        lowest = min(failed, key=lambda t: t["rate_hz"]) if failed else None
        why = (
            f"{lowest['rate_hz']:.0f} obs/s: {lowest['p99_ms']:.0f} ms, "
            f"{lowest.get('slow_commits', 0)}"
            if lowest
            else ""
        )
        name = f"| {c['transport']} | {c['kind']} | {c['agents']}"
        if c.get("cpu_pair_ratio", 1.0) > SLOW_CPU_PAIR_RATIO:
            slowed.append(c)
            name += "*"
        best = c["at_capacity"]
        if best is None:
            lines.append(f"{name} | none held | | | | | | | | | | {why} |")
            continue
        stages = best["stages_ms"]
        lines.append(
            f"{name} | {c['capacity_hz']:.0f} "
            f"| {best['p50_ms']:.1f} / {best['p99_ms']:.1f} | {best['server_cores']:.2f} "
            f"| {best['agent_cores']:.2f} | "
            + " | ".join(f"{stages.get(s, 0.0):.2f}" for s in STAGES)
            + f" | {best.get('observations_per_commit', 0.0):.2f} | {why} |"
        )
    if slowed:
        lines += [
            "",
            f"* measured while the machine's second core ran slow (two loops at once took over "
            f"{SLOW_CPU_PAIR_RATIO}x one): "
            + ", ".join(
                f"{c['transport']} {c['kind']} {c['agents']} at {c['cpu_pair_ratio']:.2f}x"
                for c in slowed
            )
            + ".",
        ]
    return "\n".join(lines)
