"""Hypothesis fuzzing of the fields the service turns into arrays and paths: RLE masks (the
target mask, inline support part masks) and names (support and part names, in bodies and in
URLs). Never a 5xx, every error a JSON ``{"error": ...}``, and nothing written, changed or
removed outside the library folder."""

from __future__ import annotations

import os
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from affcorrs import rle
from helpers.scenes import make_scene
from helpers.server import b64png

SETTINGS = settings(
    max_examples=150, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck)
)

HUGE = [2**31, 2**32, 2**62, 2**63 - 1, 2**63, 2**64, 10**30, -(2**63), -(2**64), -1, 0, 12288, 12289]
ints = st.one_of(st.integers(-3, 13_000), st.sampled_from(HUGE), st.integers(-(2**80), 2**80))
sizes = st.one_of(st.just([96, 128]), st.just([96, 128]), st.just([128, 96]), st.lists(ints, max_size=4))
near_valid = st.integers(0, 12288).map(lambda a: [a, 12288 - a])  # a real mask (may still cover no patch)
counts = st.one_of(
    st.lists(ints, max_size=10),
    near_valid,
    st.text(max_size=40),
    st.text(alphabet=st.characters(min_codepoint=48, max_codepoint=111), max_size=30),
    st.lists(st.integers(0, 12288), min_size=1, max_size=8),
)
rles = st.fixed_dictionaries({"size": sizes, "counts": counts})
masks = st.one_of(rles, rles, st.text(max_size=30))  # an RLE, or a string that is no base64 PNG


def _path_names(tmp_path: Path) -> list[str]:
    outside = tmp_path / "outside"
    return [
        "evil\n",
        "mug\n",
        "../x",
        "../../x",
        "..",
        ".",
        "/abs",
        str(outside / "abs"),
        "a/b",
        "a\\b",
        "x" * 64,
        "x" * 65,
        "n" * 5000,
        "mug",
        "mug2",
        "ok.name",
        "-x",
        "_x",
        "é",
        "日本",
        "😀",
        "a\x00b",
        "CON",
        "nul",
        " mug",
        "mug ",
        "lib",
        "../outside/x",
        f"..{os.sep}outside",
        "%2e%2e",
        "objects",
    ]


def _names(tmp_path: Path):
    fixed = st.sampled_from(_path_names(tmp_path))
    return st.one_of(
        fixed,
        fixed,
        st.text(max_size=70),
        st.text(max_size=20).map(lambda s: s + "\n"),
        st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,12}", fullmatch=True),
    )


def _outside(tmp_path: Path) -> dict[str, tuple[int, int]]:
    """Every path under ``tmp_path`` except ``lib/``, with size and mtime."""
    out = {}
    for p in tmp_path.rglob("*"):
        rel = p.relative_to(tmp_path)
        if rel.parts[0] != "lib":
            st_ = p.lstat()
            out[str(rel)] = (st_.st_size, st_.st_mtime_ns)
    return out


def _check(r) -> None:
    assert r.status_code < 500, r.text
    if r.status_code >= 400:
        body = r.json()
        assert isinstance(body, dict) and isinstance(body.get("error"), str) and body["error"], body


@pytest.mark.slow
def test_fuzz_rle_and_names(make_service, tmp_path):
    from affcorrs.library.store import check_name

    app, lib = make_service()
    (tmp_path / "outside").mkdir()
    (tmp_path / "outside" / "keep.txt").write_text("keep")
    before = _outside(tmp_path)
    img, parts = make_scene(0)
    target = b64png(make_scene(6, seed=1)[0])
    support = b64png(img)
    grasp = b64png(parts["grasp"])
    names = _names(tmp_path)
    seen: dict[str, set[int]] = {}

    with TestClient(app, base_url="http://127.0.0.1") as c:

        def post(what: str, path: str, body: dict):
            r = c.post(path, json=body)
            _check(r)
            seen.setdefault(what, set()).add(r.status_code)
            return r

        valid = rle.encode(parts["body"])

        @SETTINGS
        @given(m=masks)
        @example(m=valid)  # the valid path too (200)
        @example(m={"size": [96, 128], "counts": [12288, 2**62, 2**62, 2**62, 2**62]})
        def target_masks(m):
            r = post(
                "target_mask", "/v1/transfer", {"support": "mug", "target": target, "target_mask": m, "overlay": False}
            )
            if isinstance(m, dict) and r.status_code == 400 and m["size"] == [96, 128] and "RLE" in r.json()["error"]:
                assert r.json()["error"].startswith("target mask")

        @SETTINGS
        @given(ms=st.dictionaries(names, masks, min_size=1, max_size=3))
        @example(ms={"grasp": valid})
        @example(ms={"grasp\n": valid, "../x": valid})
        def inline_parts(ms):
            post(
                "inline parts",
                "/v1/transfer",
                {"support": {"image": support, "parts": ms}, "target": target, "overlay": False},
            )

        @SETTINGS
        @given(name=names, part=names, m=st.one_of(st.just(grasp), masks), replace=st.booleans())
        @example(name="evil\n", part="grasp", m=grasp, replace=False)
        @example(name="fine", part="grasp", m=grasp, replace=False)
        def add_supports(name, part, m, replace):
            r = post(
                "POST /v1/supports",
                "/v1/supports",
                {"name": name, "image": support, "parts": {part: m}, "replace": replace},
            )
            if r.status_code == 201:
                assert check_name(name) == name and r.json()["name"] == name and name in lib
            if name.endswith("\n"):
                assert r.status_code in (400, 422)

        @SETTINGS
        @given(name=names, sub=st.sampled_from(["", "/image", "/parts/grasp", "/parts/../../x"]), delete=st.booleans())
        def by_url(name, sub, delete):
            url = "/v1/supports/" + quote(name, safe="") + sub
            r = c.delete(url) if delete and not sub else c.get(url)
            _check(r)
            seen.setdefault("GET/DELETE /v1/supports/{name}", set()).add(r.status_code)

        for run in (target_masks, inline_parts, add_supports, by_url):
            run()
        health = c.get("/healthz")
    assert health.status_code == 200
    assert _outside(tmp_path) == before  # nothing written, changed or removed outside lib/
    assert (tmp_path / "outside" / "keep.txt").read_text() == "keep"
    assert not Path("/abs").exists()
    assert {200, 400} <= seen["target_mask"] and {200, 400} <= seen["inline parts"]
    assert 400 in seen["POST /v1/supports"] and "evil\n" not in lib and "fine" in lib
    assert 201 in seen["POST /v1/supports"]  # valid names were drawn and stored
    assert all(max(s) < 500 for s in seen.values()), seen


@pytest.mark.slow
def test_rle_strategies_reach_the_decoder():
    """The fuzz counts cover the decoder's refusals (a quick check of the strategies' reach)."""
    from hypothesis import find

    def refused(m) -> bool:
        try:
            rle.decode(m, max_pixels=200_000)
        except Exception as exc:  # noqa: BLE001
            return "RLE count" in str(exc)
        return False

    assert refused(
        find(
            rles,
            lambda m: (
                m["size"] == [96, 128] and isinstance(m["counts"], list) and any(abs(c) > 2**62 for c in m["counts"])
            ),
            settings=settings(database=None, derandomize=True, max_examples=2000),
        )
    )
    ok = find(st.fixed_dictionaries({"size": st.just([96, 128]), "counts": near_valid}), lambda m: True)
    assert rle.decode(ok, max_pixels=200_000).shape == (96, 128)
    assert np.asarray(rle.decode(ok)).dtype == bool
