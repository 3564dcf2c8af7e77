"""How torch's worker threads wait: passive by default, so that a busy machine stays usable.

torch's CPU kernels run on an OpenMP thread pool (GNU libgomp in the PyPI wheels). Between
parallel regions libgomp's threads spin for a while before they sleep. On a machine whose cores
are all taken -- two affcorrs processes, a labelling pool, a simulator beside a service -- the
spinning threads take the cores from the threads doing the work, and short kernels (k-means'
``index_add_``, ``cdist``) become tens of times slower. ``OMP_WAIT_POLICY=PASSIVE`` makes idle
threads sleep at once. libgomp reads the variable when it is loaded (``import torch``), so
:func:`default_wait_policy` sets it, unless the user has, before affcorrs imports torch; a
process that imported torch first keeps whatever it started with. ``bench/bench_threads.py``
measures both policies on a quiet and a busy machine (docs/performance.md).
"""

from __future__ import annotations

import os
import sys

__all__ = ["WAIT_POLICY_ENV", "AFFCORRS_WAIT_POLICY", "default_wait_policy", "wait_policy"]

#: the OpenMP variable (read by libgomp when torch loads it)
WAIT_POLICY_ENV = "OMP_WAIT_POLICY"
#: what affcorrs sets when the user has not set :data:`WAIT_POLICY_ENV`
AFFCORRS_WAIT_POLICY = "PASSIVE"

# what default_wait_policy found, once: the policy libgomp reads (or has read) and who set it
_found: dict[str, str] | None = None


def default_wait_policy() -> None:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` when it is unset and torch is not imported yet, and note
    the policy in effect (called once, by ``import affcorrs``, before any torch import)."""
    global _found
    if _found is not None:
        return
    value = os.environ.get(WAIT_POLICY_ENV, "")
    if value:
        _found = {"policy": value.upper(), "set_by": "user"}
    elif "torch" in sys.modules:  # libgomp has read the environment of the process's start already
        _found = {"policy": "libgomp default (spin, then sleep)", "set_by": "nobody"}
    else:
        os.environ[WAIT_POLICY_ENV] = AFFCORRS_WAIT_POLICY
        _found = {"policy": AFFCORRS_WAIT_POLICY, "set_by": "affcorrs"}


def wait_policy() -> dict[str, str]:
    """The wait policy of this process's torch threads as it was when affcorrs was imported (what
    libgomp reads), for ``affcorrs info`` and provenance: ``{"policy": PASSIVE | ACTIVE | libgomp
    default, "set_by": user | affcorrs | nobody}``."""
    default_wait_policy()
    assert _found is not None  # set by default_wait_policy
    return dict(_found)


default_wait_policy()  # on import, which affcorrs/__init__.py makes first
