"""UMD_i pairs in the order the harness runs them, grouped by support, split over workers."""

from __future__ import annotations

from collections import OrderedDict, defaultdict
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from ..datasets import umdi

__all__ = ["group_by_support", "order_pairs", "split_groups"]

#: a support group: the support's name and its (target, affordance) items
Group = tuple[str, list[tuple[str, str]]]


def order_pairs(pairs: Sequence[umdi.Pair]) -> list[umdi.Pair]:
    """Interleave the pairs round-robin over the affordances (label-channel order).

    Within an affordance the :func:`umdi.enumerate_pairs` order is kept.  Any prefix
    (``--limit N``) therefore covers every affordance early, and a longer prefix always
    contains a shorter one (so resuming with a larger limit only adds pairs).
    """
    by_aff: dict[str, list[umdi.Pair]] = defaultdict(list)
    for p in pairs:
        by_aff[p.affordance].append(p)
    lists = [by_aff[a] for a in umdi.AFFORDANCES if by_aff.get(a)]
    out: list[umdi.Pair] = []
    for i in range(max((len(x) for x in lists), default=0)):
        out.extend(x[i] for x in lists if i < len(x))
    return out


def group_by_support(keys: Iterable[tuple[str, str, str]]) -> OrderedDict[str, list[tuple[str, str]]]:
    groups: OrderedDict[str, list[tuple[str, str]]] = OrderedDict()
    for s, t, a in sorted(keys):
        groups.setdefault(s, []).append((t, a))
    return groups


def split_groups(
    groups: Mapping[str, list[tuple[str, str]]], classes: Mapping[str, str], n: int
) -> list[list[tuple[str, list[tuple[str, str]]]]]:
    """Split support groups into ``n`` chunks, keeping each object class together.

    Greedy longest-processing-time assignment on the number of pairs per class.
    """
    by_cls: dict[str, list[tuple[str, list[tuple[str, str]]]]] = defaultdict(list)
    for s, items in groups.items():
        by_cls[classes[s]].append((s, items))
    units = sorted(by_cls.values(), key=lambda u: -sum(len(i) for _, i in u))
    chunks: list[list[tuple[str, list[tuple[str, str]]]]] = [[] for _ in range(n)]
    load = [0] * n
    for u in units:
        k = int(np.argmin(load))
        chunks[k].extend(u)
        load[k] += sum(len(i) for _, i in u)
    return [sorted(c) for c in chunks if c]
