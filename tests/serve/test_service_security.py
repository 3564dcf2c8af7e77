"""The service's defences: the Host allow list (DNS rebinding), the token (where it may come
from, checked before the body is read, kept out of the access log, long enough, really
passed on by ``affcorrs serve``), images refused on their header size, hostile RLE counts
and names, and hints that name the API's own fields."""

from __future__ import annotations

import base64
import json
import logging
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from affcorrs import rle
from affcorrs.errors import ConfigError
from helpers.scenes import make_scene
from helpers.server import b64png, free_port, running

TOKEN = "a-long-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
LOCAL = "http://127.0.0.1"


def _target() -> str:
    return b64png(make_scene(6, seed=1)[0])


def asgi_call(app, method: str, path: str, headers=(), body: bytes = b"", query: bytes = b""):
    """One request straight into the ASGI app (no server, no test client): ``(status, json body,
    how many times the app called receive())``."""
    import anyio

    calls = 0
    sent: list[dict] = []

    async def receive() -> dict:
        nonlocal calls
        calls += 1
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(msg: dict) -> None:
        sent.append(msg)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": query,
        "root_path": "",
        "headers": [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in headers],
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8765),
        "state": {},
    }
    anyio.run(app, scope, receive, send)
    status = next(m["status"] for m in sent if m["type"] == "http.response.start")
    data = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return status, json.loads(data), calls


# --------------------------------------------------------------------------- 1. Host allow list


@pytest.mark.parametrize(
    "host", ["127.0.0.1", "127.0.0.1:8765", "localhost", "LocalHost:80", "[::1]", "[::1]:8765", "::1"]
)
def test_loopback_hosts_are_answered(shared_service, host):
    status, body, _ = asgi_call(shared_service[0], "GET", "/healthz", headers=[("host", host)])
    assert status == 200 and body["status"] == "ok"


@pytest.mark.parametrize(
    "host",
    [
        "evil.example",
        "evil.example:8765",
        "127.0.0.1.evil.example",
        "localhost.evil.example:80",
        "[::2]:8765",
        "127.0.0.1:80x",
        "",
        "[::1",
    ],
)
def test_other_hosts_get_400_naming_the_fix(shared_service, host):
    status, body, calls = asgi_call(shared_service[0], "GET", "/v1/supports", headers=[("host", host)])
    assert status == 400 and set(body) == {"error", "hint"}, body
    assert "Host header" in body["error"] and repr(host) in body["error"]
    assert "127.0.0.1" in body["hint"] and calls == 0
    if host.startswith("evil"):
        assert "--allow-host evil.example" in body["hint"]


def test_missing_or_repeated_host_gets_400(service):
    status, body, _ = asgi_call(service[0], "GET", "/healthz")
    assert status == 400 and "no Host header" in body["error"] and body["hint"]
    status, body, _ = asgi_call(service[0], "GET", "/healthz", headers=[("host", "127.0.0.1"), ("host", "evil.x")])
    assert status == 400 and "several Host headers" in body["error"]


def test_host_checked_before_the_token(make_service):
    app, _ = make_service(token=TOKEN)
    with TestClient(app, base_url="http://evil.example") as c:
        r = c.get("/healthz", headers=AUTH)
        assert r.status_code == 400 and "evil.example" in r.json()["error"]  # a right token does not help
        assert c.get("/healthz").status_code == 400


def test_allowed_hosts_setting(make_service):
    from affcorrs.serve.app import LOOPBACK_HOSTS, ServiceSettings

    assert ServiceSettings().allowed_hosts == LOOPBACK_HOSTS == ("127.0.0.1", "localhost", "::1", "[::1]")
    app, _ = make_service(allowed_hosts=("myhost.lan", "[fd00::5]"))
    with TestClient(app, base_url="http://myhost.lan:8765") as c:
        assert c.get("/healthz").status_code == 200
    assert asgi_call(app, "GET", "/healthz", headers=[("host", "[fd00::5]:1")])[0] == 200
    assert asgi_call(app, "GET", "/healthz", headers=[("host", "127.0.0.1")])[0] == 400  # the list is the list
    for bad in ("", "a b", "x/y", "[::1", "a:b:c]", "host:port"):
        with pytest.raises(ConfigError, match="allowed host"):
            ServiceSettings(allowed_hosts=(bad,))
    with pytest.raises(ConfigError, match="tuple of host names"):
        ServiceSettings(allowed_hosts="localhost")


