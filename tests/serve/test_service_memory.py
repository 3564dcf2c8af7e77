"""The service's affordance memory: ``"support": "auto"`` on /v1/transfer, /v1/retrieve, the
support thumbnails, presence in every transfer response, and their errors (never a 500)."""

from __future__ import annotations

import base64
import re
from pathlib import Path

import numpy as np
import pytest

from affcorrs.memory import FEATURES, FUSION_RULES, RERANK_RULES, VIEW_SETS, MemorySettings
from helpers.library import add_mug
from helpers.scenes import make_scene
from helpers.server import b64png, running, unpng

#: the likely-match rule's presence fields (affcorrs.scoring.part_presence)
LIKELY = ("present", "best_score", "background_energy", "mask_pixels", "reason")


@pytest.fixture(scope="module")
def target_b64():
    tgt, _ = make_scene(6, seed=1)
    return b64png(tgt)


def _scores(part_out) -> np.ndarray:
    s = part_out["scores"]
    return np.frombuffer(base64.b64decode(s["data"]), "<f4").reshape(s["shape"])


def _plate(lib, name="plate"):
    img, _ = make_scene(2, seed=4)
    return lib.add(name, img, {}, negative=True)


def test_schema_enums_are_the_memory_s():
    from affcorrs.serve.schemas import TransferRequest

    props = TransferRequest.model_json_schema()["properties"]
    enums = {k: next(a["enum"] for a in props[k]["anyOf"] if "enum" in a) for k in ("fusion", "views", "rerank")}
    assert enums == {"fusion": list(FUSION_RULES), "views": list(VIEW_SETS), "rerank": list(RERANK_RULES)}


def test_auto_transfer_returns_masks_presence_and_supports(client, service, target_b64):
    _, lib = service
    add_mug(lib, "mug_b")
    _plate(lib)
    # retrieval's order (the defaults re-rank: test_auto_rerank_reports_the_supports_it_chose)
    plain = {"top_k": 3, "fusion": "weighted", "views": "original", "rerank": "sim"}
    r = client.post("/v1/transfer", json={"support": "auto", "target": target_b64, "scores": True, **plain})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["support"] == "auto" and set(d["parts"]) == {"grasp", "body"}  # every positive part
    for part, p in d["parts"].items():
        assert unpng(p["mask_png"]).shape == (96, 128)
        assert isinstance(p["present"], bool) and p["presence"]["present"] == p["present"]
        assert p["presence"]["mask_pixels"] == int((unpng(p["mask_png"]) > 127).sum())
        hits = d["supports"][part]
        assert sorted(h["support"] for h in hits) == ["mug", "mug_b"]  # the negative never supports
        assert {h["view"] for h in hits} == {"original"}
        assert sum(h["weight"] for h in hits) == pytest.approx(1.0, abs=1e-5)
        assert [h["score"] for h in hits] == sorted((h["score"] for h in hits), reverse=True)
    # top_k 3 but two candidates: clamped, with a warning
    assert any("top_k 3 is more than the 2" in w for w in d["warnings"])
    assert d["provenance"]["memory"]["top_k"] == 3 and d["provenance"]["memory"]["rerank"] == {"rule": "sim", "n": 10}
    d = client.post("/v1/transfer", json={"support": "auto", "target": target_b64}).json()
    dflt = MemorySettings()
    assert d["provenance"]["memory"]["top_k"] == dflt.top_k
    assert d["provenance"]["memory"]["rerank"] == {"rule": dflt.rerank, "n": dflt.rerank_n}
    assert d["parts"]["grasp"]["skill"] == "grasp"  # bound by the best support
    ov = unpng(d["overlay_png"])
    assert ov.shape[0] == 96 and ov.shape[1] > 128  # the target, its legend panel to the right
    # one part, top-1, both views
    r = client.post(
        "/v1/transfer",
        json={"support": "auto", "target": target_b64, "parts": ["grasp"], "top_k": 1, "views": "both"},
    )
    assert r.status_code == 200, r.text
    d = r.json()
    assert set(d["parts"]) == {"grasp"} and len(d["supports"]["grasp"]) == 1 and d["warnings"] == []
    assert d["supports"]["grasp"][0]["weight"] == pytest.approx(1.0)
    assert d["provenance"]["memory"]["views"] == ["original", "mirror"]


