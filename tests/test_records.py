"""records: the helpers beside the records (the finiteness test of tensors read from files)."""

from __future__ import annotations

import pytest
import torch

from affcorrs.records import all_finite


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
def test_all_finite_finds_one_bad_value_anywhere(dtype):
    t = torch.linspace(-1.0, 1.0, 600, dtype=dtype).reshape(20, 30)
    assert all_finite(t)
    for bad in (float("nan"), float("inf"), float("-inf")):
        for where in ((0, 0), (7, 13), (19, 29)):
            u = t.clone()
            u[where] = bad
            assert not all_finite(u), (bad, where)


def test_all_finite_an_overflowing_sum_of_finite_values_is_finite():
    big = torch.full((4,), 3.0e38, dtype=torch.float32)  # the sum is inf, every value finite
    assert not bool(torch.isfinite(big.sum()))
    assert all_finite(big)
    big[2] = float("nan")
    assert not all_finite(big)
    half = torch.full((10,), 60000.0, dtype=torch.float16)  # fp16 overflows at 65504
    assert all_finite(half)


def test_all_finite_infinities_of_both_signs_are_caught():
    t = torch.zeros(5)
    t[1], t[3] = float("inf"), float("-inf")  # their sum is NaN
    assert not all_finite(t)


def test_all_finite_empty_is_finite_and_ints_are_refused():
    assert all_finite(torch.empty(0, 3))
    with pytest.raises(ValueError, match="float tensor"):
        all_finite(torch.zeros(3, dtype=torch.int64))
