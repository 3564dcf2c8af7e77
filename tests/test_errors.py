"""The errors' shared pieces: :func:`affcorrs.errors.clip` and BusyError's Retry-After."""

from __future__ import annotations

from affcorrs.errors import CLIP_CHARS, AffCorrsError, BusyError, clip


def test_clip_cuts_long_text_with_an_ellipsis():
    assert clip("short") == "short"
    assert clip("x" * CLIP_CHARS) == "x" * CLIP_CHARS
    cut = clip("x" * 5000)
    assert cut == "x" * (CLIP_CHARS - 3) + "..." and len(cut) == CLIP_CHARS
    assert clip(repr("abcdefghij"), 8) == "'abcd..."


def test_busy_error_is_an_affcorrs_error_with_at_least_one_second():
    e = BusyError("busy", "retry", retry_after=0)
    assert isinstance(e, AffCorrsError) and e.retry_after == 1 and e.hint == "retry"
    assert BusyError("busy", retry_after=7.2).retry_after == 7