@pytest.mark.slow
@pytest.mark.parametrize("fusion", FUSION_RULES)
def test_k_identical_supports_equal_the_named_support(client, service, target_b64, fusion):
    _, lib = service
    add_mug(lib, "mug_b")
    add_mug(lib, "mug_c")
    named = client.post("/v1/transfer", json={"support": "mug", "target": target_b64, "scores": True}).json()
    auto = client.post(
        "/v1/transfer", json={"support": "auto", "target": target_b64, "scores": True, "top_k": 3, "fusion": fusion}
    ).json()
    assert sorted(h["support"] for h in auto["supports"]["grasp"]) == ["mug", "mug_b", "mug_c"]
    for part in ("grasp", "body"):
        a, n = auto["parts"][part], named["parts"][part]
        assert np.array_equal(unpng(a["mask_png"]), unpng(n["mask_png"]))
        np.testing.assert_allclose(_scores(a), _scores(n), rtol=1e-6, atol=1e-7)
        assert a["present"] == n["present"] and {k: a["presence"][k] for k in LIKELY} == {
            k: n["presence"][k] for k in LIKELY
        }
        assert a["presence"]["rule"] == "score" and set(a["presence"]["evidence"]) == set(FEATURES)
        assert a["fraction"] == pytest.approx(n["fraction"])
    assert np.array_equal(unpng(auto["overlay_png"]), unpng(named["overlay_png"]))


def test_named_and_inline_transfers_report_presence(client, target_b64):
    d = client.post("/v1/transfer", json={"support": "mug", "target": target_b64}).json()
    assert d["supports"] is None and d["warnings"] == []
    for p in d["parts"].values():
        ev = p["presence"]
        assert {k for k, v in ev.items() if v is not None} | {"reason"} == set(LIKELY)  # no memory rule
        assert p["present"] == ev["present"] == (ev["best_score"] > ev["background_energy"] and ev["mask_pixels"] > 0)
        assert (ev["reason"] is None) == ev["present"]
    img, parts = make_scene(0)
    inline = {"image": b64png(img), "parts": {"grasp": b64png(parts["grasp"])}}
    d = client.post("/v1/transfer", json={"support": inline, "target": target_b64}).json()
    assert set(d["parts"]) == {"grasp"} and isinstance(d["parts"]["grasp"]["present"], bool)


def test_a_part_not_found_says_so_in_the_overlay_legend(client, target_b64, monkeypatch):

    import affcorrs.viz as viz_mod

    seen: list[str] = []
    real = viz_mod.legend_layout

    def spy(shape, entries, font_size=None):
        lay = real(shape, entries, font_size)
        seen.extend(line.text for line in lay.lines)
        return lay

    monkeypatch.setattr(viz_mod, "legend_layout", spy)
    blank = b64png(np.full((96, 128, 3), 255, np.uint8))  # nothing on it
    d = client.post("/v1/transfer", json={"support": "mug", "target": blank}).json()
    absent = [n for n, p in d["parts"].items() if not p["present"]]
    assert absent and {f"{n}: not found" for n in absent} <= set(seen)
    assert all(f"{n}: not found" not in seen for n, p in d["parts"].items() if p["present"])


