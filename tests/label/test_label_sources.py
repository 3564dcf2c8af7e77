"""``--images DIR | GLOB | LIST.txt | FILE.parquet`` -> image paths."""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from affcorrs.errors import InputError
from affcorrs.label.sources import image_paths


@pytest.fixture()
def tree(tmp_path: Path) -> Path:
    """images/{a.png, b.JPG, notes.txt, .hidden.png, sub/c.jpeg, .cache/d.png, out/masks/m.png}"""
    root = tmp_path / "images"
    for rel in ("a.png", "b.JPG", "notes.txt", ".hidden.png", "sub/c.jpeg", ".cache/d.png", "out/masks/m.png"):
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    return root


def test_folder_recursive_sorted_images_only(tree: Path) -> None:
    got = image_paths(tree, exclude=[tree / "out"])
    assert got == [str(tree / "a.png"), str(tree / "b.JPG"), str(tree / "sub" / "c.jpeg")]
    assert str(tree / "out" / "masks" / "m.png") in image_paths(tree)  # only the excluded folder is left out


def test_glob_matches_any_suffix(tree: Path) -> None:
    assert image_paths(str(tree / "*.txt")) == [str(tree / "notes.txt")]
    assert image_paths(str(tree / "**" / "*.jpeg")) == [str(tree / "sub" / "c.jpeg")]


def test_list_relative_to_its_folder_comments_duplicates_and_missing(tree: Path, monkeypatch) -> None:
    listing = tree.parent / "list.txt"
    listing.write_text(f"# my corpus\nimages/b.JPG\n\n  images/a.png  \n{tree / 'b.JPG'}\nimages/gone.png\n")
    monkeypatch.chdir(tree / "sub")  # relative entries do not depend on the working folder
    got = image_paths(listing)
    assert got == [str(tree / "b.JPG"), str(tree / "a.png"), str(tree / "gone.png")]  # file order, b once, gone kept


def test_parquet_image_column(tree: Path) -> None:
    table = tree.parent / "corpus.parquet"
    pq.write_table(pa.table({"image": ["images/a.png", str(tree / "sub" / "c.jpeg")], "label": [1, 2]}), table)
    assert image_paths(table) == [str(tree / "a.png"), str(tree / "sub" / "c.jpeg")]


def test_single_image_file(tree: Path) -> None:
    assert image_paths(tree / "a.png") == [str(tree / "a.png")]


def test_paths_are_absolute_without_resolving_links(tree: Path, tmp_path: Path) -> None:
    link = tmp_path / "links"
    link.mkdir()
    os.symlink(tree / "a.png", link / "x.png")
    os.symlink(tree / "a.png", link / "y.png")
    assert image_paths(link) == [str(link / "x.png"), str(link / "y.png")]  # two names, two images


@pytest.mark.parametrize(
    "make, needle",
    [
        (lambda d: d / "nope", "no such file or folder"),
        (lambda d: str(d / "*.gif"), "no images found in the glob"),
        (lambda d: d / "empty", "no images found in the folder"),
        (lambda d: d / "empty.txt", "no images found in the image list"),
        (lambda d: d / "nocol.parquet", "has no column 'image'"),
        (lambda d: d / "ints.parquet", "column 'image' is int64"),
        (lambda d: d / "nulls.parquet", "row(s) of column 'image' are empty"),
        (lambda d: d / "broken.parquet", "is not a readable parquet file"),
        (lambda d: "  ", "--images is empty"),
    ],
)
def test_bad_specs_name_the_problem(tmp_path: Path, make, needle: str) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.md").write_text("no images")
    (tmp_path / "empty.txt").write_text("# nothing\n\n")
    pq.write_table(pa.table({"path": ["a.png"]}), tmp_path / "nocol.parquet")
    pq.write_table(pa.table({"image": [1, 2]}), tmp_path / "ints.parquet")
    pq.write_table(pa.table({"image": ["a.png", None]}), tmp_path / "nulls.parquet")
    (tmp_path / "broken.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(InputError) as ei:
        image_paths(make(tmp_path))
    assert needle in ei.value.message and ei.value.hint
