"""Errors raised at affcorrs' public boundaries.

Every error carries a message naming the offending input and a ``hint`` saying how
to fix it. This module is the one home of every error class; the packages re-export the ones
their callers catch (``affcorrs.library.LibraryError`` is this module's).  The CLI turns any :class:`AffCorrsError` into one line on stderr and
exit code 2; library users can catch the specific subclasses.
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


class LibraryChanged(LibraryError):
    """A support taken from one state of a library was removed or replaced while in use: the
    library's generation moved on (:meth:`affcorrs.library.Library.state`). Retrying works on
    the new state."""


class LabelWriteError(AffCorrsError):
    """``affcorrs label`` could not write its table or provenance into the output folder (the
    labelled rows are kept in its ``chunks/``)."""