def test_the_memory_is_cached_per_library_state(client, service, target_b64):
    app, lib = service
    st = app.state.affcorrs
    body = {"support": "auto", "target": target_b64, "parts": ["grasp"], "views": "original"}
    assert client.post("/v1/transfer", json=body).status_code == 200
    (mem,) = st.memories.values()
    assert client.post("/v1/transfer", json=body).status_code == 200
    assert list(st.memories.values()) == [mem]  # reused: no entry described again
    img, parts = make_scene(3)
    r = client.post(
        "/v1/supports", json={"name": "mug2", "image": b64png(img), "parts": {"grasp": b64png(parts["grasp"])}}
    )
    assert r.status_code == 201, r.text
    d = client.post("/v1/transfer", json={**body, "top_k": 2}).json()
    (mem2,) = st.memories.values()
    assert mem2 is not mem and len(mem2) == 2
    assert sorted(h["support"] for h in d["supports"]["grasp"]) == ["mug", "mug2"]
    lib.remove("mug2")  # changed outside the API (another process): noticed too
    d = client.post("/v1/transfer", json={**body, "top_k": 2}).json()
    assert [h["support"] for h in d["supports"]["grasp"]] == ["mug"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "change,status,message",
    [
        ({"top_k": 0}, 422, "top_k"),
        ({"top_k": -3}, 422, "top_k"),
        ({"top_k": 1001}, 422, "top_k"),
        ({"top_k": "3"}, 422, "top_k"),
        ({"top_k": 2.5}, 422, "top_k"),
        ({"top_k": True}, 422, "top_k"),
        ({"fusion": "median"}, 422, "fusion"),
        ({"views": "mirror"}, 422, "views"),
        ({"rerank": "votes"}, 422, "rerank"),
        ({"rerank_n": 0}, 422, "rerank_n"),
        ({"parts": "grasp"}, 422, "parts"),
        ({"parts": ["spout"]}, 400, "no support in the library has the part 'spout'"),
        ({"parts": ["../x"]}, 400, "part name '../x' is not valid"),
    ],
)
def test_bad_auto_inputs_are_4xx_naming_the_problem(client, target_b64, change, status, message):
    r = client.post("/v1/transfer", json={"support": "auto", "target": target_b64, **change})
    assert r.status_code == status, r.text
    assert message in r.json()["error"]
    if status == 400 and "spout" in message:
        assert "--part spout=MASK.png" in r.json()["hint"]


def test_auto_rerank_reports_the_supports_it_chose(client, target_b64):
    body = {"support": "auto", "target": target_b64, "parts": ["grasp"], "top_k": 1, "rerank": "qt", "rerank_n": 3}
    r = client.post("/v1/transfer", json=body)
    assert r.status_code == 200, r.text
    assert len(r.json()["supports"]["grasp"]) == 1
    r = client.post("/v1/transfer", json={"support": "mug", "target": target_b64, "rerank": "qt"})
    assert r.status_code == 400 and r.json()["error"] == 'rerank applies only with "support": "auto"'


def test_auto_fields_without_auto_are_refused(client, target_b64):
    r = client.post("/v1/transfer", json={"support": "mug", "target": target_b64, "top_k": 2, "fusion": "max"})
    assert r.status_code == 400
    assert r.json()["error"] == 'top_k, fusion apply only with "support": "auto"'


def test_auto_on_an_empty_or_negative_only_library_is_400(client, service, target_b64):
    _, lib = service
    lib.remove("mug")
    r = client.post("/v1/transfer", json={"support": "auto", "target": target_b64})
    assert r.status_code == 400 and "(it is empty)" in r.json()["error"]
    assert "affcorrs library add NAME IMAGE --part P=MASK.png" in r.json()["hint"]
    _plate(lib)
    for path in ("/v1/transfer", "/v1/retrieve"):
        r = client.post(
            path, json={"support": "auto", "target": target_b64} if path == "/v1/transfer" else {"target": target_b64}
        )
        assert r.status_code == 400 and "only negative entries" in r.json()["error"], r.text


def test_a_negative_entry_as_the_support_is_400(client, service, target_b64):
    _, lib = service
    _plate(lib)
    r = client.post("/v1/transfer", json={"support": "plate", "target": target_b64})
    assert r.status_code == 400
    assert "'plate' is a negative entry" in r.json()["error"] and "auto" in r.json()["hint"]


