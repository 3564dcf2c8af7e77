"""What a Ray actor's errors become in the driver (no Ray needed: the wrapping is Ray's repr)."""

from __future__ import annotations

import pytest

from affcorrs.errors import LibraryChanged, WorkerSetupError
from affcorrs.label.ray_engine import RayLabeller, _failure


class _Changing:
    def label(self, image, supports):
        raise LibraryChanged("library 'lib' changed during the run (generation 3 -> 4)", "rerun")


def test_an_actor_whose_library_changed_fails_the_run_with_library_changed() -> None:
    actor = object.__new__(RayLabeller)
    actor.error, actor.labeller = None, _Changing()
    with pytest.raises(RuntimeError) as ei:
        actor({"image": ["/c/a.png"], "supports": ['["auto"]']})
    wrapped = RuntimeError(f"ray.exceptions.RayTaskError(RuntimeError): {ei.value!r}")  # as Ray reports it
    err = _failure(wrapped)
    assert type(err) is LibraryChanged
    assert err.message == "library 'lib' changed during the run (generation 3 -> 4)" and err.hint == "rerun"


def test_an_actor_set_up_error_stays_a_worker_set_up_error() -> None:
    actor = object.__new__(RayLabeller)
    actor.error = {"message": "no weights", "hint": "install them", "kind": "setup"}
    with pytest.raises(RuntimeError) as ei:
        actor({"image": [], "supports": []})
    err = _failure(ei.value)
    assert type(err) is WorkerSetupError and err.message == "no weights"
