"""COCO RLE without pycocotools: round trips, both counts forms, errors."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs import rle
from affcorrs.errors import InputError


@pytest.mark.parametrize("seed", range(5))
def test_round_trip_random_masks(seed):
    rng = np.random.default_rng(seed)
    h, w = rng.integers(1, 60, 2)
    m = rng.random((h, w)) < rng.random()
    enc = rle.encode(m)
    assert enc["size"] == [h, w] and isinstance(enc["counts"], str)
    assert np.array_equal(rle.decode(enc), m)
    assert np.array_equal(rle.decode({"size": [h, w], "counts": rle.to_counts(m)}), m)


def test_known_values():
    m = np.array([[0, 1], [1, 1]], bool)  # column-major: 0 1 1 1
    assert rle.to_counts(m) == [1, 3] and rle.encode(m)["counts"] == "13"
    assert rle.to_counts(np.ones((2, 2), bool)) == [0, 4]
    big = np.zeros((100, 100), bool)
    big[10:90, 20:80] = True  # long runs and negative differences exercise the 5-bit groups
    assert np.array_equal(rle.decode(rle.encode(big)), big)


@pytest.mark.parametrize("bad,match", [
    ({"size": [2, 2], "counts": [1, 2]}, "sum to 3"),
    ({"size": [2], "counts": [4]}, "size must be"),
    ({"counts": "13"}, "'size'"),
    ({"size": [2, 2], "counts": "1\x7f"}, "invalid character"),
    ({"size": [2, 2], "counts": 5}, "string or a list"),
])
def test_bad_rle(bad, match):
    with pytest.raises(InputError, match=match):
        rle.decode(bad)
