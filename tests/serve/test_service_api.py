"""The HTTP API through FastAPI's test client: every endpoint and its errors."""

from __future__ import annotations

import base64
import threading
import time

import numpy as np
import pytest

from affcorrs import rle
from affcorrs.library import prepare_library_support
from helpers.library import camera_dict
from helpers.scenes import make_scene
from helpers.server import b64png, running, unpng


def test_health_backbones_openapi(client, tiny_model):
    h = client.get("/healthz").json()
    assert h["status"] == "ok" and h["backbone"] == tiny_model.backbone_name
    assert h["precision"] == tiny_model.precision.used == "fp32"
    assert h["runtime"] == tiny_model.runtime.used == "torch"
    b = client.get("/v1/backbones").json()
    assert [x["name"] for x in b if x["loaded"]] == [tiny_model.backbone_name]
    assert "vgg16_hed" in {x["name"] for x in b}
    spec = client.get("/openapi.json").json()
    assert {"/v1/transfer", "/v1/supports", "/v1/supports/{name}", "/v1/backbones", "/healthz"} <= set(spec["paths"])
    assert 'id="support-canvas"' in client.get("/").text


def test_supports_crud(client):
    img, parts = make_scene(3)
    body = {
        "name": "mug2",
        "image": b64png(img),
        "parts": {"grasp": b64png(parts["grasp"]), "body": rle.encode(parts["body"])},
        "class": "mug",
        "skills": {"body": "contain"},
        "camera": camera_dict(),
        "notes": "n",
    }
    r = client.post("/v1/supports", json=body)
    assert r.status_code == 201, r.text
    assert r.json()["parts"] == {"grasp": "grasp", "body": "contain"} and r.json()["class"] == "mug"
    assert client.post("/v1/supports", json=body).status_code == 409
    assert sorted(s["name"] for s in client.get("/v1/supports").json()["supports"]) == ["mug", "mug2"]
    assert client.get("/v1/supports/mug2").json()["has_camera"] is True
    assert np.array_equal(unpng(base64.b64encode(client.get("/v1/supports/mug2/image").content).decode()), img)
    part = client.get("/v1/supports/mug2/parts/body")
    assert part.headers["content-type"] == "image/png"
    assert np.array_equal(unpng(base64.b64encode(part.content).decode()) > 127, parts["body"])
    assert client.delete("/v1/supports/mug2").json() == {"removed": "mug2"}
    r = client.get("/v1/supports/mug2")
    assert r.status_code == 404 and r.json()["error"].startswith("no support 'mug2'")
    assert client.delete("/v1/supports/mug2").status_code == 404


@pytest.mark.parametrize(
    "change,status,message",
    [
        ({"name": "../x"}, 400, "support name '../x' is not valid"),
        ({"image": "not base64!"}, 400, "support image is not valid base64"),
        ({"image": base64.b64encode(b"hello").decode()}, 400, "support image is not a readable image"),
        ({"parts": {"overlay": "x"}}, 400, "part name 'overlay' is not valid"),
        ({"parts": {"grasp": b64png(np.ones((10, 40), bool))}}, 400, "part mask 'grasp'"),
        ({"parts": {"grasp": {"size": [5, 5], "counts": [25]}}}, 400, "RLE size is [5, 5], the image is [96, 128]"),
        ({"skills": {"grasp": "poke"}}, 400, "unknown skill 'poke'"),
        ({"image": b64png(np.zeros((600, 600, 3), np.uint8))}, 400, "over the limit of 200,000"),
        ({"name": 5}, 422, "invalid request: name"),
        ({"colour": "red"}, 422, "invalid request: colour"),
    ],
)
def test_add_support_errors(shared_client, change, status, message):
    img, parts = make_scene(0)
    body = {"name": "m", "image": b64png(img), "parts": {"grasp": b64png(parts["grasp"])}, **change}
    r = shared_client.post("/v1/supports", json=body)
    assert r.status_code == status, r.text
    assert message in r.json()["error"]
    assert shared_client.get("/v1/supports").json()["supports"][0]["name"] == "mug"


def test_transfer_by_name_matches_the_python_api(client, service, tiny_model):
    target, _ = make_scene(6, seed=1)
    r = client.post("/v1/transfer", json={"support": "mug", "target": b64png(target), "scores": True})
    assert r.status_code == 200, r.text
    out = r.json()
    support, _ = prepare_library_support(service[1], tiny_model, "mug")
    ref = tiny_model.transfer(support, target)
    assert set(out["parts"]) == {"grasp", "body"} and out["size"] == [96, 128]
    for n, p in out["parts"].items():
        assert np.array_equal(unpng(p["mask_png"]) > 127, ref.masks[n])
        s = np.frombuffer(base64.b64decode(p["scores"]["data"]), "<f4").reshape(p["scores"]["shape"])
        assert np.array_equal(s, ref.scores[n]) and p["score_max"] == pytest.approx(float(ref.scores[n].max()))
        assert unpng(p["heatmap_png"]).shape == (96, 128, 3)
    ov = unpng(out["overlay_png"])
    assert ov.shape[0] == 96 and ov.shape[1] > 128  # the target, its legend panel to the right
    assert out["parts"]["grasp"]["skill"] == "grasp" and out["parts"]["grasp"]["skill_output"] is None
    assert out["provenance"]["precision"] == tiny_model.provenance()["precision"]  # the precision used
    assert out["provenance"]["precision"]["used"] == out["provenance"]["config"]["precision"] == "fp32"


