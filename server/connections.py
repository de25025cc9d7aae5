"""The HTTP connections of `tcsm serve`: how many may be open, and how long one may say nothing.

uvicorn closes a keep-alive connection that is idle after a response (`timeout_keep_alive`), but
not one that never finishes a request's headers: a fresh connection that sends nothing, or a
byte a minute, holds a file descriptor for ever, and some thousands of them stop the server
accepting anyone. `protocol_class` gives uvicorn's own HTTP protocol (httptools or h11) a
deadline for the headers of every request, counted from the connection's opening and from the
end of each response, and a cap on the connections open at once.
"""

from __future__ import annotations

import asyncio
import logging

from uvicorn.protocols.http.auto import AutoHTTPProtocol

from tcsm.server.settings import ServerSettings

log = logging.getLogger("tcsm.server")


def protocol_class(settings: ServerSettings) -> type[asyncio.Protocol]:
    """uvicorn's HTTP protocol with settings.request_header_timeout_s and
    settings.max_connections."""
    header_timeout_s = settings.request_header_timeout_s
    max_connections = settings.max_connections
    refusal = (
        f"too many connections: this server keeps at most {max_connections} open (setting "
        f"max_connections); retry when one has closed"
    ).encode()

    class DeadlineProtocol(AutoHTTPProtocol):  # type: ignore[misc,valid-type]
        _header_deadline: asyncio.TimerHandle | None = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            if len(self.connections) > max_connections:
                transport.write(
                    b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain\r\n"
                    b"connection: close\r\ncontent-length: %d\r\n\r\n%s" % (len(refusal), refusal)
                )
                transport.close()
                return
            self._arm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._arm()

        def connection_lost(self, exc) -> None:
            if self._header_deadline is not None:
                self._header_deadline.cancel()
            super().connection_lost(exc)

        def _arm(self) -> None:
            if self._header_deadline is not None:
                self._header_deadline.cancel()
            # Both protocols start a new cycle when a request's headers are complete: if the cycle
            # is the same when the deadline comes and it has answered, no request came in time.
            self._header_deadline = self.loop.call_later(
                header_timeout_s, self._headers_due, self.cycle
            )

        def _headers_due(self, cycle_then) -> None:
            self._header_deadline = None
            idle = self.cycle is cycle_then and (self.cycle is None or self.cycle.response_complete)
            if idle and not self.transport.is_closing():
                log.debug(
                    "closed a connection from %s: no request headers within %s s",
                    self.client,
                    header_timeout_s,
                )
                self.timeout_keep_alive_handler()  # uvicorn's own close of an idle connection

    return DeadlineProtocol
