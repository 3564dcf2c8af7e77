"""How much ``affcorrs serve`` takes on at once and how long it waits for a client:
:class:`Limits`, one frozen definition of every load-shedding option with its default, its
``affcorrs serve`` flag and its help (the CLI's flags and the docs are made from it).

Where each is enforced:

* ``max_queue``, ``request_timeout``: the service's queue for model work
  (:class:`affcorrs.serve.work.ModelQueue`): 503 with ``Retry-After``.
* ``body_timeout``: the app's body reader (:mod:`affcorrs.serve.app`): 408, connection closed.
* ``max_connections``, ``keep_alive``, ``max_header_kb``: uvicorn's own ``limit_concurrency``,
  ``timeout_keep_alive`` and ``h11_max_incomplete_event_size``; ``header_timeout``: the one
  guard uvicorn lacks, added to its HTTP protocol (:mod:`affcorrs.serve.server`).

This module imports nothing heavy: the CLI builds its flags from it without FastAPI.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from ..errors import ConfigError, clip

__all__ = ["Limits"]


def _opt(default: float, flag: str, metavar: str, help: str, minimum: float, above: bool = False) -> Any:
    """A :class:`Limits` field: its default and, in its metadata, its flag, metavar, help and the
    smallest value it takes (``above``: the value must be greater than ``minimum``)."""
    return field(
        default=default,
        metadata={"flag": flag, "metavar": metavar, "help": help, "minimum": minimum, "above": above},
    )


@dataclass(frozen=True)
class Limits:
    """The service's load-shedding settings (validated when made; ConfigError names the flag).

    Attributes:
        max_queue: requests that may wait for the model beyond the one it runs; one more gets
            503 with ``Retry-After`` at once. 0: only the running one.
        request_timeout: seconds a request may wait to start its model work; past it, 503
            with ``Retry-After``. Work that has started runs to its end (a model pass cannot
            be stopped half-way).
        max_connections: connections served at once; a request arriving while more are open
            gets 503 and its connection is closed (uvicorn's ``limit_concurrency``).
        header_timeout: seconds a connection has to send its request line and headers, from
            its opening or its previous response; else it is closed (408 when it sent part).
        body_timeout: seconds the request body has to arrive, from the end of its headers;
            else 408 and the connection is closed.
        keep_alive: seconds an idle keep-alive connection stays open (uvicorn's
            ``timeout_keep_alive``).
        max_header_kb: largest request line plus headers in KB; larger gets 400 (uvicorn's
            ``h11_max_incomplete_event_size``).
    """

    max_queue: int = _opt(
        4,
        "--max-queue",
        "N",
        "requests that may wait for the model beyond the one it runs; more get 503 with Retry-After",
        0,
    )
    request_timeout: float = _opt(
        60.0,
        "--request-timeout",
        "S",
        "seconds a request may wait to start its model work; past it 503 with Retry-After; "
        "work that has started runs to its end",
        0,
        above=True,
    )
    max_connections: int = _opt(
        64,
        "--max-connections",
        "N",
        "connections served at once; a request arriving while more are open gets 503 and is closed",
        1,
    )
    header_timeout: float = _opt(
        10.0,
        "--header-timeout",
        "S",
        "seconds a connection has to send its request line and headers; else it is closed",
        0,
        above=True,
    )
    body_timeout: float = _opt(
        30.0,
        "--body-timeout",
        "S",
        "seconds the request body has to arrive after its headers; else 408 and the connection is closed",
        0,
        above=True,
    )
    keep_alive: int = _opt(5, "--keep-alive", "S", "seconds an idle keep-alive connection stays open", 1)
    max_header_kb: int = _opt(
        16, "--max-header-kb", "KB", "largest request line plus headers in KB; larger gets 400", 1
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            v, m = getattr(self, f.name), f.metadata
            kind = type(f.default)
            ok_type = isinstance(v, (int, float)) and not isinstance(v, bool) and (kind is float or isinstance(v, int))
            if not ok_type or (v <= m["minimum"] if m["above"] else v < m["minimum"]):
                need = f"{'>' if m['above'] else '>='} {m['minimum']:g}"
                raise ConfigError(
                    f"{m['flag']} {clip(repr(v))} is not valid",
                    f"give {'an integer' if kind is int else 'a number'} {need} (default {f.default:g})",
                )
