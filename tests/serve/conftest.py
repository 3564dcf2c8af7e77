"""A service app on the tiny ViT with a library holding the generated mug.

The test client talks to ``http://127.0.0.1`` (``Host: 127.0.0.1``), so the service's default
Host allow list (the loopback names) is what every test goes through.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from helpers.library import TINY_CONFIG, add_mug
from helpers.models import TINY_VIT

BASE_URL = "http://127.0.0.1"


@pytest.fixture(scope="session")
def tiny_model(tiny_vit_file):
    from affcorrs import AffCorrs

    return AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)


@pytest.fixture(scope="session")
def _mug_library(tmp_path_factory) -> Path:
    """The mug library, built once: each service's library starts as a copy of it."""
    from affcorrs.library import Library

    lib = Library(tmp_path_factory.mktemp("mug") / "lib")
    add_mug(lib)
    return lib.root


def _mug_service(root: Path, model, template: Path, **overrides):
    """``(app, library)``: a service on the library at ``root`` (a copy of ``template`` when it
    does not exist yet; the mug added when it is not there)."""
    from affcorrs.library import Library
    from affcorrs.serve.app import ServiceSettings, create_app

    if not root.exists():
        shutil.copytree(template, root)
    lib = Library(root)
    if "mug" not in lib:
        add_mug(lib)
    kw = {"library": lib.root, "model": model, "max_request_bytes": 2_000_000, "max_pixels": 200_000, **overrides}
    return create_app(ServiceSettings(**kw)), lib


@pytest.fixture()
def make_service(tmp_path, tiny_model, _mug_library):
    """``make_service(**settings) -> (app, library)``: the mug library under ``tmp_path/lib``;
    ``settings`` override the ServiceSettings fields (2 MB requests, 200k pixels by default)."""
    return lambda **overrides: _mug_service(tmp_path / "lib", tiny_model, _mug_library, **overrides)


@pytest.fixture()
def service(make_service):
    """``(app, library)``."""
    return make_service()


@pytest.fixture()
def client(service):
    from fastapi.testclient import TestClient

    with TestClient(service[0], base_url=BASE_URL) as c:
        yield c


@pytest.fixture(scope="module")
def shared_service(tmp_path_factory, tiny_model, _mug_library):
    """``(app, library)``: one default service per module, for the tests that only read from it or
    send requests it refuses; the library must end the module as it began (the mug alone)."""
    app, lib = _mug_service(tmp_path_factory.mktemp("shared") / "lib", tiny_model, _mug_library)
    before = lib.state()
    yield app, lib
    after = lib.state()
    assert (after.generation, after.fingerprints()) == (before.generation, before.fingerprints()), (
        "a test changed the shared service's library"
    )


@pytest.fixture(scope="module")
def shared_client(shared_service):
    """A test client of :func:`shared_service` (read-only or refused requests only)."""
    from fastapi.testclient import TestClient

    with TestClient(shared_service[0], base_url=BASE_URL) as c:
        yield c


@pytest.fixture()
def serve_main(tmp_path, tiny_vit_file, monkeypatch):
    """``serve_main(*args) -> (exit code, captured uvicorn.run call or None)``: ``affcorrs serve``
    on the tiny ViT with uvicorn.run replaced by a recorder."""
    import uvicorn

    from affcorrs.cli import main

    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY_CONFIG))
    calls: list[dict] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: calls.append({"app": app, **kw}))
    monkeypatch.delenv("AFFCORRS_TOKEN", raising=False)

    def run(*args: str):
        rc = main(
            [
                "serve",
                "--library",
                str(tmp_path / "lib"),
                "--backbone",
                TINY_VIT,
                "--weights",
                str(tiny_vit_file),
                "--config",
                str(cfg),
                *args,
            ]
        )
        return rc, (calls[-1] if calls else None)

    return run
