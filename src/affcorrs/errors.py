"""Errors raised at affcorrs' public boundaries.

Every error carries a message naming the offending input and a ``hint`` saying how
to fix it. This module is the one home of every error class; the packages re-export the ones
their callers catch (``affcorrs.library.LibraryError`` is this module's).  The CLI turns any :class:`AffCorrsError` into one line on stderr and
exit code 2; library users can catch the specific subclasses.  :func:`clip` is how a message
shows a value it did not choose (cut, so a 5000-character name does not make a 5000-character
message).
"""

from __future__ import annotations


class AffCorrsError(Exception):
    """Base class: a problem with the user's input or environment, not a bug."""

    def __init__(self, message: str, hint: str | None = None) -> None:
        self.message = message
        self.hint = hint
        super().__init__(message if hint is None else f"{message}\n  fix: {hint}")


class InputError(AffCorrsError, ValueError):
    """An image, mask, depth map or keypoint list that cannot be used."""


class ConfigError(AffCorrsError, ValueError):
    """An unknown key, a bad value or an unreadable config file."""


class WeightsError(AffCorrsError, FileNotFoundError):
    """Missing, unreadable or mismatched model weights."""


class DatasetError(AffCorrsError, ValueError):
    """A benchmark folder or sample that does not follow the expected layout."""


class SkillError(AffCorrsError, ValueError):
    """A skill cannot act on a part: empty region, too few valid depth points, unknown skill."""


class CRFUnavailableError(AffCorrsError):
    """The dense CRF was requested but ``pydensecrf`` cannot be imported."""


class LibraryError(AffCorrsError, ValueError):
    """A library that cannot be used, or an entry that is missing, malformed or tampered with."""


class NotFoundError(LibraryError, KeyError):
    """No support of that name."""

    def __str__(self) -> str:  # KeyError would quote the message
        return self.message


class ExistsError(LibraryError):
    """A support of that name exists already."""


class EvalSettingsError(InputError):
    """An eval output folder holds results of a run with other settings."""


class LabelSettingsError(InputError):
    """A labelling output folder holds labels of another set-up (model, weights, config or code)."""


class WorkerSetupError(AffCorrsError):
    """A labelling worker could not build the same model and supports as the run's driver."""


class BusyError(AffCorrsError):
    """The service cannot take the request now: its queue for the model is full, or the request
    waited for the model past its time limit (the service answers 503 with ``Retry-After``).

    Attributes:
        retry_after: whole seconds after which a retry may be taken (at least 1).
    """

    def __init__(self, message: str, hint: str | None = None, retry_after: int = 1) -> None:
        super().__init__(message, hint)
        self.retry_after = max(1, int(retry_after))


#: how many characters of a user-supplied value a message shows (:func:`clip`)
CLIP_CHARS = 80


def clip(text: str, limit: int = CLIP_CHARS) -> str:
    """``text`` cut to at most ``limit`` characters, ending in ``...`` when cut: how a message
    shows a value it did not choose (a name, a header), e.g. ``clip(repr(name))``."""
    return text if len(text) <= limit else text[: max(0, limit - 3)] + "..."


class LibraryChanged(LibraryError):
    """A support taken from one state of a library was removed or replaced while in use: the
    library's generation moved on (:meth:`affcorrs.library.Library.state`). Retrying works on
    the new state."""


class LabelWriteError(AffCorrsError):
    """``affcorrs label`` could not write its table or provenance into the output folder (the
    labelled rows are kept in its ``chunks/``)."""


class StorageError(AffCorrsError):
    """An object-storage URL (``s3://bucket/prefix``) that cannot be read or written: a missing
    bucket, refused credentials, an unreachable endpoint (the message names the URL, never a
    key)."""
