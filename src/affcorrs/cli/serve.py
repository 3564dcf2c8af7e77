"""``affcorrs serve``: the HTTP API and the browser UI in one process (FastAPI + uvicorn, lazily imported)."""

from __future__ import annotations

import argparse
import os
from dataclasses import fields

from ..errors import ConfigError, InputError
from ..serve.limits import Limits
from .args import add_model_args, config_from_args, resolve_backbone
from .library import add_library_arg

LOCAL_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})
TOKEN_ENV = "AFFCORRS_TOKEN"


def add_serve_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``affcorrs serve``."""
    p = sub.add_parser(
        "serve",
        help="serve the HTTP API (/v1/...) and the browser UI (/) from one process",
        description="One process holding the model: POST /v1/transfer, GET/POST/DELETE /v1/supports, "
        "GET /v1/backbones, GET /healthz, the OpenAPI spec at /openapi.json "
        "and the annotation UI at /. Binds 127.0.0.1 unless --host is given; any other "
        f"address needs a token (--token or ${TOKEN_ENV}) on every request. Answers only "
        "requests whose Host header is a loopback name, the --host address or an "
        "--allow-host name (a web page cannot reach it by DNS rebinding).",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765)")
    add_library_arg(p)
    add_model_args(p)
    p.add_argument(
        "--allow-host",
        metavar="NAME",
        action="append",
        default=[],
        help="also answer requests whose Host header is NAME (the name clients use to reach this "
        "machine, e.g. myhost.lan; repeatable). 127.0.0.1, localhost, ::1 and the --host "
        "address are always answered",
    )
    p.add_argument(
        "--token",
        metavar="T",
        help="require T (16+ characters) on every request: 'Authorization: Bearer T' "
        f"or 'X-AffCorrs-Token: T'; the UI opens at /?token=T (default ${TOKEN_ENV})",
    )
    p.add_argument("--max-request-mb", type=float, default=32.0, help="largest request body in MB (default 32)")
    p.add_argument("--max-pixels", type=int, default=16_000_000, help="largest image in pixels (default 16000000)")
    add_limit_args(p)
    p.set_defaults(func=cmd_serve)


def add_limit_args(p: argparse.ArgumentParser) -> None:
    """The load-shedding flags, one per :class:`~affcorrs.serve.limits.Limits` field (its flag,
    default and help)."""
    g = p.add_argument_group("load shedding (503 with Retry-After when busy; slow clients cut)")
    for f in fields(Limits):
        m = f.metadata
        g.add_argument(
            m["flag"],
            dest=f"limit_{f.name}",
            type=type(f.default),
            default=f.default,
            metavar=m["metavar"],
            help=f"{m['help']} (default {f.default:g})",
        )


def limits_from_args(args: argparse.Namespace) -> Limits:
    """The :class:`Limits` of the flags (ConfigError naming a bad one)."""
    return Limits(**{f.name: getattr(args, f"limit_{f.name}") for f in fields(Limits)})


def cmd_serve(args: argparse.Namespace) -> int:
    token = args.token if args.token is not None else (os.environ.get(TOKEN_ENV) or None)  # --token "" is refused
    if args.host not in LOCAL_HOSTS and not token:
        raise ConfigError(
            f"binding {args.host} exposes the service beyond this machine without a token",
            f"pass --token T (or set ${TOKEN_ENV}); clients then send 'Authorization: Bearer T'",
        )
    if not (0 < args.port < 65536):
        raise InputError(f"--port {args.port} is not a port", "give 1-65535")
    try:
        import uvicorn

        from ..serve.app import LOOPBACK_HOSTS, ServiceSettings, create_app  # imports fastapi: only `affcorrs serve`
        from ..serve.server import uvicorn_options
    except ImportError as exc:
        raise ConfigError(f"the service needs FastAPI and uvicorn ({exc})", 'pip install -e ".[serve]"') from None
    cfg = config_from_args(args)
    wildcard = args.host in ("0.0.0.0", "::", "")  # not a name clients use
    hosts = [*LOOPBACK_HOSTS]
    hosts += [h for h in ([] if wildcard else [args.host]) + list(args.allow_host) if h not in hosts]
    # ServiceSettings refuses a weak token and a malformed --allow-host (ConfigError: exit 2)
    settings = ServiceSettings(
        library=args.library,
        backbone=resolve_backbone(args.backbone, args.weights),
        weights=args.weights,
        config=cfg,
        device=args.device,
        token=token,
        allowed_hosts=tuple(hosts),
        max_request_bytes=int(args.max_request_mb * 2**20),
        max_pixels=args.max_pixels,
        limits=limits_from_args(args),
    )
    app = create_app(settings)  # also keeps token= values out of uvicorn's access log
    shown = f"[{args.host}]" if ":" in args.host else args.host
    extra = hosts[len(LOOPBACK_HOSTS) :]
    print(
        f"affcorrs serve: http://{shown}:{args.port}/ (API /v1, spec /openapi.json); answering Host "
        + ", ".join([*extra, "the loopback names"])
        + ("; clients reaching it by another name or address need --allow-host NAME" if wildcard else ""),
        flush=True,
    )
    uvicorn.run(app, host=args.host, port=args.port, log_level="info", **uvicorn_options(settings.limits))
    return 0
