"""The HTTP service: one process holding the model, the library, the JSON API and the UI
(request bodies in :mod:`~affcorrs.serve.schemas`, their decoding in :mod:`~affcorrs.serve.codec`).

Endpoints (JSON; images and masks travel as base64 PNG/JPEG, masks also as COCO RLE):

* ``POST /v1/transfer``: a target image (optional ``depth`` 16-bit PNG in mm, ``camera``,
  ``target_mask``) and a support (a library name, ``"auto"``, or inline: image + part masks)
  -> per part its mask (``mask_format`` ``png`` or ``rle``), foreground fraction, whether it
  is there (``present`` and its evidence ``presence``), optionally its score map (``scores``:
  a heatmap PNG and the float32 values) and, with depth and camera, the skill bound to the
  part run on the mask (:func:`affcorrs.skills.run_skill`); an overlay.  ``"support": "auto"``
  uses the library as a memory (:mod:`affcorrs.memory`: ``parts``, ``top_k``, ``fusion``,
  ``views``) and answers, per part, the supports fused (``supports``: view, score, weight).
* ``POST /v1/retrieve``: a target image and parts -> per part the library's best supports
  (support, view, score), as ``"support": "auto"`` would fuse them.
* ``GET /v1/supports``, ``GET /v1/supports/{name}`` (+ ``/image``, ``/thumbnail``,
  ``/parts/{part}`` PNGs), ``POST /v1/supports``, ``DELETE /v1/supports/{name}``.
* ``GET /v1/backbones``, ``GET /healthz``, ``GET /openapi.json``; the UI at ``/``.

Errors are ``{"error": message, "hint": fix}`` with 400 (bad input: the CLI's messages;
a Host header the service does not answer to), 401 (token), 404, 409 (exists), 408 (a body
that did not arrive in time), 413 (too large), 422 (malformed request), 503 with
``Retry-After`` (busy: see below); never a trace. Messages and provenance name the library by
its folder name and weights by their file name (and sha256), never by a server path, and cut
echoed input (:mod:`~affcorrs.serve.public`).

Every request passes, in this order, before the app sees it:

1. the **Host check**: the ``Host`` header (port dropped, IPv6 brackets removed) must be one
   of ``ServiceSettings.allowed_hosts`` (the loopback names by default; ``affcorrs serve`` adds
   the ``--host`` it binds and each ``--allow-host NAME``), else 400.  A web page the user
   visits cannot drive the service through DNS rebinding (its requests carry its own name).
2. the **token** (when ``ServiceSettings.token`` is set), read without touching the body:
   ``Authorization: Bearer T``, ``X-AffCorrs-Token: T`` or the ``affcorrs_token`` cookie; else
   401.  The UI link ``GET /?token=T`` (the only place a query token counts) sets that cookie
   (HttpOnly, SameSite=Strict) and answers 303 to ``/`` without the token.  ``token=`` values
   are redacted from uvicorn's access log (:func:`install_log_redaction`).
3. the **body reader**: the whole body, at most ``max_request_bytes`` (else 413), within
   ``limits.body_timeout`` seconds of the headers (else 408, and the connection is closed).

Images are decoded by :func:`affcorrs.inputs.decode_image_bytes` (pixel count from the header,
checked against ``max_pixels`` before any pixel is decoded); RLE masks by
:func:`affcorrs.rle.decode` under the same ``max_pixels``.
**Load shedding** (:class:`~affcorrs.serve.limits.Limits`): model work (``/v1/transfer``,
``/v1/retrieve``) goes through a bounded line (:class:`~affcorrs.serve.work.ModelQueue`): one
pass at a time in arrival order, at most ``limits.max_queue`` requests waiting (one more gets
503 with ``Retry-After`` at once), none waiting more than ``limits.request_timeout`` seconds
to start (503 with ``Retry-After``; work that started runs to its end). It runs in the line's
own worker threads, so reads (``/v1/supports``, its images and thumbnails, ``/v1/backbones``,
``/healthz``) never wait for the model nor for its threads. ``affcorrs serve`` also caps the connections
and cuts slow request heads (uvicorn's settings, :mod:`~affcorrs.serve.server`).

**One library state per request.** A request works on one state of the library
(:meth:`affcorrs.library.Library.state`, cached per generation, so the entries are read once per
state, not per request): its entries, their files or prepared supports, and for ``"support":
"auto"`` the Memory built for that state (kept per generation, views and descriptor, so repeated
requests describe no entry again). When a support it uses is removed or replaced under it
(:class:`~affcorrs.errors.LibraryChanged`), the request starts again on the new state; after
:data:`_STATE_RETRIES` such changes it answers 503 with ``Retry-After``. Its provenance names
the state (library name and generation).
"""

from __future__ import annotations

import base64
import hmac
import logging
import os
import re
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, TypeVar
from urllib.parse import parse_qsl, unquote_plus, urlencode

import anyio
import numpy as np
from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import HTTPConnection

