"""MkDocs hook: the CLI reference page, generated from ``xaiframe.cli.build_parser()`` at build time.

``docs/cli.md`` holds an introduction and the markers ``<!-- cli-reference -->`` ... ``<!-- /cli-reference -->``
(between them, a note for readers of the bare file); this hook replaces the markers and what is between them
with the top-level usage and every subcommand's full ``--help`` (the parser's own text, the subparsers walked
recursively), so the page cannot drift from the code. A page without the markers, or a parser without
subcommands, fails the build. Registered under ``hooks:`` in ``mkdocs.yml``.
"""
from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Iterator

from mkdocs.exceptions import PluginError

PAGE = "cli.md"
MARKER = "<!-- cli-reference -->"
END_MARKER = "<!-- /cli-reference -->"
WIDTH = 100  # columns argparse wraps the help text to (it reads $COLUMNS)


@contextlib.contextmanager
def _environment(**values: str) -> Iterator[None]:
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, str, argparse.ArgumentParser]]:
    """(name, one-line help, parser) of each subcommand, in the order ``--help`` lists them."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            seen: set[int] = set()
            for name, sub in action.choices.items():
                if id(sub) in seen:  # an alias of a command already listed
                    continue
                seen.add(id(sub))
                out.append((name, helps.get(name, ""), sub))
    return out


def _walk(parser: argparse.ArgumentParser, depth: int = 0) -> Iterator[tuple[int, str, argparse.ArgumentParser]]:
    for name, help_text, sub in _subcommands(parser):
        yield depth, help_text, sub
        yield from _walk(sub, depth + 1)


def _fence(text: str) -> str:
    return "```text\n" + text.rstrip() + "\n```\n"


def render() -> str:
    """The generated Markdown: the command list, ``xaiframe --help`` and one section per (sub)command."""
    try:
        from xaiframe.cli import build_parser
    except ImportError as exc:  # pragma: no cover - the docs are built from an installed checkout
        raise PluginError(f"cli_reference: cannot import xaiframe.cli ({exc}); run `pip install -e .` first")
    with _environment(COLUMNS=str(WIDTH), NO_COLOR="1"):
        parser = build_parser()
        commands = list(_walk(parser))
        if not commands:
            raise PluginError("cli_reference: build_parser() has no subcommands")
        parts = ["## Commands\n", "| command | what |", "| --- | --- |"]
        for depth, help_text, sub in commands:
            anchor = sub.prog.replace(" ", "-")
            one_line = " ".join(help_text.replace("%%", "%").split()).replace("|", "\\|")
            parts.append(f"| [`{sub.prog}`](#{anchor}) | {one_line} |")
        parts += ["", "## `xaiframe`\n", _fence(parser.format_help())]
        for depth, help_text, sub in commands:
            anchor = sub.prog.replace(" ", "-")
            level = "#" * min(2 + depth, 6)
            parts += [f"{level} `{sub.prog}` {{ #{anchor} }}\n", _fence(sub.format_help())]
    return "\n".join(parts) + "\n"


def on_page_markdown(markdown: str, page, config, files) -> str:
    if page.file.src_uri != PAGE:
        return markdown
    start, end = markdown.find(MARKER), markdown.find(END_MARKER)
    if start < 0 or end < start:
        raise PluginError(f"cli_reference: {PAGE} has lost its markers {MARKER!r} ... {END_MARKER!r}")
    return markdown[:start] + render() + markdown[end + len(END_MARKER):]