@pytest.mark.slow
def test_real_server_refuses_a_rebinding_page(service):
    import httpx

    with running(service[0]) as url:
        assert httpx.get(f"{url}/healthz", timeout=10).status_code == 200
        r = httpx.get(f"{url}/v1/supports", headers={"Host": "attacker.example:8765"}, timeout=10)
        assert r.status_code == 400 and "attacker.example" in r.json()["error"]
        r = httpx.post(
            f"{url}/v1/supports",
            headers={"Host": "attacker.example"},
            timeout=10,
            json={"name": "x", "image": "", "parts": {}},
        )
        assert r.status_code == 400 and "Host header" in r.json()["error"]
    assert service[1].get("mug") and "x" not in service[1]


# --------------------------------------------------------------------------- the CLI: --allow-host, --token


def test_serve_allow_host_and_bound_host(serve_main):
    rc, call = serve_main("--allow-host", "myhost.lan", "--allow-host", "other.lan")
    assert rc == 0 and call["host"] == "127.0.0.1"
    app = call["app"]
    for base, status in [
        ("http://127.0.0.1:8765", 200),
        ("http://localhost:8765", 200),
        ("http://[::1]:8765", 200),
        ("http://myhost.lan:8765", 200),
        ("http://other.lan", 200),
        ("http://evil.lan:8765", 400),
    ]:
        with TestClient(app, base_url=base) as c:
            assert c.get("/healthz").status_code == status, base
    rc, call = serve_main("--host", "192.168.7.9", "--token", TOKEN)
    assert rc == 0
    assert asgi_call(call["app"], "GET", "/healthz", headers=[("host", "192.168.7.9:8765"), *AUTH.items()])[0] == 200
    assert asgi_call(call["app"], "GET", "/healthz", headers=[("host", "192.168.7.10"), *AUTH.items()])[0] == 400
    rc, call = serve_main("--host", "0.0.0.0", "--token", TOKEN)  # a wildcard is no Host name
    assert rc == 0 and asgi_call(call["app"], "GET", "/healthz", headers=[("host", "0.0.0.0"), *AUTH.items()])[0] == 400


def test_serve_passes_the_token_on(serve_main):
    rc, call = serve_main("--token", TOKEN)
    assert rc == 0
    with TestClient(call["app"], base_url=LOCAL) as c:
        r = c.get("/healthz")
        assert r.status_code == 401 and "token" in r.json()["error"]
        assert c.get("/healthz", headers=AUTH).status_code == 200


def test_serve_takes_the_token_from_the_environment(serve_main, monkeypatch):
    monkeypatch.setenv("AFFCORRS_TOKEN", TOKEN)
    rc, call = serve_main()
    assert rc == 0
    assert asgi_call(call["app"], "GET", "/healthz", headers=[("host", "127.0.0.1")])[0] == 401


@pytest.mark.parametrize("token", ["short", "s3cret", "x" * 15, " " * 20, "", "sixteen chars ok"])
def test_serve_refuses_a_weak_token(serve_main, capsys, token):
    rc, call = serve_main("--token", token)
    assert rc == 2 and call is None
    err = capsys.readouterr().err.splitlines()
    i = next(i for i, line in enumerate(err) if line.startswith("affcorrs: error:"))
    assert err[i].startswith("affcorrs: error: the token ") and err[i + 1].startswith("  fix:")


# --------------------------------------------------------------------------- 2. the token


def test_weak_tokens_raise_config_error(tmp_path, tiny_model):
    from affcorrs.serve.app import ServiceSettings, create_app

    for bad, match in [
        ("short", "shorter than 16"),
        ("x" * 15, "shorter than 16"),
        (" " * 16, "blank"),
        ("\t\n" * 10, "blank"),
        ("0123456789abcdef\n", "spaces, control"),
        ("0123456789abcdéf", "non-ASCII"),
        ("", "blank"),
    ]:
        with pytest.raises(ConfigError, match=match):
            ServiceSettings(token=bad)
    assert ServiceSettings(token="x" * 16).token == "x" * 16
    settings = ServiceSettings(library=tmp_path / "lib", model=tiny_model, token=TOKEN)
    settings.token = "s3cret"  # changed after construction: create_app checks again
    with pytest.raises(ConfigError, match="shorter than 16"):
        create_app(settings)