from .. import backbones as _b
from .. import rle as _rle
from ..camera import Camera
from ..errors import AffCorrsError, BusyError, ConfigError, InputError, LibraryChanged, clip
from ..inputs import DEFAULT_DEPTH_SCALE
from ..library.cache import prepare_library_support
from ..library.store import (
    ExistsError,
    Library,
    LibraryState,
    NotFoundError,
    SupportEntry,
    check_name,
    check_part_name,
    wanted_parts,
)
from ..memory import AUTO, Memory, MemorySettings, MemoryTransfer, Ranking, is_negative, mirror
from ..outputs import to_jsonable
from ..pipeline import AffCorrs
from ..provenance import __version__
from ..records import TransferResult
from ..skillnames import bind
from ..skills.cloud import CloudPart, part_cloud
from ..skills.registry import run_skill
from ..viz import overlay
from .codec import b64encode, decode_depth, decode_image, decode_mask, heatmap, png_b64
from .limits import Limits
from .public import Redactor, public_weights
from .schemas import (
    MEMORY_FIELDS,
    RLE,
    BackboneOut,
    CloudOut,
    ErrorBody,
    PartOut,
    PresenceOut,
    RankingOut,
    RetrievedOut,
    RetrieveRequest,
    RetrieveResponse,
    ScoreArray,
    SupportHitOut,
    SupportIn,
    SupportList,
    SupportOut,
    TransferRequest,
    TransferResponse,
)
from .work import ModelQueue

log = logging.getLogger(__name__)
_T = TypeVar("_T")

__all__ = ["LOOPBACK_HOSTS", "ServiceSettings", "create_app", "install_log_redaction"]

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")  # the Host names answered by default
MIN_TOKEN_CHARS = 16  # shorter tokens are refused (guessable)
TOKEN_COOKIE = "affcorrs_token"  # the cookie the UI link /?token=T sets
_HOST_CHARS = re.compile(r"[a-z0-9._:%-]+")  # what a host name or address in the allow list may hold


@dataclass
class ServiceSettings:
    """How ``affcorrs serve`` runs.

    Attributes:
        library: library folder (None: ``$AFFCORRS_LIBRARY`` / the per-user default).
        backbone, weights, config, device: the model (:meth:`affcorrs.AffCorrs.from_pretrained`).
        token: when set, every request must carry it (``Authorization: Bearer T``,
            ``X-AffCorrs-Token: T`` or the ``affcorrs_token`` cookie, which the UI link
            ``GET /?token=T`` sets); at least 16 visible ASCII characters.
        allowed_hosts: the names the ``Host`` header may carry (port dropped; ``[::1]`` and
            ``::1`` are the same); any other Host, or none, gets 400.
        max_request_bytes: largest request body.
        max_pixels: largest image (width x height), also the largest RLE mask.
        limits: the load-shedding settings (:class:`~affcorrs.serve.limits.Limits`: the
            model's queue and time limit, the body deadline; the server's connection cap and
            head deadline are :func:`affcorrs.serve.server.uvicorn_options` of them).
        model: a ready :class:`affcorrs.AffCorrs` to use instead of loading one (tests).

    Raises:
        ConfigError: a token that is too short, blank or not sendable in a header; an
            allowed host that is not a host name or address; limits that are not Limits.
    """

    library: str | Path | None = None  # library folder; None: $AFFCORRS_LIBRARY / the per-user default
    backbone: str = "dino_vits8"  # backbone name (affcorrs.backbones)
    weights: str | Path | None = None  # weights file; None: $AFFCORRS_WEIGHTS or the backbone's source
    config: Mapping[str, Any] = field(default_factory=dict)  # overrides of the pipeline's defaults
    device: str = "cpu"  # torch device
    token: str | None = None  # required on every request when set (see the class docstring)
    allowed_hosts: tuple[str, ...] = LOOPBACK_HOSTS  # Host header names answered; others get 400
    max_request_bytes: int = 32 * 2**20  # largest request body (bytes); 0: no limit
    max_pixels: int = 16_000_000  # largest image / RLE mask (width x height)
    limits: Limits = Limits()  # the model's queue and time limit, the body and head deadlines, the connection cap
    model: AffCorrs | None = None  # a ready AffCorrs instead of loading one (tests)

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """Refuse a weak token or a malformed allowed host (:class:`ConfigError`)."""
        check_token(self.token)
        if isinstance(self.allowed_hosts, str) or not all(isinstance(h, str) for h in self.allowed_hosts):
            raise ConfigError(
                f"allowed_hosts must be a tuple of host names, got {self.allowed_hosts!r}"[:300],
                "pass e.g. ('127.0.0.1', 'localhost', 'myhost.lan')",
            )
        self.allowed_hosts = tuple(self.allowed_hosts)
        for h in self.allowed_hosts:
            allowed_host_name(h)
        if not isinstance(self.limits, Limits):
            raise ConfigError(
                f"limits must be an affcorrs.serve.limits.Limits, got {type(self.limits).__name__}",
                "pass limits=Limits(max_queue=..., ...)",
            )


def check_token(token: str | None) -> str | None:
    """``token`` if it is usable: None (no token), or 16+ visible ASCII characters.

    Raises:
        ConfigError: too short, only whitespace, or holding characters (spaces, control or
            non-ASCII characters) that cannot travel unchanged in an HTTP header or cookie.
    """
    if token is None:
        return None
    if not isinstance(token, str):
        raise ConfigError(f"the token must be a string, got {type(token).__name__}", "pass --token T")
    fix = (
        f"use a random token of at least {MIN_TOKEN_CHARS} characters, e.g. from: python -c "
        "'import secrets; print(secrets.token_urlsafe(24))'"
    )
    if not token.strip():
        raise ConfigError("the token is blank (only whitespace)", fix)
    if len(token) < MIN_TOKEN_CHARS:
        raise ConfigError(f"the token is {len(token)} characters, shorter than {MIN_TOKEN_CHARS}", fix)
    if not all("!" <= c <= "~" for c in token):
        raise ConfigError(
            "the token holds spaces, control or non-ASCII characters, which cannot be sent unchanged in an HTTP header",
            fix,
        )
    return token


