"""Send one hostile body (a msgpack array of empty lists) to a fresh `tcsm serve` and measure what
it costs the server: the answer and its time, the slowest /healthz meanwhile, and the server's peak
resident memory (VmHWM) against its baseline. The measurement behind docs/PERFORMANCE.md "Hostile
bodies".

    python scripts/hostile_body.py --mib 16 --via rest --db /tmp/hostile.db python
    scripts/hostile_body.py --mib 40 --via zenoh --db /tmp/hostile.db"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import httpx
import zenoh

from tcsm.client.local import LocalServer, free_port, process_memory_mb
from tcsm.schemas import keys
from tcsm.schemas.zenoh_config import zenoh_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mib", type=int, default=16, help="body size in MiB")
    parser.add_argument("--via", choices=["rest", "zenoh"], default="rest")
    parser.add_argument(
        "--db", type=Path, required=True, help="a database file for the server (deleted first)"
    )
    args = parser.parse_args()
    args.db.unlink(missing_ok=True)
    n = args.mib * 2**20 - 5
    body = b"\xdd" + n.to_bytes(4, "big") + b"\x90" * n
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        LocalServer(args.db, "--zenoh-listen", endpoint) as server,
        httpx.Client(base_url=server.url, timeout=600) as http,
    ):
        pid = server.process.pid
        http.post("/v1/maps", json={"id": "m", "voxel_size_m": 0.1}).raise_for_status()
        session = zenoh.open(zenoh_config("client", connect=[endpoint]))
        baseline = process_memory_mb(pid)
        result: dict = {}

        def attack() -> None:
            started = time.perf_counter()
            if args.via == "rest":
                response = http.post(
                    "/v1/maps/m/observations",
                    content=body,
                    headers={"content-type": "application/msgpack"},
                )
                result["answer"] = (response.status_code, response.json()["detail"])
            else:
                reply = list(session.get(keys.ingest("m"), payload=body, timeout=600))[0]
                result["answer"] = json.loads(reply.err.payload.to_bytes()) if reply.err else "ok"
            result["seconds"] = round(time.perf_counter() - started, 2)

        attacker = threading.Thread(target=attack)
        attacker.start()
        slowest_healthz_s = 0.0
        while attacker.is_alive():
            started = time.perf_counter()
            httpx.get(f"{server.url}/healthz", timeout=600)
            slowest_healthz_s = max(slowest_healthz_s, time.perf_counter() - started)
            time.sleep(0.05)
        attacker.join()
        session.close()
        print(
            json.dumps(
                {
                    "mib": args.mib,
                    "via": args.via,
                    **result,
                    "slowest_healthz_s": round(slowest_healthz_s, 2),
                    "baseline_mb": baseline,
                    "after_mb": process_memory_mb(pid),
                }
            )
        )


if __name__ == "__main__":
    main()