def test_query_token_is_only_the_ui_link(make_service):
    app, lib = make_service(token=TOKEN)
    with TestClient(app, base_url=LOCAL) as c:
        for path in ("/v1/supports", "/healthz", "/openapi.json", "/static/app.js", "/v1/supports/mug"):
            r = c.get(f"{path}?token={TOKEN}")
            assert r.status_code == 401 and r.json()["hint"], path  # not a credential there
        assert c.get("/?token=wrong").status_code == 401
        assert c.get(f"/?token={TOKEN}&token={TOKEN}", follow_redirects=False).status_code == 401
        assert c.post(f"/?token={TOKEN}").status_code == 401
        assert not c.cookies
        r = c.get(f"/?lang=en&token={TOKEN}&a=b%20c", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/?lang=en&a=b+c"
        assert TOKEN not in r.headers["location"]
        cookie = r.headers["set-cookie"].lower()
        assert cookie.startswith(f"affcorrs_token={TOKEN}".lower()) and "httponly" in cookie
        assert "samesite=strict" in cookie and "path=/" in cookie
        assert c.get("/").status_code == 200 and c.get("/v1/supports").status_code == 200  # the cookie
        assert c.get("/static/app.js").status_code == 200
    with TestClient(app, base_url=LOCAL, cookies={"affcorrs_token": "wrong"}) as c:
        assert c.get("/v1/supports").status_code == 401
    assert lib.get("mug")


def test_post_and_delete_need_the_token(make_service):
    app, lib = make_service(token=TOKEN)
    img, parts = make_scene(3)
    body = {"name": "mug2", "image": b64png(img), "parts": {"grasp": b64png(parts["grasp"])}}
    with TestClient(app, base_url=LOCAL) as c:
        for r in (
            c.post("/v1/supports", json=body),
            c.delete("/v1/supports/mug"),
            c.post("/v1/transfer", json={"support": "mug", "target": _target()}),
            c.post("/v1/supports", json=body, headers={"Authorization": "Bearer wrong-token-0123456789"}),
            c.delete("/v1/supports/mug", headers={"X-AffCorrs-Token": TOKEN[:-1]}),
            c.delete(f"/v1/supports/mug?token={TOKEN}"),
        ):
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", r.text
        assert "mug" in lib and "mug2" not in lib
        assert c.post("/v1/supports", json=body, headers=AUTH).status_code == 201
        assert c.delete("/v1/supports/mug", headers={"X-AffCorrs-Token": TOKEN}).json() == {"removed": "mug"}
        assert c.post("/v1/transfer", headers=AUTH, json={"support": "mug2", "target": _target()}).status_code == 200
    assert "mug" not in lib and "mug2" in lib


def test_token_checked_before_the_body_is_read(make_service):
    app, _ = make_service(token=TOKEN)
    body = json.dumps({"support": "mug", "target": "x"}).encode()
    host = ("host", "127.0.0.1")
    ctype = ("content-type", "application/json")
    status, err, calls = asgi_call(app, "POST", "/v1/transfer", [host, ctype, ("content-length", str(len(body)))], body)
    assert status == 401 and "token" in err["error"] and calls == 0
    # a body over max_request_bytes (2 MB here): refused for the token, not read for its size
    status, err, calls = asgi_call(app, "POST", "/v1/transfer", [host, ctype, ("content-length", "30000000")])
    assert status == 401 and calls == 0
    status, err, calls = asgi_call(app, "POST", "/v1/transfer", [host, ctype], body)  # no Content-Length
    assert status == 401 and calls == 0
    # with the token the body is read (and checked)
    status, err, calls = asgi_call(app, "POST", "/v1/transfer", [host, ctype, *AUTH.items()], body)
    assert status == 400 and "target image is not valid base64" in err["error"] and calls >= 1
    status, err, _ = asgi_call(
        app, "POST", "/v1/transfer", [host, ctype, *AUTH.items(), ("content-length", "30000000")]
    )
    assert status == 413
    with TestClient(app, base_url=LOCAL) as c:
        r = c.post("/v1/transfer", content=b"{" + b" " * 2_100_000 + b"}", headers={"content-type": "application/json"})
        assert r.status_code == 401


@pytest.mark.slow
def test_access_log_never_shows_the_token(make_service):
    """A real uvicorn server with its access log on: the token in a URL is redacted."""
    import httpx
    import uvicorn

    app, _ = make_service(token=TOKEN)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="info", access_log=True))
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    access = logging.getLogger("uvicorn.access")
    keep = Keep(level=logging.INFO)
    access.addHandler(keep)  # after uvicorn.Config (its logging setup replaces the logger's handlers)
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    try:
        deadline = time.time() + 30
        while not server.started and time.time() < deadline:
            time.sleep(0.02)
        assert server.started
        url = f"http://127.0.0.1:{port}"
        statuses = [
            httpx.get(f"{url}/?token={TOKEN}&lang=en", follow_redirects=True, timeout=10).status_code,
            # (the UI link: 303, then /?lang=en with the cookie) and, each without a cookie:
            httpx.get(f"{url}/v1/supports?token={TOKEN}", timeout=10).status_code,
            httpx.get(f"{url}/v1/supports?x=1&TOKEN={TOKEN}", timeout=10).status_code,
            httpx.get(f"{url}/v1/supports?%74oken={TOKEN}&y=2", timeout=10).status_code,
            httpx.get(f"{url}/healthz?affcorrs_token={TOKEN}", headers=AUTH, timeout=10).status_code,
        ]
        deadline = time.time() + 5
        while len(records) < 6 and time.time() < deadline:
            time.sleep(0.02)
    finally:
        server.should_exit = True
        t.join(timeout=10)
        access.removeHandler(keep)
    assert statuses == [200, 401, 401, 401, 200]
    lines = [r.getMessage() for r in records]
    assert len(lines) >= 6, lines
    assert not [line for line in lines if TOKEN in line], lines
    assert sum("=[redacted]" in line for line in lines) == 5, lines
    assert any("lang=en" in line and " 303" in line for line in lines), lines  # the rest of the line is kept