def test_retrieve_ranks_the_supports_per_part(client, service, target_b64):
    _, lib = service
    add_mug(lib, "mug_b")
    _plate(lib)
    r = client.post("/v1/retrieve", json={"target": target_b64, "top_k": 5, "views": "both"})
    assert r.status_code == 200, r.text
    d = r.json()
    assert set(d["parts"]) == {"grasp", "body"} and d["views"] == ["original", "mirror"]
    g = d["parts"]["grasp"]
    assert g["candidates"] == 4 and len(g["hits"]) == 4  # 2 entries x 2 views, the plate left out
    assert {(h["support"], h["view"]) for h in g["hits"]} == {
        (n, v) for n in ("mug", "mug_b") for v in ("original", "mirror")
    }
    assert [h["score"] for h in g["hits"]] == sorted((h["score"] for h in g["hits"]), reverse=True)
    assert any("top_k 5 is more than the 4" in w for w in d["warnings"])
    # the same ranking as the transfer fuses
    t = client.post(
        "/v1/transfer", json={"support": "auto", "target": target_b64, "top_k": 2, "parts": ["grasp"]}
    ).json()
    r1 = client.post("/v1/retrieve", json={"target": target_b64, "top_k": 2, "parts": ["grasp"]}).json()
    assert [(h["support"], h["view"], h["score"]) for h in t["supports"]["grasp"]] == [
        (h["support"], h["view"], h["score"]) for h in r1["parts"]["grasp"]["hits"]
    ]


@pytest.mark.parametrize(
    "change,status,message",
    [
        ({"top_k": 0}, 422, "top_k"),
        ({"top_k": 5000}, 422, "top_k"),
        ({"views": "left"}, 422, "views"),
        ({"parts": ["spout"]}, 400, "'spout'"),
        ({"fusion": "max"}, 422, "fusion"),  # retrieval fuses nothing
        ({"target": "not base64!"}, 400, "target image is not valid base64"),
    ],
)
def test_bad_retrieve_inputs_are_4xx(client, target_b64, change, status, message):
    r = client.post("/v1/retrieve", json={"target": target_b64, **change})
    assert r.status_code == status, r.text
    assert message in r.json()["error"]


def test_support_thumbnails(client, service):
    img, _ = make_scene(0)
    r = client.get("/v1/supports/mug/thumbnail?size=64")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    th = unpng(base64.b64encode(r.content).decode())
    assert th.shape == (48, 64, 3)
    big = unpng(base64.b64encode(client.get("/v1/supports/mug/thumbnail?size=512").content).decode())
    assert np.array_equal(big, img)  # never scaled up
    mir = unpng(base64.b64encode(client.get("/v1/supports/mug/thumbnail?size=512&view=mirror").content).decode())
    assert np.array_equal(mir, img[:, ::-1])
    for url, status in [
        ("/v1/supports/mug/thumbnail?size=8", 422),
        ("/v1/supports/mug/thumbnail?size=9999", 422),
        ("/v1/supports/mug/thumbnail?size=abc", 422),
        ("/v1/supports/mug/thumbnail?view=upside", 422),
        ("/v1/supports/nope/thumbnail", 404),
        ("/v1/supports/..%2F..%2Fetc/thumbnail", 400),
    ]:
        r = client.get(url)
        assert r.status_code in (status, 404), (url, r.text)
        assert r.json()["error"], url


