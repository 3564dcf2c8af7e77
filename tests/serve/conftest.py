"""A service app on the tiny ViT with a library holding the generated mug."""

from __future__ import annotations

import pytest
from helpers.library import TINY_CONFIG, add_mug
from helpers.models import TINY_VIT



@pytest.fixture(scope="session")
def tiny_model(tiny_vit_file):
    from affcorrs import AffCorrs

    return AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)


@pytest.fixture()
def service(tmp_path, tiny_model):
    """``(app, library)``."""
    from affcorrs.library import Library
    from affcorrs.serve.app import ServiceSettings, create_app

    lib = Library(tmp_path / "lib")
    add_mug(lib)
    app = create_app(ServiceSettings(library=lib.root, model=tiny_model, max_request_bytes=2_000_000,
                                     max_pixels=200_000))
    return app, lib


@pytest.fixture()
def client(service):
    from fastapi.testclient import TestClient

    with TestClient(service[0]) as c:
        yield c