def test_transfer_inline_rle_and_skills(client, tiny_model):
    img, parts = make_scene(0)
    target, _ = make_scene(6, seed=1)
    depth = (600 + np.mgrid[0:96, 0:128][0]).astype(np.uint16)
    body = {
        "support": {"image": b64png(img), "parts": {"grasp": rle.encode(parts["grasp"])}},
        "target": b64png(target),
        "mask_format": "rle",
        "overlay": False,
        "depth": b64png(depth),
        "camera": camera_dict(),
    }
    r = client.post("/v1/transfer", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    ref = tiny_model.transfer(tiny_model.prepare_support(img, parts={"grasp": parts["grasp"]}), target, depth=depth)
    g = out["parts"]["grasp"]
    assert np.array_equal(rle.decode(g["rle"]), ref.masks["grasp"]) and g["mask_png"] is None
    assert out["support"] == "(inline)" and out["overlay_png"] is None
    assert g["skill"] == "grasp"
    assert (g["skill_output"] is not None) != (g["skill_error"] is not None)
    if g["skill_output"] is not None:
        assert g["skill_output"]["skill"] == "grasp"


@pytest.mark.parametrize(
    "change,status,message",
    [
        ({"support": "nope"}, 404, "no support 'nope'"),
        ({"support": "../x"}, 400, "support name '../x' is not valid"),
        ({"target": "%%%"}, 400, "target image is not valid base64"),
        ({"target": b64png(np.zeros((8, 8, 3), np.uint8))}, 400, "target image is 8x8 px"),
        ({"depth": b64png(np.zeros((96, 128, 3), np.uint8))}, 400, "target depth is an RGB image"),
        ({"depth": b64png(np.full((50, 50), 700, np.uint16))}, 400, "target depth"),
        ({"camera": {"fx": -1, "fy": 1, "cx": 0, "cy": 0}}, 400, "camera fx must be > 0"),
        ({"target_mask": b64png(np.zeros((96, 128), bool))}, 400, "target mask is empty"),
        ({"mask_format": "jpeg"}, 422, "invalid request: mask_format"),
        ({"support": {"image": "x", "parts": {}}}, 400, "the inline support has no parts"),
    ],
)
def test_transfer_errors(shared_client, change, status, message):
    target, _ = make_scene(6, seed=1)
    r = shared_client.post("/v1/transfer", json={"support": "mug", "target": b64png(target), **change})
    assert r.status_code == status, r.text
    assert message in r.json()["error"], r.json()


def test_request_size_limit(client):
    r = client.post(
        "/v1/transfer", content=b"{" + b" " * 2_100_000 + b"}", headers={"content-type": "application/json"}
    )
    assert r.status_code == 413 and "over the limit of 2000000 bytes" in r.json()["error"]
    assert client.post("/v1/transfer", content=b"{]", headers={"content-type": "application/json"}).status_code == 422
    assert client.get("/v1/nothing").json() == {"error": "Not Found", "hint": None}


TOKEN = "a-long-test-token-0123456789"


def test_token_required_on_every_request(tmp_path, tiny_model):
    from fastapi.testclient import TestClient

    from affcorrs.serve.app import ServiceSettings, create_app

    app = create_app(ServiceSettings(library=tmp_path / "lib", model=tiny_model, token=TOKEN))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        for path in ("/healthz", "/v1/supports", "/openapi.json", "/"):
            r = c.get(path)
            assert r.status_code == 401 and "token" in r.json()["error"]
        assert c.get("/v1/supports", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/v1/supports", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
        assert c.get("/v1/supports", headers={"X-AffCorrs-Token": TOKEN}).status_code == 200
        r = c.get(f"/?token={TOKEN}", follow_redirects=False)  # the UI's link sets a cookie
        assert r.status_code == 303 and r.headers["location"] == "/"
        assert c.get("/").status_code == 200 and c.get("/v1/supports").status_code == 200


def test_serve_refuses_public_address_without_token(capsys, monkeypatch):
    from affcorrs.cli import main

    monkeypatch.delenv("AFFCORRS_TOKEN", raising=False)
    assert main(["serve", "--host", "0.0.0.0"]) == 2
    assert "without a token" in capsys.readouterr().err


@pytest.mark.slow
def test_slow_transfer_does_not_block_healthz(service, tiny_model, monkeypatch):
    import httpx

    app, _ = service
    real = tiny_model.transfer

    def slow(*a, **k):
        time.sleep(3.0)
        return real(*a, **k)

    monkeypatch.setattr(tiny_model, "transfer", slow)
    target, _ = make_scene(6, seed=1)
    with running(app) as url:
        res = {}
        t = threading.Thread(
            target=lambda: res.update(
                r=httpx.post(f"{url}/v1/transfer", timeout=60, json={"support": "mug", "target": b64png(target)})
            )
        )
        t.start()
        time.sleep(0.5)
        t0 = time.perf_counter()
        h = httpx.get(f"{url}/healthz", timeout=10).json()
        dt = time.perf_counter() - t0
        t.join(timeout=60)
    assert h["busy"] == 1 and dt < 1.0
    assert res["r"].status_code == 200
