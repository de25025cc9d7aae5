"""The long crash soak of the store: kill -9 a child ingesting a stream, many times, and check.

    python scripts/soak_store.py --kills 200 --db /tmp/soak.db

Each round starts tests/store_child.py, lets it acknowledge a random number of observations,
SIGKILLs it after a random delay (inside a commit or a checkpoint, by chance) and records what
it acknowledged; every 25 kills, and at the end, it checks that the database is intact and holds
exactly a prefix of the stream with every acknowledged observation. Prints a JSON report.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import store_child  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=200, help="SIGKILLs to deliver (default 200)")
    parser.add_argument(
        "--db", default="soak.db", help="the database to soak (default soak.db; removed first)"
    )
    parser.add_argument(
        "--stream", type=int, default=100_000, help="observations in the stream (default 100000)"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    db = Path(args.db)
    for suffix in ("", "-wal", "-shm"):
        Path(f"{db}{suffix}").unlink(missing_ok=True)
    rng = random.Random(args.seed)
    acked: dict[int, int] = {}
    start = time.monotonic()
    checked = 0
    for kill in range(1, args.kills + 1):
        acks, killed = store_child.run_child(db, args.stream, rng.randint(1, 40), rng)
        if not killed:
            raise SystemExit(
                f"the stream of {args.stream} ended before kill {kill}: give a longer --stream"
            )
        for i, seq in acks:
            if acked.setdefault(i, seq) != seq:
                raise SystemExit(f"observation {i} changed seq across a restart")
        if kill % 25 == 0 or kill == args.kills:
            checked = store_child.check_store_after_crashes(db, acked)
            print(
                f"{kill} kills: {len(acked)} acknowledged, log prefix {checked}, intact",
                file=sys.stderr,
            )
    print(
        json.dumps(
            {
                "kills": args.kills,
                "acknowledged": len(acked),
                "logged": checked,
                "integrity": "ok",
                "acknowledged_lost": 0,
                "seconds": round(time.monotonic() - start, 1),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
