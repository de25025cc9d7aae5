"""A real `tcsm serve` in a child process on a free loopback port, for the server tests."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

STARTUP_TIMEOUT_S = 60.0
POLL_S = 0.02


def wait_until(condition, timeout_s: float, what: str):
    """Poll `condition` until it returns something truthy (returned) or `timeout_s` passes
    (AssertionError naming `what`). For state another process changes, where there is nothing to
    block on; the poll is short, so a test waits only as long as the condition takes."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"{what}: not within {timeout_s} s")
        time.sleep(POLL_S)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """`tcsm serve` with the given flags; `url` once it answers /healthz."""

    def __init__(self, db: Path, *flags: str, env: dict | None = None, cwd: Path | None = None) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.db = db
        if "--zenoh" not in flags and not any(f.startswith("--zenoh-") for f in flags):
            flags = ("--no-zenoh", *flags)  # REST only unless the test asks for the bus
        command = [sys.executable, "-m", "tcsm.schemas.cli", "serve", "--port", str(self.port), "--db", str(db),
                   "--log-level", "warning", *flags]
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                        env={**os.environ, **(env or {})}, cwd=cwd)
        try:
            wait_until(self._answers, STARTUP_TIMEOUT_S, "tcsm serve answering /healthz")
        except AssertionError:
            self.stop()
            raise

    def _answers(self) -> bool:
        if self.process.poll() is not None:
            raise AssertionError(f"tcsm serve exited with {self.process.returncode}: {self.process.stderr.read()}")
        try:
            return httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200
        except httpx.TransportError:
            return False

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
        """Signal the server and wait; the exit status (-15 for SIGTERM: uvicorn re-raises the
        SIGTERM it shut down on, after the lifespan has checkpointed every map; 0 for SIGINT)."""
        if self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode


CLEAN_EXIT = {signal.SIGTERM: -signal.SIGTERM, signal.SIGINT: 0}
