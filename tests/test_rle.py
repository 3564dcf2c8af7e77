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


@pytest.mark.parametrize(
    "bad,match",
    [
        ({"size": [2, 2], "counts": [1, 2]}, "sum to 3"),
        ({"size": [2], "counts": [4]}, "size must be"),
        ({"counts": "13"}, "'size'"),
        ({"size": [2, 2], "counts": "1\x7f"}, "invalid character"),
        ({"size": [2, 2], "counts": 5}, "string or a list"),
    ],
)
def test_bad_rle(bad, match):
    with pytest.raises(InputError, match=match):
        rle.decode(bad)


# ---------------------------------------------------------------- hostile counts and sizes

_WRAPPING = [12288, 2**62, 2**62, 2**62, 2**62]  # wraps an int64 sum back to 96 * 128


@pytest.mark.slow  # a Python subprocess (imports torch): seconds
def test_wrapping_counts_do_not_crash_the_process():
    """Counts whose int64 sum wraps to H * W made numpy write past its buffer (a segfault):
    the decoder runs in a subprocess, which must exit normally with an InputError."""
    import subprocess
    import sys

    code = (
        "import sys\nfrom affcorrs import rle\nfrom affcorrs.errors import InputError\n"
        f"for c in ({_WRAPPING!r}, [2**63 - 1, 2**63 - 1, 2, 12286]):\n"
        "    try:\n        rle.decode({'size': [96, 128], 'counts': c})\n"
        "    except InputError as e:\n        print('InputError:', e.message)\n"
        "    else:\n        sys.exit(5)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    assert r.stdout.count("InputError: RLE counts sum to more than H * W = 12288") == 2, r.stdout


@pytest.mark.parametrize(
    "rle_in,match",
    [
        ({"size": [96, 128], "counts": [10**30]}, "sum to more than"),
        ({"size": [96, 128], "counts": [-5, 12293]}, "negative"),
        ({"size": [96, 128], "counts": [0] * 20000}, "20,000 counts for a mask of 12,288 pixels"),
        ({"size": [10**9, 10**9], "counts": [10**18]}, "over the limit"),
        ({"size": [2**40, 0], "counts": [0]}, None),  # zero pixels: an empty mask, no allocation
        ({"size": [96, 128], "counts": "0" + "\x6f" * 40}, "too large"),  # one count of 200 bits
        ({"size": [96, 128], "counts": "PP?"}, "is 15360, outside 0"),
        ({"size": [96, 128], "counts": [1.5, 12286.5]}, "list of integers"),
        ({"size": [True, 5], "counts": [5]}, "size must be"),
    ],
)
def test_hostile_rle_is_an_input_error(rle_in, match):
    if match is None:
        assert rle.decode(rle_in).shape == (2**40, 0)
        return
    with pytest.raises(InputError, match=match):
        rle.decode(rle_in)


def test_max_pixels_is_a_parameter():
    m = np.ones((10, 10), bool)
    with pytest.raises(InputError, match="over the limit of 99"):
        rle.decode(rle.encode(m), max_pixels=99)
    assert rle.decode(rle.encode(m), max_pixels=100).all()


@pytest.mark.slow
def test_fuzzed_rle_never_raises_anything_but_input_error():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    ints = st.one_of(st.integers(-5, 200), st.integers(-(2**70), 2**70))
    counts = st.one_of(st.lists(ints, max_size=30), st.text(max_size=60))
    size = st.lists(st.one_of(st.integers(-3, 20), st.integers(0, 2**40)), min_size=0, max_size=3)

    @given(size=size, counts=counts)
    @settings(max_examples=400, deadline=None, derandomize=True, database=None)
    def run(size, counts):
        try:
            m = rle.decode({"size": size, "counts": counts})
        except InputError:
            return
        assert m.shape == tuple(size) and m.dtype == bool
        assert rle.to_counts(m) == rle.to_counts(rle.decode(rle.encode(m)))

    run()