def test_redaction_filter_on_records():
    from affcorrs.serve.app import RedactTokens, redact_tokens

    assert redact_tokens("/?token=abc&x=1") == "/?token=[redacted]&x=1"
    assert redact_tokens("/a?x=token=1&Token=abc") == "/a?x=token=1&Token=[redacted]"
    assert redact_tokens('"GET /?tok%65n=abc HTTP/1.1" 303') == '"GET /?tok%65n=[redacted] HTTP/1.1" 303'
    assert redact_tokens("/v1/supports?mytoken=abc") == "/v1/supports?mytoken=abc"
    rec = logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5", "GET", "/?token=abc", "1.1", 303),
        None,
    )
    assert RedactTokens().filter(rec) and "abc" not in rec.getMessage() and rec.args[4] == 303


# --------------------------------------------------------------------------- 3. images: the header size first


@pytest.fixture(scope="module")
def huge_png(huge_png_bytes) -> str:
    """A 20000 x 20000 PNG (400 M pixels) of a few tens of kB, base64."""
    assert len(huge_png_bytes) < 200_000
    return base64.b64encode(huge_png_bytes).decode()


@pytest.mark.slow
@pytest.mark.parametrize("where", ["target", "target_mask", "depth", "support image", "support part", "library image"])
def test_huge_image_is_too_large_not_unreadable(shared_client, huge_png, where):
    img, parts = make_scene(0)
    body = {"support": "mug", "target": _target()}
    path = "/v1/transfer"
    if where == "target":
        body["target"] = huge_png
    elif where == "target_mask":
        body["target_mask"] = huge_png
    elif where == "depth":
        body["depth"] = huge_png
    elif where == "support image":
        body["support"] = {"image": huge_png, "parts": {"grasp": b64png(parts["grasp"])}}
    elif where == "support part":
        body["support"] = {"image": b64png(img), "parts": {"grasp": huge_png}}
    else:
        path, body = "/v1/supports", {"name": "huge", "image": huge_png, "parts": {"grasp": b64png(parts["grasp"])}}
    t0 = time.perf_counter()
    r = shared_client.post(path, json=body)
    dt = time.perf_counter() - t0
    assert r.status_code == 400, r.text
    err = r.json()["error"]
    assert ("over the limit" in err or "too large" in err) and "not a readable image" not in err, err
    assert "200,000" in err and dt < 3.0  # refused on the header: nothing decoded
    assert shared_client.get("/healthz").status_code == 200


