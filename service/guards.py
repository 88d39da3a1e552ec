"""Guards at the HTTP layer below the app: connections whose request head stalls are closed."""
from __future__ import annotations

import logging

_log = logging.getLogger("illumgrid.service")


def header_guarded_protocol(header_timeout_s: float):
    """uvicorn's HTTP protocol class, closing connections whose request head stalls.

    uvicorn times out idle keep-alive connections but not a client that opens a connection, or
    sends part of a request head, and then stalls; this one closes such a connection
    `header_timeout_s` after it opened or after the first byte of the head.
    """
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    class HeaderGuardedProtocol(HttpToolsProtocol):
        _head_timer = None

        def _arm(self):
            if self._head_timer is None:
                self._head_timer = self.loop.call_later(header_timeout_s, self._head_timed_out)

        def _disarm(self):
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self):
            self._head_timer = None
            if not self.transport.is_closing():
                _log.warning("closing a connection from %s: no complete request head in %g s",
                             self.client, header_timeout_s)
                self.transport.close()

        def connection_made(self, transport):
            super().connection_made(transport)
            self._arm()

        def data_received(self, data: bytes) -> None:
            if self.cycle is None or self.cycle.response_complete:
                self._arm()  # the start of a new request head
            super().data_received(data)

        def on_headers_complete(self) -> None:
            self._disarm()
            super().on_headers_complete()

        def connection_lost(self, exc):
            self._disarm()
            super().connection_lost(exc)

    return HeaderGuardedProtocol