def host_name(value: str) -> str | None:
    """The host name of a ``Host`` header value: port dropped, IPv6 brackets removed, lower
    case (``"[::1]:8765"`` -> ``"::1"``, ``"LocalHost:80"`` -> ``"localhost"``); None if malformed."""
    v = value.strip().lower()
    if v.startswith("["):
        end = v.find("]")
        if end < 0:
            return None
        name, rest = v[1:end], v[end + 1 :]
        if rest and not (rest[0] == ":" and (rest[1:] == "" or (rest[1:].isascii() and rest[1:].isdigit()))):
            return None
        return name or None
    if v.count(":") == 1:  # name:port (a bare IPv6 address has several colons)
        v, port = v.split(":")
        if port and not (port.isascii() and port.isdigit()):
            return None
    return v or None


def allowed_host_name(value: str) -> str:
    """The normalized name of an allow-list entry (:func:`host_name`), or ConfigError."""
    name = host_name(value) if isinstance(value, str) else None
    if name is None or not _HOST_CHARS.fullmatch(name):
        raise ConfigError(
            f"allowed host {value!r} is not a host name or address"[:300],
            "give a name such as myhost.lan or an address such as 192.168.1.5 (--allow-host NAME)",
        )
    return name


# --------------------------------------------------------------------------- the app


class _State:
    def __init__(self, settings: ServiceSettings) -> None:
        self.settings = settings
        self.library = Library(settings.library, max_pixels=settings.max_pixels)
        self.model = settings.model or AffCorrs.from_pretrained(
            settings.backbone, weights=settings.weights, config=dict(settings.config), device=settings.device
        )
        lim = settings.limits
        self.queue = ModelQueue(lim.max_queue, lim.request_timeout)  # the model: `with state.queue.model():`
        weights = getattr(getattr(self.model, "backbone", None), "weights", None)
        named = {self.library.root: self.library_name}
        for p in (getattr(weights, "path", None), getattr(weights, "converted_path", None)):
            if p:
                named[p] = Path(p).name
        self.redact = Redactor(named)
        self.started = time.time()
        #: (library generation, model, views, descriptor) -> Memory; only the newest state's are kept
        self.memories: OrderedDict[tuple[Any, ...], Memory] = OrderedDict()

    @property
    def library_name(self) -> str:
        """The library's folder name (what answers call it; never its path)."""
        return Path(os.path.abspath(self.library.root)).name

    def memory(self, settings: MemorySettings, lib_state: LibraryState) -> Memory:
        """The Memory of ``lib_state`` (the one state of the library the request works on) for
        this model and the settings' views and descriptor, built once per state (call it with
        the model: it describes the entries the descriptor store lacks)."""
        key = (lib_state.generation, id(self.model), settings.views, settings.descriptor)
        mem = self.memories.get(key)
        if mem is None:
            for k in [k for k in self.memories if k[0] != lib_state.generation]:
                del self.memories[k]
            mem = Memory(lib_state, self.model, settings)
            self.memories[key] = mem
        self.memories.move_to_end(key)
        return mem


def _error(status: int, message: str, hint: str | None = None) -> JSONResponse:
    return JSONResponse({"error": message, "hint": hint}, status_code=status)


class _BodyRead:
    """ASGI middleware: the whole body is read before the app sees the request. Over ``limit``
    bytes (declared or streamed; 0: no limit) -> 413; not all there within ``timeout`` seconds
    of the first read -> 408 and the connection is closed (a client sending a byte now and
    then holds nothing for long)."""

    def __init__(self, app: Any, limit: int, timeout: float) -> None:
        self.app, self.limit, self.timeout = app, limit, timeout

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        too_big = _error(
            413,
            f"the request is over the limit of {self.limit} bytes",
            "send smaller images (the server's --max-request-mb sets the limit)",
        )
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    if self.limit and int(v) > self.limit:
                        return await too_big(scope, receive, send)
                except ValueError:
                    return await _error(400, "bad Content-Length header")(scope, receive, send)
        chunks, size, more = [], 0, True
        with anyio.move_on_after(self.timeout) as deadline:
            while more:
                msg = await receive()
                if msg["type"] != "http.request":
                    break
                chunks.append(msg.get("body", b""))
                size += len(chunks[-1])
                if self.limit and size > self.limit:
                    return await too_big(scope, receive, send)
                more = msg.get("more_body", False)
        if deadline.cancelled_caught:
            slow = _error(
                408,
                f"the request body did not arrive within {self.timeout:g} s",
                "send the whole body at once (the server's --body-timeout sets the limit)",
            )
            slow.headers["connection"] = "close"
            return await slow(scope, receive, send)
        body = b"".join(chunks)
        sent = False

        async def replay() -> dict:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)