# --------------------------------------------------------------------------- 4. RLE counts


@pytest.mark.parametrize(
    "counts,statuses",
    [
        ([12288, 2**62, 2**62, 2**62, 2**62], (400,)),
        ([10**30], (400, 422)),
        ([-5, 12293], (400,)),
        ([2**64, -(2**64) + 12288], (400, 422)),
    ],
)
@pytest.mark.parametrize("where", ["target mask", "part mask 'grasp'"])
def test_hostile_rle_counts_are_400(shared_client, counts, statuses, where):
    img, _ = make_scene(0)
    m = {"size": [96, 128], "counts": counts}
    body = (
        {"support": "mug", "target": _target(), "target_mask": m}
        if where == "target mask"
        else {"support": {"image": b64png(img), "parts": {"grasp": m}}, "target": _target()}
    )
    r = shared_client.post("/v1/transfer", json=body)
    assert r.status_code in statuses, r.text
    err = r.json()["error"]
    if r.status_code == 400:
        assert err.startswith(f"{where}: RLE count"), err  # names the input and the RLE
    else:
        assert err.startswith("invalid request")
    assert shared_client.get("/healthz").json()["status"] == "ok"


def test_rle_decoded_under_the_services_pixel_limit(client, monkeypatch):
    seen = []
    real = rle.decode

    def spy(m, *a, **k):
        seen.append(k.get("max_pixels", a[0] if a else None))
        return real(m, *a, **k)

    monkeypatch.setattr(rle, "decode", spy)
    mask = np.zeros((96, 128), bool)
    mask[20:80, 10:120] = True
    r = client.post(
        "/v1/transfer", json={"support": "mug", "target": _target(), "target_mask": rle.encode(mask), "overlay": False}
    )
    assert r.status_code == 200, r.text
    assert seen == [200_000]


def test_rle_size_list_is_not_echoed_whole(client):
    r = client.post(
        "/v1/transfer",
        json={"support": "mug", "target": _target(), "target_mask": {"size": [1] * 10_000, "counts": [1]}},
    )
    assert r.status_code == 400 and "a list of 10000 numbers" in r.json()["error"]
    assert len(r.json()["error"]) < 200


# --------------------------------------------------------------------------- 5. hints name the API's fields


def test_empty_foreground_hint_names_the_api_field(client):
    mask = np.zeros((96, 128), bool)
    mask[0, 0] = True  # one pixel: no patch
    r = client.post("/v1/transfer", json={"support": "mug", "target": _target(), "target_mask": rle.encode(mask)})
    assert r.status_code == 400 and "covers no patch" in r.json()["error"]
    assert "target_mask in the API" in r.json()["hint"] and "--target-mask" in r.json()["hint"]


# --------------------------------------------------------------------------- names


@pytest.mark.parametrize("name", ["evil\n", "mug\n", "../x", "/abs", "a/b", "", "x" * 65, ".hidden", "é"])
def test_bad_support_names_are_400(shared_client, shared_service, name):
    img, parts = make_scene(0)
    r = shared_client.post(
        "/v1/supports", json={"name": name, "image": b64png(img), "parts": {"grasp": b64png(parts["grasp"])}}
    )
    assert r.status_code == 400 and "support name" in r.json()["error"], r.text
    assert [e.name for e in shared_service[1].entries()] == ["mug"]


@pytest.mark.parametrize("part", ["grasp\n", "../x", "/abs", "overlay", ""])
def test_bad_part_names_are_400(shared_client, part):
    img, parts = make_scene(0)
    r = shared_client.post(
        "/v1/supports", json={"name": "ok", "image": b64png(img), "parts": {part: b64png(parts["grasp"])}}
    )
    assert r.status_code == 400 and "part name" in r.json()["error"], r.text
    r = shared_client.post(
        "/v1/transfer",
        json={"support": {"image": b64png(img), "parts": {part: b64png(parts["grasp"])}}, "target": _target()},
    )
    assert r.status_code == 400 and "part name" in r.json()["error"], r.text


