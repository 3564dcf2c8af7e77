"""What the service shows of its machine (:mod:`affcorrs.serve.public`): names, not paths."""

from __future__ import annotations

from affcorrs.serve.public import MESSAGE_CHARS, Redactor, public_weights


def test_known_paths_become_their_names():
    r = Redactor({"/srv/x/lib": "lib", "/srv/w/tiny.pth": "tiny.pth"})
    assert r.path_free("no support 'a' in the library /srv/x/lib") == "no support 'a' in the library lib"
    assert r.path_free("entry /srv/x/lib/entries/mug.1f: bad") == "entry lib/entries/mug.1f: bad"
    assert r.path_free("/srv/w/tiny.pth (sha256 ab12...)") == "tiny.pth (sha256 ab12...)"
    assert r.path_free("/srv/x/library2/y") == "y"  # not the library: another path, cut to its last part


def test_other_absolute_paths_keep_their_last_part_and_api_paths_stay():
    r = Redactor({})
    assert r.path_free("cache /root/.cache/affcorrs/f/ab.safetensors: bad") == "cache ab.safetensors: bad"
    assert r.path_free("['/home/u/a.png', '/tmp/q/b c']") == "['a.png', 'b c']"
    for kept in (
        "POST /v1/supports, see /openapi.json",
        "http://127.0.0.1:8765/tmp/a/b",
        "iVBOR/tmp/abc+/usr/x",
        "'/tmp'",
    ):
        assert r.path_free(kept) == kept


def test_relative_library_folder_is_known_by_its_absolute_form(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = Redactor({"lib": "lib"})
    assert r.path_free(f"library {tmp_path}/lib is not a folder") == "library lib is not a folder"


def test_messages_cut_long_runs_and_their_length():
    r = Redactor({})
    m = r.message("support name '" + "a" * 5000 + "' is not valid")
    assert m == "support name '" + "a" * 76 + "... is not valid"  # the run from the quote on: 80 characters
    assert len(r.message("a b " * 1000)) == MESSAGE_CHARS and r.message(None) is None


def test_json_walks_strings_and_keys():
    r = Redactor({"/srv/x/lib": "lib"})
    got = r.json({"library": "/srv/x/lib", "l": ["/home/u/a.png", 3, None, {"/tmp/k/v": True}], "n": 1.5})
    assert got == {"library": "lib", "l": ["a.png", 3, None, {"v": True}], "n": 1.5}


def test_public_weights_names_files_and_keeps_sha256():
    w = {"source": "file", "path": "/srv/w/tiny.pth", "sha256": "ab" * 32, "pretrained": True}
    assert public_weights(w) == {"source": "file", "name": "tiny.pth", "sha256": "ab" * 32, "pretrained": True}
    conv = {**w, "converted_path": "/c/x.safetensors", "converted_sha256": "cd"}
    assert public_weights(conv)["converted_name"] == "x.safetensors" and "converted_path" not in public_weights(conv)
    rnd = {"source": "random", "path": None, "sha256": None, "pretrained": False}
    assert public_weights(rnd)["name"] is None and public_weights(None) is None
