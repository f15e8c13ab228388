"""Griffe extension of the API reference (mkdocs.yml, mkdocstrings' python handler).

The docstrings are reST-flavoured: a role such as ``:class:`~unicycle_env.world.World``` is
shown as the code it names (``World``), and a paragraph ending in ``::`` (a reST literal block)
ends in ``:``. The docstrings themselves are not changed.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|obj|exc|const|ref):`([^`]+)`")
_LITERAL = re.compile(r"(\S)::[ \t]*$", re.MULTILINE)


def _code(match: re.Match) -> str:
    target = match.group(1)
    if target.startswith("~"):
        target = target[1:].rsplit(".", 1)[-1]
    return f"``{target.lstrip('.')}``"


def rest_to_markdown(text: str) -> str:
    """A docstring's reST roles as code and its ``text::`` literal-block openers as ``text:``."""
    return _LITERAL.sub(r"\1:", _ROLE.sub(_code, text))


class RestRoles(griffe.Extension):
    """Show the reST roles and literal-block openers of every docstring as Markdown."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = rest_to_markdown(obj.docstring.value)
