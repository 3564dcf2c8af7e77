"""What the service shows of its machine: names, never paths.

Every message and every provenance the service answers passes through a :class:`Redactor`:
the library folder becomes its folder name, a weights file its file name (the provenance also
carries its sha256), and any other absolute path (one under a top-level folder of this
machine, with a name below it) its last part. Messages also have each run of more than
:data:`~affcorrs.errors.CLIP_CHARS` non-space characters cut (:func:`~affcorrs.errors.clip`:
an echoed name, a pasted blob) and their whole length bounded.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..errors import CLIP_CHARS, clip

__all__ = ["MESSAGE_CHARS", "Redactor", "public_weights"]

#: the longest message or hint the service answers
MESSAGE_CHARS = 400
_LONG_RUN = re.compile(r"\S{" + str(CLIP_CHARS + 1) + ",}")
_PATH_END = r"(?![\w.+-])"  # a path ends where no name character follows


def _top_folders() -> list[str]:
    try:
        names = [d for d in os.listdir("/") if os.path.isdir("/" + d)]
    except OSError:
        names = []
    return sorted({*names, "home", "tmp", "usr", "var", "opt", "root", "etc", "srv", "mnt", "media"}, key=len)[::-1]


class Redactor:
    """Paths out of the service's answers.

    Args:
        named: absolute or relative paths (the library folder, the weights file) -> the name
            shown for them; a path inside one is shown from that name on (``lib/entries/x``).
    """

    def __init__(self, named: Mapping[str | os.PathLike, str]) -> None:
        forms: dict[str, str] = {}
        for p, name in named.items():
            s = os.fspath(p)
            for form in (s, os.path.abspath(s), os.path.realpath(s)):
                if os.path.isabs(form) and form.rstrip("/"):
                    forms[form.rstrip("/")] = name
        self._known = [
            (re.compile(re.escape(form) + _PATH_END), name)
            for form, name in sorted(forms.items(), key=lambda kv: -len(kv[0]))
        ]
        tops = "|".join(re.escape(t) for t in _top_folders())
        # an absolute path: "/" not inside a word, URL or base64, then a top-level folder
        self._abs = re.compile(r"(?<![\w.+/:-])/(?:" + tops + r")/[^\s'\"(),;:]+")

    def path_free(self, text: str) -> str:
        """``text`` with the known paths named and any other absolute path cut to its last part."""
        if "/" not in text:
            return text
        for pattern, name in self._known:
            text = pattern.sub(lambda _m, n=name: n, text)
        return self._abs.sub(lambda m: Path(m[0].rstrip("/")).name or m[0], text)

    def message(self, text: str | None) -> str | None:
        """An error message or hint as answered: :meth:`path_free`, long runs cut, at most
        :data:`MESSAGE_CHARS` characters."""
        if text is None:
            return None
        text = _LONG_RUN.sub(lambda m: clip(m[0]), self.path_free(str(text)))
        return clip(text, MESSAGE_CHARS)

    def json(self, value: Any) -> Any:
        """``value`` (JSON: dicts, lists, scalars) with :meth:`path_free` on every string and key."""
        if isinstance(value, str):
            return self.path_free(value)
        if isinstance(value, Mapping):
            return {self.path_free(str(k)): self.json(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [self.json(v) for v in value]
        return value


def public_weights(info: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """A provenance's ``weights`` (:meth:`affcorrs.backbones.weights.WeightsInfo.to_dict`) as the
    service shows it: ``path`` and ``converted_path`` become ``name`` and ``converted_name`` (the
    file names); the rest (source, sha256, pretrained) is kept."""
    if info is None:
        return None
    out: dict[str, Any] = {}
    for k, v in info.items():
        if k in ("path", "converted_path"):
            out[k.replace("path", "name")] = None if v is None else Path(str(v)).name
        else:
            out[k] = v
    return out