LONG = "n" * 5000


@pytest.mark.parametrize(
    "method,path,body",
    [
        ("GET", f"/v1/supports/{LONG}", None),
        ("GET", f"/v1/supports/{LONG}/thumbnail", None),
        ("DELETE", f"/v1/supports/{LONG}", None),
        ("POST", "/v1/supports", "name"),
        ("POST", "/v1/supports", "part"),
        ("POST", "/v1/supports", "skill"),
        ("POST", "/v1/transfer", "support"),
        ("POST", "/v1/transfer", "inline part"),
        ("POST", "/v1/transfer", "auto part"),
        ("POST", "/v1/retrieve", "auto part"),
        ("POST", "/v1/transfer", "field"),
    ],
)
def test_a_5000_character_name_gets_a_short_4xx(shared_client, method, path, body):
    img, parts = make_scene(0)
    grasp = b64png(parts["grasp"])
    bodies = {
        "name": {"name": LONG, "image": b64png(img), "parts": {"grasp": grasp}},
        "part": {"name": "ok", "image": b64png(img), "parts": {LONG: grasp}},
        "skill": {"name": "ok", "image": b64png(img), "parts": {"grasp": grasp}, "skills": {"grasp": LONG}},
        "support": {"support": LONG, "target": _target()},
        "inline part": {"support": {"image": b64png(img), "parts": {LONG: grasp}}, "target": _target()},
        "auto part": {"support": "auto", "target": _target(), "parts": [LONG]},
        "field": {"support": "mug", "target": _target(), LONG: 1},
    }
    if path == "/v1/retrieve":
        bodies["auto part"] = {"target": _target(), "parts": [LONG]}
    r = shared_client.request(method, path, json=bodies[body] if body else None)
    assert 400 <= r.status_code < 500 and len(r.content) < 1000, (r.status_code, r.content[:300])
    assert "..." in r.text and LONG[:200] not in r.text


def _strings(value, where=""):
    """Every string (and key) of a JSON value, with where it is."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield f"{where}.{k}", str(k)
            yield from _strings(v, f"{where}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _strings(v, f"{where}[{i}]")
    elif isinstance(value, str):
        yield where, value


def test_no_answer_holds_a_server_path(client, service, tiny_vit_file, tmp_path):
    from affcorrs.backbones.weights import sha256_file

    lib = service[1]
    target = _target()
    answers = {
        "transfer": client.post("/v1/transfer", json={"support": "mug", "target": target, "overlay": False}),
        "auto": client.post("/v1/transfer", json={"support": "auto", "target": target, "overlay": False}),
        "retrieve": client.post("/v1/retrieve", json={"target": target}),
        "healthz": client.get("/healthz"),
        "backbones": client.get("/v1/backbones"),
        "supports": client.get("/v1/supports"),
        "support": client.get("/v1/supports/mug"),
        "404": client.get("/v1/supports/nope"),
        "400": client.post("/v1/transfer", json={"support": "../x", "target": target}),
        "422": client.post("/v1/transfer", json={"support": "mug"}),
    }
    secret = {str(tmp_path), str(tmp_path.resolve()), str(lib.root), str(tiny_vit_file), str(tiny_vit_file.parent)}
    for name, r in answers.items():
        assert r.status_code < 500, name
        for where, s in _strings(r.json()):
            assert not any(p in s for p in secret), (name, where, s)
    assert answers["404"].json()["error"] == "no support 'nope' in the library lib"
    w = {"source": "file", "name": tiny_vit_file.name, "sha256": sha256_file(tiny_vit_file), "pretrained": True}
    assert answers["healthz"].json()["weights"] == w and answers["healthz"].json()["library"] == "lib"
    for kind in ("transfer", "auto"):
        prov = answers[kind].json()["provenance"]
        assert prov["weights"] == w and prov["weights_description"].startswith(f"{tiny_vit_file.name} (sha256 ")
    assert answers["auto"].json()["provenance"]["memory"]["library"]["library"] == "lib"