# --------------------------------------------------------------------------- the browser UI

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [  # as tests/serve/test_ui_browser.py
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.mark.slow
@pytest.mark.needs(CHROMIUM.exists(), "needs Debian's chromium at /usr/bin/chromium (apt-get install chromium)")
def test_ui_best_supports_auto_shows_thumbnails_and_not_found(service, tmp_path):
    import httpx
    from PIL import Image
    from playwright.sync_api import sync_playwright

    from helpers.library import write_pngs

    app, lib = service
    add_mug(lib, "mug_b")
    _plate(lib)
    files = write_pngs(tmp_path / "in")
    blank = tmp_path / "in" / "blank.png"
    Image.fromarray(np.full((96, 128, 3), 255, np.uint8)).save(blank)
    with running(app) as url, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, headless=True)
        page = browser.new_page(viewport={"width": 1280, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        requests: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        page.goto(url + "/")
        page.wait_for_selector("body[data-ready='1']")
        page.wait_for_function("document.getElementById('target-support').options.length > 3")  # -, auto, 3 entries
        assert page.is_hidden("#auto-options")
        page.select_option("#target-support", label="best supports (auto)")
        assert page.is_visible("#auto-options")
        page.fill("#auto-top-k", "2")
        page.set_input_files("#target-files", [str(files["target"]), str(blank)])
        page.click("#run-transfer")
        page.wait_for_function(
            "document.getElementById('progress-text').textContent.startsWith('done')", timeout=120_000
        )
        page.wait_for_function(
            "[...document.querySelectorAll('img.support-thumb')].every(i => i.complete && i.naturalWidth > 0)"
        )
        page.screenshot(path="/tmp/ui_auto.png", full_page=True)
        cards = page.locator(".result")
        assert cards.count() == 2
        shown = {}
        for i in range(2):
            card = cards.nth(i)
            name = card.locator(".result-name").text_content()
            shown[name] = {
                "status": {
                    li.get_attribute("data-part"): li.text_content() for li in card.locator(".part-status li").all()
                },
                "captions": [
                    (
                        f.get_attribute("data-support"),
                        f.get_attribute("data-view"),
                        f.locator("figcaption").inner_text(),
                    )
                    for f in card.locator(".support-hit").all()
                ],
                "thumbs": [img.get_attribute("src") for img in card.locator("img.support-thumb").all()],
            }
        assert "not found" not in page.text_content("#transfer-status")
        browser.close()
        api = {
            p.name: httpx.post(
                url + "/v1/transfer",
                timeout=60,
                json={"support": "auto", "target": b64png(np.asarray(Image.open(p).convert("RGB"))), "top_k": 2},
            ).json()
            for p in (files["target"], blank)
        }
    assert errors == []
    assert all(r.startswith(url) or r.startswith("data:") or r.startswith("blob:") for r in requests), requests
    for name, d in api.items():
        ui = shown[name]
        assert set(ui["status"]) == set(d["parts"]) == {"grasp", "body"}
        for part, p in d["parts"].items():
            assert ("not found" in ui["status"][part]) == (not p["present"]), (name, part, ui["status"][part])
        assert len(ui["captions"]) == len(ui["thumbs"]) == 4  # 2 parts x top-2
        for hits in d["supports"].values():
            for h in hits:
                shown_as = h["support"] + (" (mirrored)" if h["view"] == "mirror" else "")
                cap = (h["support"], h["view"], f"{shown_as}\nscore {h['score']:.3f}\nweight {h['weight']:.2f}")
                assert cap in ui["captions"], (cap, ui["captions"])
        # each thumbnail is its support's view (the defaults match mirrored supports too)
        views = [v for _, v, _ in ui["captions"]]
        assert [t.rsplit("view=", 1)[1] for t in ui["thumbs"]] == views and set(views) <= {"original", "mirror"}
    assert any(not p["present"] for p in api["blank.png"]["parts"].values())  # the blank target shows 'not found'


def test_the_ui_defaults_are_the_memory_defaults():
    # the UI's "best supports (auto)" options start at MemorySettings() (what an API call without them gets)
    from affcorrs.serve import app as app_module

    d = MemorySettings().to_dict()
    html = (Path(app_module.__file__).parent / "static" / "index.html").read_text(encoding="utf-8")
    assert re.search(r'id="auto-top-k"[^>]*value="(\d+)"', html).group(1) == str(d["top_k"])
    for sel, key in (("auto-fusion", "fusion"), ("auto-rerank", "rerank")):
        block = re.search(rf'<select id="{sel}">(.*?)</select>', html, re.S).group(1)
        assert re.findall(r"<option>([^<]+)</option>|<option selected>([^<]+)</option>", block)
        assert re.search(r"<option selected>([^<]+)</option>", block).group(1) == d[key]
    rules = re.findall(
        r"<option(?: selected)?>([^<]+)</option>",
        re.search(r'<select id="auto-rerank">(.*?)</select>', html, re.S).group(1),
    )
    assert rules == list(RERANK_RULES)
    checked = re.search(r'<input id="auto-mirror"[^>]*>', html).group(0)
    assert ("checked" in checked) == (d["views"] == "both")
