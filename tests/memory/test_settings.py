"""MemorySettings: one definition of every memory option, its default, help and allowed values."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from affcorrs.cli.args import add_memory_args, memory_settings
from affcorrs.errors import InputError
from affcorrs.memory.settings import (
    DESCRIPTORS,
    FUSION_RULES,
    RERANK_RULES,
    VIEW_SETS,
    MemorySettings,
    setting_name,
)


def test_the_two_sets_of_defaults():
    d = MemorySettings()
    assert d.to_dict() == {
        "top_k": 2, "fusion": "mean", "views": "both", "rerank": "qt", "rerank_n": 10, "views_per_entry": 1,
        "descriptor": "pooled", "keep_absent": False, "vote_k": 5,
    }  # fmt: skip
    s = MemorySettings.scene()
    assert (s.top_k, s.fusion, s.views, s.rerank, s.rerank_n, s.vote_k) == (3, "weighted", "original", "sim", 10, 5)
    assert d.view_set == ("original", "mirror") and s.view_set == ("original",)
    assert d.reranks and not s.reranks
    assert d.per_entry == 1 and s.per_entry == 1 and d.replace(views_per_entry=5).per_entry == 2  # at most its views


@pytest.mark.parametrize(
    "change, message, hint",
    [
        ({"top_k": 0}, "--top-k must be at least 1, got 0", "--top-k 3"),
        ({"top_k": True}, "--top-k must be at least 1, got True", "--top-k 3"),
        ({"top_k": 2.0}, "--top-k must be at least 1, got 2.0", "--top-k 3"),
        ({"rerank_n": 0}, "the re-ranking depth must be at least 1, got 0", "--rerank-n 10"),
        ({"keep_absent": 1}, "--keep-absent must be true or false, got 1", "use --keep-absent"),
        ({"vote_k": -1}, "--vote-k must be at least 1, got -1", "--vote-k 5"),
        ({"views_per_entry": 0}, "the views per entry must be at least 1, got 0", "--views-per-entry 1"),
        ({"fusion": "median"}, "unknown fusion rule 'median'", str(list(FUSION_RULES))),
        ({"views": "mirror"}, "unknown view set (--views) 'mirror'", str(list(VIEW_SETS))),
        ({"rerank": "votes"}, "unknown re-ranking rule 'votes'", str(list(RERANK_RULES))),
        ({"descriptor": "mean"}, "unknown memory descriptor 'mean'", str(list(DESCRIPTORS))),
    ],
)
def test_a_bad_value_is_refused_naming_the_option_and_the_fix(change, message, hint):
    with pytest.raises(InputError) as exc:
        MemorySettings(**change)
    assert exc.value.message == message and hint in exc.value.hint
    with pytest.raises(InputError):
        MemorySettings().replace(**change)


def test_from_dict_keeps_the_base_for_options_left_out_and_refuses_unknown_names():
    s = MemorySettings.from_dict({"top_k": 4, "fusion": None}, MemorySettings.scene())
    assert s == MemorySettings.scene().replace(top_k=4)
    assert MemorySettings.from_dict({}) == MemorySettings()
    with pytest.raises(InputError, match=r"unknown memory option\(s\) \['k'\]"):
        MemorySettings.from_dict({"k": 3})
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.top_k = 5  # type: ignore[misc]


def test_every_field_has_its_help_and_the_cli_options_are_built_from_them():
    for f in dataclasses.fields(MemorySettings):
        assert len(f.metadata["help"]) > 20 and f.metadata["flag"].startswith("--")
    assert MemorySettings.help("top_k").startswith("fuse the K best supports")
    assert MemorySettings.default("rerank_n") == 10
    p = argparse.ArgumentParser()
    add_memory_args(p)
    flags = {a.option_strings[0]: a for a in p._actions if a.option_strings and a.dest != "help"}
    assert set(flags) == {
        "--top-k",
        "--fusion",
        "--views",
        "--rerank",
        "--rerank-n",
        "--views-per-entry",
        "--keep-absent",
    }
    assert flags["--views-per-entry"].default == 1 and flags["--views-per-entry"].type is int
    assert flags["--fusion"].choices == FUSION_RULES and flags["--top-k"].default == 2
    assert flags["--top-k"].help == MemorySettings.help("top_k") + " (default 2)"
    assert memory_settings(p.parse_args([])) == MemorySettings()
    assert memory_settings(p.parse_args(["--top-k", "5", "--rerank", "sim"])) == MemorySettings(top_k=5, rerank="sim")
    assert memory_settings(p.parse_args(["--views-per-entry", "2"])) == MemorySettings(views_per_entry=2)
    with pytest.raises(InputError, match="--top-k must be at least 1"):
        memory_settings(p.parse_args(["--top-k", "0"]))
    assert memory_settings(p.parse_args(["--keep-absent"])).keep_absent is True
    assert memory_settings(p.parse_args(["--keep-absent", "--no-keep-absent"])).keep_absent is False
    # the scene commands: their own defaults and --vote-k
    q = argparse.ArgumentParser()
    add_memory_args(q, defaults=MemorySettings.scene(), scene=True)
    assert memory_settings(q.parse_args([]), MemorySettings.scene()) == MemorySettings.scene()
    assert memory_settings(q.parse_args(["--vote-k", "7"]), MemorySettings.scene()).vote_k == 7


def test_the_protocol_names_the_settings_as_its_result_files_do():
    assert MemorySettings().protocol_name() == "rerank=qt,n=10,k=2,views=both,distinct"
    assert MemorySettings.scene().protocol_name() == "k=3,rule=weighted,views=original"
    assert (
        MemorySettings(fusion="vote", descriptor="cls").protocol_name()
        == "rerank=qt,n=10,k=2,views=both,distinct,fuse=vote,desc=cls"
    )
    # every view may be fused: the names from before the option
    assert MemorySettings(views_per_entry=2).protocol_name() == "rerank=qt,n=10,k=2,views=both"
    # a cap that changes nothing (one view, or one support fused) keeps the old name
    assert MemorySettings(top_k=1).protocol_name() == "rerank=qt,n=10,k=1,views=both"
    assert MemorySettings(views="original", rerank="sim").protocol_name() == "k=2,rule=mean,views=original"
    assert setting_name(3, "max", "both", views_per_entry=1) == "k=3,rule=max,views=both,distinct"
    assert setting_name(1, "max", "both", descriptor="cls") == "k=1,rule=max,views=both,desc=cls"
    assert setting_name(2, "mean", "both", "cycle", "all") == "rerank=cycle,n=all,k=2,views=both"
