"""A griffe extension for the API pages: the docstrings give shapes and units in brackets,
``x [N, 2] [m]``, which Markdown would read as a reference link ``[N, 2][m]`` (and
mkdocs-autorefs as a cross-reference to ``m``). The second bracket of such a pair is
escaped, so the text renders as written."""

from __future__ import annotations

import re

import griffe

_PAIR = re.compile(r"\](\s?)\[")


class BracketPairs(griffe.Extension):
    """Escape ``[`` where it follows ``]`` (optionally after one space) in every docstring."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = _PAIR.sub(r"]\1\\[", obj.docstring.value)
