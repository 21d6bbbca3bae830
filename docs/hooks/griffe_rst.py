"""Griffe extension for the API reference: the docstrings' reST inline markup, shown as Markdown.

The docstrings are written for reading in the source and with ``help()``: Sphinx roles
(``:func:`name```, ``:class:`~pkg.Name```) and ``::`` before a literal block. mkdocstrings renders
docstrings as Markdown, where those would show as ``:func:name`` and ``returns::``; this turns a role
into inline code (``~`` keeps the last component, as Sphinx does) and ``text::`` into ``text:`` (the
indented block after it is a Markdown code block already). The docstrings themselves are not changed.
Loaded by mkdocstrings' python handler (``extensions:`` in mkdocs.yml).
"""
from __future__ import annotations

import re
from typing import Any

from griffe import Extension, Object

_ROLE = re.compile(r":(?:py:)?(?:func|meth|class|mod|data|attr|exc|obj|const|type):`(~?)([^`]+?)`")
_LITERAL_MARKER = re.compile(r"(?<=\S)::[ \t]*$", re.M)
_BARE_LITERAL_MARKER = re.compile(r"^[ \t]*::[ \t]*$", re.M)


def _role(match: re.Match[str]) -> str:
    tilde, target = match.groups()
    target = target.strip()
    if "<" in target and target.endswith(">"):  # :func:`text <target>`
        target = target[: target.index("<")].strip()
    elif tilde:
        target = target.rsplit(".", 1)[-1]
    return f"`{target}`"


def markdown_of(text: str) -> str:
    text = _ROLE.sub(_role, text)
    text = _BARE_LITERAL_MARKER.sub("", text)
    return _LITERAL_MARKER.sub(":", text)


class RstInlineMarkup(Extension):
    def on_instance(self, *, obj: Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown_of(obj.docstring.value)
