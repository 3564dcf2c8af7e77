"""``affcorrs serve``'s HTTP server settings: uvicorn's own limits from
:class:`~affcorrs.serve.limits.Limits` (:func:`uvicorn_options`), and the one guard uvicorn
lacks, a deadline for the request head (:class:`HeadDeadlineH11`).

uvicorn's ``timeout_keep_alive`` runs only between requests and stops at the first byte of
the next one, and its ``limit_concurrency`` looks at a connection only once its request head
is complete, so a client sending a byte now and then keeps a connection open forever. Here
every connection must send its whole request head within ``header_timeout`` seconds of
opening or of its previous response; else it is closed. The body's deadline is the app's
(:mod:`affcorrs.serve.app`'s body reader), so it holds under any server.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from .limits import Limits

__all__ = ["HeadDeadlineH11", "uvicorn_options"]


class HeadDeadlineH11(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request head (``head_timeout`` seconds,
    a class attribute: :func:`uvicorn_options` makes a subclass with the setting)."""

    head_timeout: float = 10.0
    _head_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_deadline()
        super().connection_lost(exc)

    def handle_events(self) -> None:
        super().handle_events()
        if self.conn.their_state is not h11.IDLE:  # a whole request head has arrived
            self._cancel_head_deadline()

    def on_response_complete(self) -> None:
        self._arm_head_deadline()  # for the next request head (a pipelined one cancels it at once)
        super().on_response_complete()

    def _arm_head_deadline(self) -> None:
        self._cancel_head_deadline()
        self._head_timer = self.loop.call_later(self.head_timeout, self._head_timed_out)

    def _cancel_head_deadline(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
            return
        if self.conn.our_state is h11.IDLE:  # no response under way: say why before closing
            body = json.dumps(
                {
                    "error": f"the request head did not arrive within {self.head_timeout:g} s",
                    "hint": "send the request line and headers at once (the server's --header-timeout sets the limit)",
                }
            ).encode()
            self.transport.write(
                b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\nconnection: close\r\n"
                b"content-length: %d\r\n\r\n%s" % (len(body), body)
            )
        self.transport.close()


def uvicorn_options(limits: Limits) -> dict[str, Any]:
    """The keyword arguments of ``uvicorn.run`` / ``uvicorn.Config`` that enforce ``limits``:
    the h11 protocol with the head deadline, ``limit_concurrency`` (uvicorn counts the
    connection asking: ``max_connections + 1`` lets ``max_connections`` be served),
    ``timeout_keep_alive`` and ``h11_max_incomplete_event_size``."""
    protocol = type("HeadDeadlineH11", (HeadDeadlineH11,), {"head_timeout": float(limits.header_timeout)})
    return {
        "http": protocol,
        "limit_concurrency": limits.max_connections + 1,
        "timeout_keep_alive": limits.keep_alive,
        "h11_max_incomplete_event_size": limits.max_header_kb * 1024,
    }
