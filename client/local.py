"""`tcsm serve` in a child process on a free loopback port, until it is stopped: what `tcsm demo`,
`tcsm eval` and the tests run their clients against.

The server is started as a command (`python -m tcsm.schemas.cli serve`), so the client package
never imports the server's.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

# a first start after an install compiles the kernels first (tcsm.server.warmup)
STARTUP_TIMEOUT_S = 120.0
POLL_S = 0.02


def wait_until(condition, timeout_s: float, what: str):
    """Poll `condition` until it returns something truthy (returned) or `timeout_s` passes
    (TimeoutError naming `what`). For state another process changes, where there is nothing to
    block on; the poll is short, so a caller waits only as long as the condition takes."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise TimeoutError(f"{what}: not within {timeout_s} s")
        time.sleep(POLL_S)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_memory_mb(pid: int) -> dict[str, int]:
    """VmRSS (now) and VmHWM (the peak so far) of a process, in MB (Linux's /proc)."""
    out = {}
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            name, _, value = line.partition(":")
            if name in ("VmRSS", "VmHWM"):
                out[name] = int(value.split()[0]) // 1024
    return out


class LocalServer:
    """`tcsm serve --db DB FLAGS...` on 127.0.0.1:`port` (a free one unless given), REST only unless
    a flag asks for the bus; `url` once it answers /healthz. Its output is kept in a temporary
    file (`output()`, and the message if it dies; a file, not a pipe, so a server that logs a lot
    never blocks on a pipe nobody reads) unless `capture_output` is false (then it goes to this
    process's). A context manager: the block's end stops it."""

    def __init__(
        self,
        db: Path,
        *flags: str,
        port: int | None = None,
        env: dict | None = None,
        cwd: Path | None = None,
        capture_output: bool = True,
        startup_timeout_s: float = STARTUP_TIMEOUT_S,
        stop_timeout_s: float = 30.0,
    ) -> None:
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.db = db
        self.stop_timeout_s = stop_timeout_s
        if "--zenoh" not in flags and not any(f.startswith("--zenoh-") for f in flags):
            flags = ("--no-zenoh", *flags)
        command = [
            sys.executable,
            "-m",
            "tcsm.schemas.cli",
            "serve",
            "--port",
            str(self.port),
            "--db",
            str(db),
            "--log-level",
            "warning",
            *flags,
        ]
        self._output = tempfile.TemporaryFile("w+") if capture_output else None
        self.process = subprocess.Popen(
            command,
            stdout=self._output,
            stderr=self._output,
            text=True,
            env={**os.environ, **(env or {})},
            cwd=cwd,
        )
        try:
            wait_until(self._answers, startup_timeout_s, "tcsm serve answering /healthz")
        except BaseException:
            self.stop()
            raise

    def _answers(self) -> bool:
        if self.process.poll() is not None:
            said = self.output() if self._output else "(see its output above)"
            raise RuntimeError(f"tcsm serve exited with {self.process.returncode}: {said}")
        try:
            return httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200
        except httpx.TransportError:
            return False

    def output(self) -> str:
        """What the server has printed so far (stdout and stderr), when it is captured."""
        if self._output is None:
            return ""
        self._output.flush()
        self._output.seek(0)
        return self._output.read()

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float | None = None) -> int:
        """Signal the server and wait (killing it after `timeout_s`, default stop_timeout_s); the
        exit status (-15 for SIGTERM: uvicorn re-raises the SIGTERM it shut down on, after the
        lifespan has checkpointed every map; 0 for SIGINT)."""
        if self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout=self.stop_timeout_s if timeout_s is None else timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode

    def __enter__(self) -> LocalServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