async def _refuse(scope: dict, receive: Any, send: Any, response: Response) -> None:
    """Answer ``response`` without reading the body (a WebSocket is closed: policy violation)."""
    if scope["type"] == "websocket":
        await send({"type": "websocket.close", "code": 1008})
        return
    await response(scope, receive, send)


class _HostCheck:
    """ASGI middleware (outermost): answer only requests whose ``Host`` names this service.

    A page on another site can make the browser send requests to 127.0.0.1 under its own
    name (DNS rebinding); such requests carry that name in ``Host`` and get 400 here.
    """

    def __init__(self, app: Any, allowed: tuple[str, ...]) -> None:
        self.app = app
        self.allowed = frozenset(allowed_host_name(h) for h in allowed)
        self.shown = ", ".join(sorted(self.allowed))

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        hosts = [v.decode("latin-1") for k, v in scope.get("headers", []) if k == b"host"]
        if len(hosts) != 1:
            what = "has no Host header" if not hosts else "has several Host headers"
            return await _refuse(
                scope,
                receive,
                send,
                _error(400, f"the request {what}", "send one 'Host: 127.0.0.1:PORT' header (HTTP/1.1 clients do)"),
            )
        name = host_name(hosts[0])
        if name is None or name not in self.allowed:
            shown = repr(hosts[0][:100])
            fix = f"open the service by one of its names ({self.shown})"
            if name is not None and _HOST_CHARS.fullmatch(name):
                fix += (
                    f", or start it with --allow-host {name} (ServiceSettings.allowed_hosts) if clients "
                    "reach it by that name"
                )
            return await _refuse(
                scope, receive, send, _error(400, f"the Host header {shown} is not a name this service answers to", fix)
            )
        return await self.app(scope, receive, send)


class _TokenCheck:
    """ASGI middleware: every request carries the token (headers or cookie), checked before the
    body is read; ``GET /?token=T`` (the UI link) sets the cookie and redirects to ``/``."""

    def __init__(self, app: Any, token: str) -> None:
        self.app, self.token = app, token
        self._token = token.encode("utf-8")

    def _ok(self, given: str | None) -> bool:
        return bool(given) and hmac.compare_digest(given.encode("utf-8", "replace"), self._token)

    @staticmethod
    def _credential(conn: HTTPConnection) -> str | None:
        scheme, _, value = conn.headers.get("authorization", "").partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
        return conn.headers.get("x-affcorrs-token") or conn.cookies.get(TOKEN_COOKIE) or None

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        if scope["type"] == "http" and scope["method"] == "GET" and scope["path"] == "/":
            pairs = parse_qsl(scope.get("query_string", b"").decode("latin-1"), keep_blank_values=True)
            given = [v for k, v in pairs if k == "token"]
            if given:
                if len(given) != 1 or not self._ok(given[0]):
                    return await _refuse(scope, receive, send, self._unauthorized())
                kept = urlencode([(k, v) for k, v in pairs if k != "token"])
                resp = RedirectResponse(
                    "/" + (f"?{kept}" if kept else ""),
                    status_code=303,
                    headers={"cache-control": "no-store", "referrer-policy": "no-referrer"},
                )
                resp.set_cookie(TOKEN_COOKIE, self.token, httponly=True, samesite="strict", path="/")
                return await resp(scope, receive, send)
        if not self._ok(self._credential(HTTPConnection(scope))):
            return await _refuse(scope, receive, send, self._unauthorized())
        return await self.app(scope, receive, send)

    @staticmethod
    def _unauthorized() -> JSONResponse:
        resp = _error(
            401,
            "missing or wrong token",
            "send 'Authorization: Bearer T' or 'X-AffCorrs-Token: T' (or open the UI at /?token=T)",
        )
        resp.headers["www-authenticate"] = "Bearer"
        return resp


_QUERY_PARAM = re.compile(r"([?&;])([^=&;#\s\"]*)=([^&;#\s\"]*)")
_SECRET_PARAMS = frozenset({"token", TOKEN_COOKIE})


def redact_tokens(text: str) -> str:
    """``text`` with the value of every ``token=`` query parameter replaced by ``[redacted]``
    (the name compared case-insensitively, after percent-decoding)."""

    def sub(m: re.Match) -> str:
        return f"{m[1]}{m[2]}=[redacted]" if unquote_plus(m[2]).lower() in _SECRET_PARAMS else m[0]

    return _QUERY_PARAM.sub(sub, text) if "=" in text else text


