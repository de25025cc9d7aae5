"""A real `tcsm serve` in a child process on a free loopback port, for the server tests: the
client's LocalServer (REST only unless the flags ask for the bus, output kept for the message if
it dies), with the helpers the tests share."""

from __future__ import annotations

import signal

from tcsm.client.local import STARTUP_TIMEOUT_S, LocalServer, free_port, wait_until

ServerProcess = LocalServer
CLEAN_EXIT = {signal.SIGTERM: -signal.SIGTERM, signal.SIGINT: 0}
__all__ = ["CLEAN_EXIT", "STARTUP_TIMEOUT_S", "ServerProcess", "free_port", "wait_until"]
