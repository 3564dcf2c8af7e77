"""One library state per request: a library changed while a request runs never gives a 500,
never an answer naming a support the client did not ask for, and never one mixing two states
(the request starts again on the new state, or answers 503 with ``Retry-After``)."""

from __future__ import annotations

import threading

import pytest

from affcorrs.library.cache import prepare_library_support
from affcorrs.memory import Memory
from affcorrs.serve import app as service_app
from helpers.library import add_mug
from helpers.scenes import make_scene
from helpers.server import b64png

PLAIN = {"top_k": 1, "views": "original", "rerank": "sim"}


@pytest.fixture()
def target_b64():
    return b64png(make_scene(6, seed=1)[0])


def _change_once(monkeypatch, cls_or_mod, name, change):
    """Run ``change()`` the first time ``cls_or_mod.name`` is called, then the original."""
    original = getattr(cls_or_mod, name)
    done = []

    def wrapped(*args, **kwargs):
        if not done:
            done.append(True)
            change()
        return original(*args, **kwargs)

    monkeypatch.setattr(cls_or_mod, name, wrapped)
    return done


@pytest.mark.parametrize("change", ["remove", "replace"])
def test_a_support_changed_during_an_auto_request_gives_an_answer_of_the_new_state(
    client, service, target_b64, monkeypatch, change
):
    _, lib = service
    add_mug(lib, "mug_b")
    before = lib.generation()

    def act():  # between the request's read of the library and the transfer from its supports
        if change == "remove":
            lib.remove("mug")
        else:
            add_mug(lib, "mug", replace=True, notes="replaced")

    done = _change_once(monkeypatch, Memory, "transfer", act)
    r = client.post("/v1/transfer", json={"support": "auto", "target": target_b64, "parts": ["grasp"], **PLAIN})
    assert done and r.status_code == 200, r.text
    d = r.json()
    state = d["provenance"]["memory"]["library"]
    assert state["generation"] == lib.generation() > before  # the answer is of the new state, whole
    used = {h["support"] for hits in d["supports"].values() for h in hits}
    assert used <= set(lib.state().names())
    if change == "remove":
        assert "mug" not in used and state["entries"] == 1


def test_a_named_support_replaced_during_its_request_is_used_as_it_is_now(client, service, target_b64, monkeypatch):
    _, lib = service
    old = lib.get("mug").meta_sha256
    done = _change_once(
        monkeypatch, service_app, "prepare_library_support", lambda: add_mug(lib, "mug", replace=True, notes="new")
    )
    r = client.post("/v1/transfer", json={"support": "mug", "target": target_b64})
    assert done and r.status_code == 200, r.text
    assert lib.get("mug").meta_sha256 != old and r.json()["support"] == "mug"


def test_a_named_support_removed_during_its_request_is_a_404_naming_it(client, service, target_b64, monkeypatch):
    _, lib = service
    add_mug(lib, "mug_b")
    _change_once(monkeypatch, service_app, "prepare_library_support", lambda: lib.remove("mug"))
    r = client.post("/v1/transfer", json={"support": "mug", "target": target_b64})
    assert r.status_code == 404, r.text
    assert "'mug'" in r.json()["error"] and "mug_b" not in r.text


def test_a_library_that_keeps_changing_is_a_503_with_retry_after(client, service, target_b64, monkeypatch):
    _, lib = service
    add_mug(lib, "mug_b")
    calls = []

    def always_replace(*args, **kwargs):
        calls.append(1)
        add_mug(lib, "mug", replace=True, notes=f"replaced {len(calls)}")
        return prepare_library_support(*args, **kwargs)

    monkeypatch.setattr(service_app, "prepare_library_support", always_replace)
    r = client.post("/v1/transfer", json={"support": "mug", "target": target_b64})
    assert r.status_code == 503, r.text
    assert r.headers["retry-after"] == "1" and "kept changing" in r.json()["error"]
    assert len(calls) == service_app._STATE_RETRIES + 1


@pytest.mark.slow
def test_requests_raced_against_a_changing_library_never_fail_or_name_another_support(client, service, target_b64):
    """A writer adds, replaces and removes supports while auto and named requests run: every
    answer is 200 (or a 404 naming the support asked for, or a 503), and each names only
    supports of the one state it reports."""
    _, lib = service
    add_mug(lib, "keep")
    stop = threading.Event()
    errors: list[BaseException] = []

    def writer():
        i = 0
        try:
            while not stop.is_set():
                add_mug(lib, "flux", replace=True, notes=str(i))
                if i % 2:
                    lib.remove("flux")
                i += 1
        except BaseException as exc:  # noqa: BLE001 - reported by the test below
            errors.append(exc)

    t = threading.Thread(target=writer, daemon=True)
    t.start()
    seen = []
    try:
        for i in range(12):
            if i % 3 == 2:
                r = client.post("/v1/transfer", json={"support": "flux", "target": target_b64})
                assert r.status_code in (200, 404, 503), r.text
                if r.status_code == 404:
                    assert "'flux'" in r.json()["error"] and "keep" not in r.json()["error"]
                continue
            r = client.post("/v1/transfer", json={"support": "auto", "target": target_b64, "parts": ["grasp"], **PLAIN})
            assert r.status_code in (200, 503), r.text
            if r.status_code == 200:
                d = r.json()
                used = {h["support"] for h in d["supports"]["grasp"]}
                assert used <= {"mug", "keep", "flux"}
                seen.append(d["provenance"]["memory"]["library"]["generation"])
    finally:
        stop.set()
        t.join(10)
    assert not errors and seen and len(set(seen)) > 1  # the library did change under the requests