class RedactTokens(logging.Filter):
    """A logging filter: :func:`redact_tokens` on a record's string arguments (uvicorn's access
    record: ``(client, method, path?query, http_version, status)``) or on its message."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple) and record.args:
            record.args = tuple(redact_tokens(a) if isinstance(a, str) else a for a in record.args)
        elif not record.args and isinstance(record.msg, str):
            record.msg = redact_tokens(record.msg)
        return True


def install_log_redaction(names: tuple[str, ...] = ("uvicorn.access",)) -> None:
    """Put one :class:`RedactTokens` filter on each named logger (idempotent). Logging
    configuration (uvicorn's ``dictConfig``) replaces the loggers' handlers, not their filters."""
    for n in names:
        lg = logging.getLogger(n)
        if not any(isinstance(f, RedactTokens) for f in lg.filters):
            lg.addFilter(RedactTokens())


_ERRORS = {
    400: {"model": ErrorBody, "description": "bad input"},
    401: {"model": ErrorBody},
    404: {"model": ErrorBody},
    408: {"model": ErrorBody, "description": "the body did not arrive in time"},
    409: {"model": ErrorBody},
    413: {"model": ErrorBody},
    422: {"model": ErrorBody, "description": "malformed request"},
    503: {"model": ErrorBody, "description": "busy: retry after the Retry-After header's seconds"},
}


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    """The FastAPI app (the model is loaded here, once).

    Requests pass the Host check, then the token (when set), then the body limit, before the
    app (see the module docstring); ``token=`` values are kept out of uvicorn's access log.

    Raises:
        ConfigError: bad settings (:meth:`ServiceSettings.check`).
    """
    settings = settings or ServiceSettings()
    settings.check()
    install_log_redaction()
    state = _State(settings)
    app = FastAPI(
        title="affcorrs",
        version=__version__,
        docs_url=None,
        redoc_url=None,
        description="One-shot transfer of affordance part masks (AffCorrs, CoRL 2022): a library of "
        "annotated supports, transfer to targets, skills on RGB-D.",
    )
    app.state.affcorrs = state

    # ---------------------------------------------------------------- errors
    def _answer(status: int, message: str, hint: str | None = None) -> JSONResponse:
        """An error as answered: no server path, echoed input cut (:meth:`Redactor.message`)."""
        return _error(status, state.redact.message(message) or "", state.redact.message(hint))

    @app.exception_handler(NotFoundError)
    async def _not_found(_: Request, exc: NotFoundError) -> JSONResponse:
        return _answer(404, exc.message, exc.hint)

    @app.exception_handler(ExistsError)
    async def _exists(_: Request, exc: ExistsError) -> JSONResponse:
        return _answer(409, exc.message, exc.hint)

    @app.exception_handler(BusyError)
    async def _busy(_: Request, exc: BusyError) -> JSONResponse:
        resp = _answer(503, exc.message, exc.hint)
        resp.headers["retry-after"] = str(exc.retry_after)
        return resp

    @app.exception_handler(AffCorrsError)
    async def _bad_input(_: Request, exc: AffCorrsError) -> JSONResponse:
        return _answer(400, exc.message, exc.hint)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        errs = exc.errors()
        first = errs[0] if errs else {}
        loc = ".".join(clip(str(x)) for x in first.get("loc", ()) if x != "body")
        msg = state.redact.message
        return JSONResponse(
            {
                "error": msg(f"invalid request: {loc or 'body'}: {first.get('msg', 'malformed')}"),
                "hint": "see the request schema at /openapi.json",
                "detail": [
                    {"loc": [clip(str(x)) for x in e.get("loc", ())], "msg": msg(str(e.get("msg")))} for e in errs[:20]
                ],
            },
            status_code=422,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return _answer(exc.status_code, str(exc.detail))

    @app.exception_handler(Exception)
    async def _internal(_: Request, exc: Exception) -> JSONResponse:  # pragma: no cover - a bug
        log.exception("internal error")
        return _error(500, f"internal error ({type(exc).__name__})", "this is a bug in affcorrs; please report it")

    # ---------------------------------------------------------------- health, backbones
    @app.get("/healthz", tags=["service"])
    async def healthz() -> dict[str, Any]:
        """Liveness: answers while transfers run and wait. ``busy``: requests admitted for the
        model (running, waiting or decoding their inputs); ``queued``: those waiting for it;
        ``precision``: what the backbone computes in (``fp32 | bf16 | fp16``); ``runtime``: what runs
        its forward (``torch | onnxruntime | openvino``)."""
        weights = getattr(getattr(state.model, "backbone", None), "weights", None)
        precision = getattr(state.model, "precision", None)
        return {
            "status": "ok",
            "backbone": state.model.backbone_name,
            "precision": precision.used if precision is not None else None,
            "runtime": getattr(getattr(state.model, "runtime", None), "used", None),
            "weights": public_weights(weights.to_dict()) if weights is not None else None,
            "library": state.library_name,
            "busy": state.queue.admitted,
            "queued": state.queue.waiting,
            "max_queue": state.queue.max_queue,
            "uptime_s": round(time.time() - state.started, 3),
            "version": __version__,
        }

    @app.get("/v1/backbones", response_model=list[BackboneOut], tags=["service"])
    def backbones() -> list[BackboneOut]:
        return [
            BackboneOut(
                name=n,
                description=_b.get_spec(n).description,
                has_saliency=_b.get_spec(n).has_saliency,
                loaded=n == state.model.backbone_name,
            )
            for n in _b.available()
        ]

    # ---------------------------------------------------------------- supports
    def _summary(e: Any) -> SupportOut:
        return SupportOut.model_validate(e.summary())

    @app.get("/v1/supports", response_model=SupportList, response_model_by_alias=True, tags=["supports"])
    def list_supports() -> SupportList:
        return SupportList(supports=[_summary(e) for e in state.library.entries()])

    @app.get(
        "/v1/supports/{name}",
        response_model=SupportOut,
        response_model_by_alias=True,
        responses=_ERRORS,
        tags=["supports"],
    )
    def get_support(name: str) -> SupportOut:
        return _summary(state.library.get(name))

    @app.get(
        "/v1/supports/{name}/image",
        responses={**_ERRORS, 200: {"content": {"image/png": {}}}},
        response_class=Response,
        tags=["supports"],
    )
    def support_image(name: str) -> Response:
        return Response(base64.b64decode(png_b64(state.library.get(name).load_image())), media_type="image/png")

    @app.get(
        "/v1/supports/{name}/thumbnail",
        responses={**_ERRORS, 200: {"content": {"image/png": {}}}},
        response_class=Response,
        tags=["supports"],
    )
    def support_thumbnail(
        name: str,
        size: int = Query(128, ge=16, le=512, description="longest side in pixels"),
        view: Literal["original", "mirror"] = Query("original", description="mirror: flipped left-right"),
    ) -> Response:
        """The support's image scaled down to ``size`` px on its longest side (never up)."""
        from PIL import Image

        img = state.library.get(name).load_image()
        if view == "mirror":
            img = mirror(img)
        pil = Image.fromarray(img)
        pil.thumbnail((size, size), Image.Resampling.LANCZOS)
        return Response(
            base64.b64decode(png_b64(np.asarray(pil))),
            media_type="image/png",
            headers={"cache-control": "no-cache"},
        )

    @app.get(
        "/v1/supports/{name}/parts/{part}",
        responses={**_ERRORS, 200: {"content": {"image/png": {}}}},
        response_class=Response,
        tags=["supports"],
    )
    def support_part(name: str, part: str) -> Response:
        m = state.library.get(name).load_mask(part)
        return Response(base64.b64decode(png_b64(m.astype(np.uint8) * 255)), media_type="image/png")

    @app.post(
        "/v1/supports",
        response_model=SupportOut,
        response_model_by_alias=True,
        status_code=201,
        responses=_ERRORS,
        tags=["supports"],
    )
    def add_support(body: SupportIn) -> SupportOut:
        mp = settings.max_pixels
        check_name(body.name)
        for p in body.parts:
            check_part_name(p)
        img = decode_image(body.image, "support image", mp)
        shape = img.shape[:2]
        masks = {p: decode_mask(m, shape, f"part mask {p!r}", mp) for p, m in body.parts.items()}
        scale = body.camera.depth_scale if body.camera else DEFAULT_DEPTH_SCALE
        depth = decode_depth(body.depth, shape, "support depth", mp, scale) if body.depth else None
        e = state.library.add(
            body.name,
            img,
            masks,
            cls=body.class_,
            depth=depth,
            camera=body.camera.model_dump() if body.camera else None,
            skills=body.skills,
            keypoints=body.keypoints,
            notes=body.notes,
            replace=body.replace,
        )
        return _summary(e)

    @app.delete("/v1/supports/{name}", responses=_ERRORS, tags=["supports"])
    def delete_support(name: str) -> dict[str, str]:
        state.library.remove(name)
        return {"removed": name}

    # ---------------------------------------------------------------- transfer
    # model work: admitted to the bounded line, run in its own threads (ModelQueue.run)
    @app.post("/v1/transfer", response_model=TransferResponse, responses=_ERRORS, tags=["transfer"])
    async def transfer(body: TransferRequest) -> TransferResponse:
        resp = await state.queue.run(_transfer_auto if body.support == AUTO else _transfer, state, body)
        return _public_transfer(state, resp)

    @app.post("/v1/retrieve", response_model=RetrieveResponse, responses=_ERRORS, tags=["transfer"])
    async def retrieve(body: RetrieveRequest) -> RetrieveResponse:
        """The best supports of each part for a target, as ``"support": "auto"`` would fuse them."""
        resp = await state.queue.run(_retrieve, state, body)
        resp.warnings = [state.redact.path_free(w) for w in resp.warnings]
        return resp

    # ---------------------------------------------------------------- UI
    static = resources.files("affcorrs.serve") / "static"

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(str(static / "index.html"), media_type="text/html")

    app.mount("/static", StaticFiles(directory=str(static)), name="static")
    # the last added runs first: Host check -> token -> body reader -> app
    app.add_middleware(_BodyRead, limit=settings.max_request_bytes, timeout=settings.limits.body_timeout)
    if settings.token:
        app.add_middleware(_TokenCheck, token=settings.token)
    app.add_middleware(_HostCheck, allowed=settings.allowed_hosts)
    return app


_AUTO_ONLY = ("parts", *MEMORY_FIELDS)  # fields only "support": "auto" reads


def _target_inputs(
    state: _State, body: TransferRequest | RetrieveRequest
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The decoded and checked ``(target, target_mask, depth in metres)`` of a request (the depth
    read with the request camera's ``depth_scale``, millimetres without a camera)."""
    mp = state.settings.max_pixels
    target = decode_image(body.target, "target image", mp)
    shape = target.shape[:2]
    tmask = decode_mask(body.target_mask, shape, "target mask", mp) if body.target_mask is not None else None
    camera = body.camera if isinstance(body, TransferRequest) else None
    scale = camera.depth_scale if camera is not None else DEFAULT_DEPTH_SCALE
    depth_m = decode_depth(body.depth, shape, "target depth", mp, scale) if body.depth else None
    return target, tmask, depth_m


def _check_cloud(body: TransferRequest) -> None:
    """``cloud: true`` needs the depth and the camera the points are lifted with."""
    if body.cloud and (body.depth is None or body.camera is None):
        raise InputError(
            "cloud: true needs the target's depth and camera (the points are lifted with them)",
            "send depth and camera with the request, or drop cloud",
        )


def _transfer(state: _State, body: TransferRequest) -> TransferResponse:
    """Decode and check every input, then run the model under the lock."""
    mp = state.settings.max_pixels
    model = state.model
    _check_cloud(body)
    given = [f for f in _AUTO_ONLY if getattr(body, f) is not None]
    if given:
        raise InputError(
            f'{", ".join(given)} {"applies" if len(given) == 1 else "apply"} only with "support": "auto"',
            f'send "support": "auto" to use the library as a memory, or drop {", ".join(given)}',
        )
    target, tmask, depth_m = _target_inputs(state, body)
    camera = Camera.from_dict(body.camera.model_dump(), source="camera") if body.camera else None
    inline = None
    if isinstance(body.support, str):

        def _checked(ls: LibraryState) -> SupportEntry:
            e = ls.get(check_name(body.support)).check_support()
            e.verify()
            return e

        # a missing, negative or broken support fails before the queue; a replaced one is read again
        _, entry = _on_one_state(state, _checked)
        support_name = body.support
        binding = entry.skills
    else:
        s = body.support
        if not s.parts:
            raise InputError("the inline support has no parts", "give at least one part mask")
        for p in s.parts:
            check_part_name(p)
        simg = decode_image(s.image, "support image", mp)
        smasks = {p: decode_mask(m, simg.shape[:2], f"part mask {p!r}", mp) for p, m in s.parts.items()}
        sdepth = decode_depth(s.depth, simg.shape[:2], "support depth", mp) if s.depth else None
        binding = bind(list(smasks), s.skills)
        inline = (simg, smasks, sdepth)
        support_name = "(inline)"

    with state.queue.model():
        if inline is None:  # the entry, its files and its skills from one state of the library
            _, (support, entry) = _on_one_state(
                state, lambda ls: prepare_library_support(state.library, model, support_name, state=ls)
            )
            binding = entry.skills
        else:
            support = model.prepare_support(inline[0], parts=inline[1], depth=inline[2])
        result = model.transfer(support, target, target_mask=tmask, depth=depth_m)
    return _response(body, support_name, target, result, binding, depth_m if camera else None, camera)


def _auto_parts(lib_state: LibraryState, requested: Sequence[str] | None) -> list[str]:
    """The parts to look for in ``lib_state`` (``requested``, or every part of its positive
    entries); LibraryError for an empty library or a part no entry has."""
    for p in requested or ():
        check_part_name(p)
    positives = sorted({p for e in lib_state.entries if not is_negative(e) for p in e.parts})
    return wanted_parts(
        positives,
        bool(lib_state.entries),
        requested,
        "the library",
        "add one: POST /v1/supports, the UI's 'Save to library', or affcorrs library add NAME IMAGE --part P=MASK.png",
        "add one: affcorrs library add NAME IMAGE --part {part}=MASK.png (or POST /v1/supports), or leave the part out",
    )


#: how many times a request starts again on the library's newest state when the state it read
#: changed under it (a support it used was removed or replaced) before it answers 503
_STATE_RETRIES = 2


def _on_one_state(state: _State, work: Callable[[LibraryState], _T]) -> tuple[LibraryState, _T]:
    """``work(lib_state)`` on one state of the library, read once (entries, their files and the
    Memory built for it); when the library changed under it (:class:`LibraryChanged`), the work
    starts again on the new state, and after :data:`_STATE_RETRIES` such changes the request is
    503 with ``Retry-After`` (never a 500, never an answer mixing two states)."""
    for _ in range(_STATE_RETRIES + 1):
        lib_state = state.library.state()
        try:
            return lib_state, work(lib_state)
        except LibraryChanged as exc:
            log.info("library changed during a request (%s): starting again on its new state", exc.message)
    raise BusyError(
        f"the library {lib_state.name!r} kept changing while the request ran",
        "retry when the library's changes are done",
        retry_after=1,
    )


def _clamped(
    candidates: Mapping[str, int], top_k: int, fused: Mapping[str, int] | None = None, per_entry: int = 1
) -> list[str]:
    """Warnings for the parts whose candidates (part -> views having it) were fewer than ``top_k``,
    and for those whose ``fused`` supports (part -> how many) were fewer than their candidates
    allow (too few entries for the views taken per entry)."""
    out = []
    for p, n in candidates.items():
        if top_k > n:
            out.append(f"top_k {top_k} is more than the {n} support views having {p!r}: using {n}")
        elif fused is not None and fused[p] < top_k:
            out.append(
                f"top_k {top_k}: {p!r} has {fused[p]} entries to fuse at views_per_entry {per_entry}: using {fused[p]}"
            )
    return out


def _transfer_auto(state: _State, body: TransferRequest) -> TransferResponse:
    """``"support": "auto"``: the parts' best supports retrieved from one state of the library, fused."""
    settings = body.memory_settings()
    _check_cloud(body)
    target, tmask, depth_m = _target_inputs(state, body)
    camera = Camera.from_dict(body.camera.model_dump(), source="camera") if body.camera else None

    def work(lib_state: LibraryState) -> tuple[list[str], MemoryTransfer]:
        parts = _auto_parts(lib_state, body.parts)
        mem = state.memory(settings, lib_state)
        mt = mem.prepare_target(target, target_mask=tmask, depth=depth_m)
        return parts, mem.transfer(mt, parts, settings)

    with state.queue.model():
        lib_state, (parts, out) = _on_one_state(state, work)
    supports = {p: [SupportHitOut(**f.to_dict()) for f in out.supports(p)] for p in parts}
    # a part's skill: the one its best support binds
    binding = {p: s for p in parts if (s := lib_state.get(out.supports(p)[0].entry).skills.get(p))}
    resp = _response(body, AUTO, target, out.result, binding, depth_m if camera else None, camera)
    resp.supports = supports
    resp.warnings += _clamped(
        {p: f.candidates for p, f in out.parts.items()},
        settings.top_k,
        {p: len(f.supports) for p, f in out.parts.items()},
        settings.views_per_entry,
    )
    return resp


def _retrieve(state: _State, body: RetrieveRequest) -> RetrieveResponse:
    settings = body.memory_settings()
    target, tmask, depth_m = _target_inputs(state, body)
    seconds: dict[str, float] = {}

    def work(lib_state: LibraryState) -> dict[str, Ranking]:
        parts = _auto_parts(lib_state, body.parts)
        t0 = time.perf_counter()
        mem = state.memory(settings, lib_state)
        t1 = time.perf_counter()
        mt = mem.prepare_target(target, target_mask=tmask, depth=depth_m)
        t2 = time.perf_counter()
        rankings = {p: mem.retrieve(mt, p, settings.top_k) for p in parts}
        seconds.update(memory=round(t1 - t0, 6), target=round(t2 - t1, 6), retrieve=round(time.perf_counter() - t2, 6))
        return rankings

    with state.queue.model():
        _, rankings = _on_one_state(state, work)
    return RetrieveResponse(
        parts={
            p: RankingOut(candidates=r.candidates, hits=[RetrievedOut(**h.to_dict()) for h in r.hits])
            for p, r in rankings.items()
        },
        views=list(settings.view_set),
        warnings=_clamped({p: r.candidates for p, r in rankings.items()}, settings.top_k),
        seconds=seconds,
    )


def _public_transfer(state: _State, resp: TransferResponse) -> TransferResponse:
    """``resp`` as answered: its provenance names weights by file name (and sha256) and the
    library by its folder name; no server path in it, its warnings or its skill errors."""
    prov = dict(resp.provenance)
    if isinstance(prov.get("weights"), Mapping):
        prov["weights"] = public_weights(prov["weights"])
    resp.provenance = state.redact.json(prov)
    resp.warnings = [state.redact.path_free(w) for w in resp.warnings]
    for p in resp.parts.values():
        if p.skill_error is not None:
            p.skill_error = state.redact.message(p.skill_error)
    return resp


def _response(
    body: TransferRequest,
    support_name: str,
    target: np.ndarray,
    result: TransferResult,
    binding: Mapping[str, str],
    depth_m: np.ndarray | None,
    camera: Camera | None,
) -> TransferResponse:
    """The response of a transfer: per part its mask, presence, scores and skill; the overlay
    (a part not found says so in its legend)."""
    shape = target.shape[:2]
    parts: dict[str, PartOut] = {}
    fractions = result.foreground_fraction()
    for n, mask in result.masks.items():
        ev = result.presence.get(n)
        po = PartOut(
            fraction=fractions[n], present=result.present(n), presence=PresenceOut(**ev) if ev is not None else None
        )
        if body.mask_format == "png":
            po.mask_png = png_b64(mask.astype(np.uint8) * 255)
        else:
            po.rle = RLE(**_rle.encode(mask))
        if body.scores:
            sc = result.scores[n].astype("<f4")
            hm, mx = heatmap(sc)
            po.heatmap_png, po.score_max = png_b64(hm), mx
            po.scores = ScoreArray(shape=list(sc.shape), data=b64encode(sc.tobytes()))
        skill = binding.get(n)
        po.skill = skill
        if skill and depth_m is not None:
            try:
                out = run_skill(skill, mask, depth_m, camera, part=n)
                po.skill_output = to_jsonable(out.to_dict() if hasattr(out, "to_dict") else dict(out))
            except AffCorrsError as exc:
                po.skill_error = exc.message
        parts[n] = po

    cloud = None
    if body.cloud and depth_m is not None and camera is not None:  # the target is object 0
        found = [CloudPart(0, n, m, result.scores[n]) for n, m in result.masks.items() if result.present(n)]
        pc = part_cloud(target, depth_m, camera, found, list(result.masks))
        cloud = CloudOut(ply=b64encode(pc.to_ply()), frame_id=pc.frame_id, points=len(pc), parts=list(pc.part_names))
    return TransferResponse(
        support=support_name,
        size=[int(shape[0]), int(shape[1])],
        parts=parts,
        overlay_png=png_b64(overlay(target, result.masks, legend=True, presence=result.presence))
        if body.overlay
        else None,
        cloud=cloud,
        background_energy=float(result.background_energy),
        seconds={k: float(v) for k, v in result.seconds.items()},
        provenance=to_jsonable(result.provenance),
    )
