"""The load-shedding settings (:class:`affcorrs.serve.limits.Limits`): validation, the
``affcorrs serve`` flags made from them, and what reaches uvicorn."""

from __future__ import annotations

import dataclasses

import pytest

from affcorrs.errors import ConfigError
from affcorrs.serve.limits import Limits
from affcorrs.serve.server import HeadDeadlineH11, uvicorn_options


def test_defaults_and_every_field_has_a_flag_and_help():
    lim = Limits()
    assert (lim.max_queue, lim.request_timeout, lim.max_connections) == (4, 60.0, 64)
    assert (lim.header_timeout, lim.body_timeout, lim.keep_alive, lim.max_header_kb) == (10.0, 30.0, 5, 16)
    for f in dataclasses.fields(Limits):
        assert f.metadata["flag"] == "--" + f.name.replace("_", "-") and f.metadata["help"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        lim.max_queue = 9  # type: ignore[misc]


@pytest.mark.parametrize(
    "kw,flag",
    [
        ({"max_queue": -1}, "--max-queue -1"),
        ({"request_timeout": 0}, "--request-timeout 0"),
        ({"max_connections": 0}, "--max-connections 0"),
        ({"header_timeout": -2.0}, "--header-timeout -2.0"),
        ({"body_timeout": 0.0}, "--body-timeout 0.0"),
        ({"keep_alive": 0}, "--keep-alive 0"),
        ({"max_header_kb": 0}, "--max-header-kb 0"),
        ({"max_queue": 1.5}, "--max-queue 1.5"),
        ({"max_queue": True}, "--max-queue True"),
        ({"body_timeout": "9"}, "--body-timeout '9'"),
    ],
)
def test_bad_values_are_config_errors_naming_the_flag(kw, flag):
    with pytest.raises(ConfigError) as e:
        Limits(**kw)
    assert e.value.message == f"{flag} is not valid" and e.value.hint.startswith("give ")


def test_uvicorn_options():
    o = uvicorn_options(Limits(max_connections=20, header_timeout=3, keep_alive=7, max_header_kb=8))
    assert issubclass(o.pop("http"), HeadDeadlineH11)
    assert o == {"limit_concurrency": 21, "timeout_keep_alive": 7, "h11_max_incomplete_event_size": 8192}
    assert uvicorn_options(Limits(header_timeout=3))["http"].head_timeout == 3.0


def test_serve_flags_reach_the_settings_and_uvicorn(serve_main):
    rc, call = serve_main()
    assert rc == 0 and call["app"].state.affcorrs.settings.limits == Limits()
    assert call["limit_concurrency"] == 65 and call["http"].head_timeout == 10.0
    rc, call = serve_main(
        "--max-queue", "0", "--request-timeout", "2.5", "--max-connections", "20", "--header-timeout", "3",
        "--body-timeout", "4", "--keep-alive", "2", "--max-header-kb", "8",
    )  # fmt: skip
    assert rc == 0
    want = Limits(0, 2.5, 20, 3.0, 4.0, 2, 8)
    state = call["app"].state.affcorrs
    assert state.settings.limits == want and (state.queue.max_queue, state.queue.timeout_s) == (0, 2.5)
    assert call["limit_concurrency"] == 21 and call["timeout_keep_alive"] == 2
    assert call["h11_max_incomplete_event_size"] == 8192 and call["http"].head_timeout == 3.0


def test_serve_refuses_bad_limits(serve_main, capsys):
    rc, call = serve_main("--max-queue", "-1")
    assert rc == 2 and call is None
    assert "--max-queue -1 is not valid" in capsys.readouterr().err


def test_the_service_page_lists_every_flag_with_its_default():
    from pathlib import Path

    page = (Path(__file__).resolve().parents[2] / "docs" / "service.md").read_text(encoding="utf-8")
    for f in dataclasses.fields(Limits):
        assert f"| `{f.metadata['flag']}` | {f.default:g} |" in page, f.metadata["flag"]
