"""The server's own limits (:mod:`affcorrs.serve.server`): a deadline for each request head,
the connection cap, the body deadline, on real sockets against uvicorn; and a slowloris
against a real ``affcorrs serve`` process."""

from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import time

import httpx
import pytest

from affcorrs.serve.limits import Limits
from affcorrs.serve.server import uvicorn_options
from helpers.server import free_port, running

HEAD = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
SLOW_BODY_HEAD = (
    b"POST /v1/supports HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: 500\r\n\r\n"
)


def _connect(url: str) -> socket.socket:
    host, port = url.rsplit("/", 1)[-1].split(":")
    return socket.create_connection((host, int(port)), timeout=5)


def trickle(socks: list[socket.socket], payload: bytes, every: float, within: float) -> dict[int, bytes]:
    """Send ``payload`` one byte per socket every ``every`` seconds until the server closes each
    socket; ``{index: what the server sent}``. Fails if one is still open after ``within`` s."""
    sent = [0] * len(socks)
    got: dict[int, bytes] = {}
    open_ = set(range(len(socks)))
    deadline = time.monotonic() + within
    next_send = 0.0
    while open_:
        assert time.monotonic() < deadline, f"{len(open_)} of {len(socks)} connections still open after {within} s"
        if time.monotonic() >= next_send:
            for i in list(open_):
                if sent[i] < len(payload):
                    try:
                        socks[i].send(payload[sent[i] : sent[i] + 1])
                        sent[i] += 1
                    except OSError:  # reset: closed
                        open_.discard(i)
            next_send = time.monotonic() + every
        readable, _, _ = select.select([socks[i] for i in open_], [], [], 0.05)
        for s in readable:
            i = socks.index(s)
            try:
                chunk = s.recv(65536)
            except OSError:
                chunk = b""
            if chunk:
                got[i] = got.get(i, b"") + chunk
            else:
                open_.discard(i)
    for s in socks:
        s.close()
    return got


#: the head and body deadlines of the guarded app, seconds (short: the tests wait them out)
DEADLINE = 0.5


def _status(data: bytes) -> int | None:
    return int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/1.1 ") else None


@pytest.fixture()
def guarded(make_service, request):
    """A served app under ``Limits(header_timeout=d, body_timeout=d, max_connections=3)``: its URL
    (``d``: the fixture's indirect parameter, else :data:`DEADLINE`)."""
    d = getattr(request, "param", DEADLINE)
    lim = Limits(header_timeout=d, body_timeout=d, max_connections=3)
    app, _ = make_service(limits=lim)
    with running(app, **uvicorn_options(lim)) as url:
        yield url


@pytest.mark.slow
@pytest.mark.parametrize("guarded", [1.0], indirect=True)  # the cap is asked while all five are open
def test_a_slow_head_is_cut_and_the_cap_holds_meanwhile(guarded):
    t0 = time.monotonic()  # before the first connection: its deadline runs from its accept
    slow = [_connect(guarded) for _ in range(5)]
    slow[0].send(b"G")  # every connection is open before the cap is asked
    time.sleep(0.2)
    r = httpx.get(f"{guarded}/healthz", timeout=5)
    assert r.status_code == 503  # 6 open, 3 served at once
    got = trickle(slow, HEAD, every=0.2, within=4)
    assert 0.9 < time.monotonic() - t0 < 3
    assert all(_status(d) == 408 for d in got.values()) and got, got
    assert b"did not arrive within 1 s" in next(iter(got.values()))
    assert httpx.get(f"{guarded}/healthz", timeout=5).status_code == 200  # the slow ones are gone


@pytest.mark.slow
def test_an_idle_connection_is_closed(guarded):
    s = _connect(guarded)
    t0 = time.monotonic()
    got = trickle([s], b"", every=1, within=4)
    assert 0.8 * DEADLINE < time.monotonic() - t0 < DEADLINE + 2 and _status(got.get(0, b"HTTP/1.1 408 ")) == 408


@pytest.mark.slow
def test_the_head_deadline_is_per_request_on_a_kept_alive_connection(guarded):
    with httpx.Client(base_url=guarded, timeout=5) as c:  # one connection, kept alive
        for _ in range(4):
            assert c.get("/healthz").status_code == 200
            time.sleep(0.4 * DEADLINE)  # 1.6 deadlines in all: more than one head deadline
    s = _connect(guarded)
    s.sendall(HEAD + HEAD)  # pipelined: both answered
    s.settimeout(2)
    data = b""
    while data.count(b"HTTP/1.1 200") < 2:
        data += s.recv(65536)
    got = trickle([s], HEAD, every=0.1, within=4)  # then a slow head: cut
    rest = got[0]  # the second answer's end, then the 408
    assert (data + rest).count(b"HTTP/1.1 200") == 2 and rest.count(b"HTTP/1.1 408 ") == 1, got


@pytest.mark.slow
def test_a_slow_body_is_408_and_closed(guarded):
    s = _connect(guarded)
    s.sendall(SLOW_BODY_HEAD)
    t0 = time.monotonic()
    got = trickle([s], b'{"name": "' + b"x" * 480, every=0.1, within=4)
    assert 0.8 * DEADLINE < time.monotonic() - t0 < DEADLINE + 2
    assert _status(got[0]) == 408 and f"the request body did not arrive within {DEADLINE:g} s".encode() in got[0], got


@pytest.mark.slow
def test_slowloris_against_affcorrs_serve(tmp_path):
    """50 connections sending a byte a second against ``affcorrs serve --max-connections 20``."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    cmd = [
        sys.executable, "-m", "affcorrs.cli", "serve", "--port", str(port), "--library", str(tmp_path / "lib"),
        "--backbone", "dino_vits8", "--weights", "random",
        "--max-connections", "20", "--header-timeout", "3", "--body-timeout", "3",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ})
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, proc.stdout.read().decode(errors="replace")[-2000:]
            assert time.monotonic() < deadline, "affcorrs serve did not start"
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        slow = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(50)]
        for s in slow:
            s.send(b"G")
        time.sleep(0.3)
        r = httpx.get(f"{url}/healthz", timeout=5)
        assert r.status_code == 503  # over the cap
        t0 = time.monotonic()
        got = trickle(slow, HEAD[1:], every=1.0, within=8)
        assert time.monotonic() - t0 < 6 and all(_status(d) == 408 for d in got.values())
        assert httpx.get(f"{url}/healthz", timeout=5).status_code == 200
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(SLOW_BODY_HEAD)
        got = trickle([s], b"x" * 500, every=1.0, within=8)
        assert _status(got[0]) == 408
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
