"""The service under load (:mod:`affcorrs.serve.work` in the app): a bounded line for the
model with 503 and Retry-After, a time limit, reads that never wait behind transfers, and the
body deadline."""

from __future__ import annotations

import threading
import time

import anyio
import httpx
import pytest

from affcorrs.serve.limits import Limits
from helpers.scenes import make_scene
from helpers.server import b64png, running

READS = (
    "/v1/supports",
    "/v1/supports/mug",
    "/v1/supports/mug/image",
    "/v1/supports/mug/thumbnail?size=32",
    "/v1/supports/mug/parts/grasp",
    "/v1/backbones",
    "/healthz",
)


@pytest.fixture()
def held_model(tiny_model, monkeypatch):
    """``(inside, gate)``: every transfer of the model sets ``inside`` and waits for ``gate``."""
    inside, gate = threading.Event(), threading.Event()
    real = tiny_model.transfer

    def held(*a, **k):
        inside.set()
        assert gate.wait(30), "the test never released the model"
        return real(*a, **k)

    monkeypatch.setattr(tiny_model, "transfer", held)
    yield inside, gate
    gate.set()


def _post_in_thread(url: str, body: dict, out: dict, key: str) -> threading.Thread:
    t = threading.Thread(target=lambda: out.update({key: httpx.post(f"{url}/v1/transfer", json=body, timeout=60)}))
    t.start()
    return t


def _until(cond, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


@pytest.mark.slow
def test_reads_answer_and_the_full_line_sheds_while_the_model_is_busy(make_service, held_model):
    inside, gate = held_model
    app, _ = make_service(limits=Limits(max_queue=1, request_timeout=30))
    body = {"support": "mug", "target": b64png(make_scene(6, seed=1)[0]), "overlay": False}
    out: dict = {}
    with running(app) as url:
        running_one = _post_in_thread(url, body, out, "running")
        assert inside.wait(30)
        queued = _post_in_thread(url, body, out, "queued")
        _until(lambda: httpx.get(f"{url}/healthz", timeout=5).json()["queued"] == 1)
        for path in READS:
            t0 = time.perf_counter()
            r = httpx.get(url + path, timeout=5)
            assert r.status_code == 200 and time.perf_counter() - t0 < 0.5, (path, r.status_code)
        h = httpx.get(f"{url}/healthz", timeout=5).json()
        assert (h["busy"], h["queued"], h["max_queue"]) == (2, 1, 1)
        t0 = time.perf_counter()
        r = httpx.post(f"{url}/v1/transfer", json=body, timeout=10)
        assert r.status_code == 503 and time.perf_counter() - t0 < 0.5
        assert set(r.json()) == {"error", "hint"} and r.json()["error"].startswith("the service is busy")
        assert int(r.headers["retry-after"]) >= 1
        r = httpx.post(f"{url}/v1/retrieve", json={"target": body["target"]}, timeout=10)
        assert r.status_code == 503  # retrieval is model work too
        gate.set()
        running_one.join(60)
        queued.join(60)
        assert out["running"].status_code == 200 and out["queued"].status_code == 200
        h = httpx.get(f"{url}/healthz", timeout=5).json()
        assert (h["busy"], h["queued"]) == (0, 0)


@pytest.mark.slow
def test_a_request_that_cannot_start_in_time_is_503_and_the_model_is_free_after(make_service, held_model):
    inside, gate = held_model
    app, _ = make_service(limits=Limits(max_queue=2, request_timeout=0.5))
    body = {"support": "mug", "target": b64png(make_scene(6, seed=1)[0]), "overlay": False}
    out: dict = {}
    with running(app) as url:
        first = _post_in_thread(url, body, out, "first")
        assert inside.wait(30)
        t0 = time.perf_counter()
        r = httpx.post(f"{url}/v1/transfer", json=body, timeout=30)
        waited = time.perf_counter() - t0
        assert r.status_code == 503 and 0.5 <= waited < 5
        assert r.json()["error"] == "the request waited 0.5 s for the model without starting"
        assert "--request-timeout" in r.json()["hint"] and int(r.headers["retry-after"]) >= 1
        gate.set()
        first.join(60)
        assert out["first"].status_code == 200
        t0 = time.perf_counter()
        r = httpx.post(f"{url}/v1/transfer", json=body, timeout=30)
        assert r.status_code == 200  # nobody was left holding the model
        assert httpx.get(f"{url}/healthz", timeout=5).json()["busy"] == 0


def _asgi(app, receive_chunks, timeout_headers=()):
    """One POST straight into the ASGI app whose body arrives as ``receive_chunks``: a list of
    (seconds to wait, bytes, more_body); ``(status, headers, body, seconds)``."""
    sent: list[dict] = []
    chunks = list(receive_chunks)

    async def receive() -> dict:
        if not chunks:
            await anyio.sleep(60)
        wait, data, more = chunks.pop(0)
        await anyio.sleep(wait)
        return {"type": "http.request", "body": data, "more_body": more}

    async def send(msg: dict) -> None:
        sent.append(msg)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/v1/supports",
        "raw_path": b"/v1/supports",
        "query_string": b"",
        "root_path": "",
        "headers": [(b"host", b"127.0.0.1"), (b"content-type", b"application/json"), *timeout_headers],
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8765),
        "state": {},
    }
    t0 = time.perf_counter()
    anyio.run(app, scope, receive, send)
    start = next(m for m in sent if m["type"] == "http.response.start")
    data = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return start["status"], dict(start["headers"]), data, time.perf_counter() - t0


@pytest.mark.slow
def test_a_body_that_does_not_arrive_in_time_is_408_and_closes(make_service):
    app, lib = make_service(limits=Limits(body_timeout=0.3))
    status, headers, data, took = _asgi(app, [(0, b'{"name": ', True), (0.2, b'"x"', True), (0.2, b"", True)])
    assert status == 408 and headers[b"connection"] == b"close" and took < 2
    assert b"did not arrive within 0.3 s" in data and b"--body-timeout" in data
    assert [e.name for e in lib.entries()] == ["mug"]
    status, _, data, _ = _asgi(app, [(0, b'{"name": ', True), (0.1, b'"x"}', False)])  # in time: read, then 422
    assert status == 422 and b"invalid request" in data
