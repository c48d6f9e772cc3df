"""Sphinx directives that generate reference tables from the code, so the docs cannot disagree
with what the code checks:

``options-table`` ``module:Class``
    Every field of a dataclass built with :func:`rtalloc.core.options.option`: name, type,
    default, range or choices, and meaning (the metadata :func:`check_dataclass` validates).
``campaign-keys``
    Every table and key a campaign spec accepts (the lists ``rtalloc.campaign.spec`` checks
    keys against).
``cli-help`` ``module:function``
    The ``--help`` of an argparse parser and of each of its sub-commands, exactly as printed
    (a section per command, so each has an anchor).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import math
from typing import Any

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.util.docutils import SphinxDirective


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _range(meta: dict[str, Any]) -> str:
    if "choices" in meta:
        return ", ".join(f"``{c}``" for c in meta["choices"])
    lo, hi = meta.get("range", (None, None))
    if lo is None and hi is None:
        return ""

    def show(v: float | None, inf: str) -> str:
        return inf if v is None or (isinstance(v, float) and math.isinf(v)) else f"{v:g}"

    return f"{show(lo, '-inf')} .. {show(hi, 'inf')}"


def _table(header: list[str], rows: list[list[str]], widths: str) -> list[str]:
    lines = [".. list-table::", "   :header-rows: 1", f"   :widths: {widths}", ""]
    for row in [header, *rows]:
        lines.append(f"   * - {_cell(row[0])}")
        lines += [f"     - {_cell(c)}" for c in row[1:]]
    return lines


class OptionsTable(SphinxDirective):
    required_arguments = 1

    def run(self) -> list[nodes.Node]:
        module, _, name = self.arguments[0].partition(":")
        cls = getattr(importlib.import_module(module), name)
        rows = []
        for f in dataclasses.fields(cls):
            meta = dict(f.metadata)
            if "doc" not in meta:
                continue
            default = f.default if f.default is not dataclasses.MISSING else "(computed)"
            rows.append([f"``{f.name}``", f"``{f.type}``", f"``{default!r}``", _range(meta),
                         meta["doc"]])  # fmt: skip
        return self._parse(_table(["option", "type", "default", "range", "meaning"], rows,
                                  "18 14 12 14 42"))  # fmt: skip

    def _parse(self, lines: list[str]) -> list[nodes.Node]:
        node = nodes.container()
        self.state.nested_parse(StringList(lines), self.content_offset, node)
        return node.children


class CampaignKeys(OptionsTable):
    required_arguments = 0

    def run(self) -> list[nodes.Node]:
        from rtalloc.campaign import spec

        rows = [[f"``[{table}]``", ", ".join(f"``{k}``" for k in keys)]
                for table, keys in spec._TABLES.items()]  # fmt: skip
        return self._parse(_table(["table", "keys"], rows, "20 80"))


class CliHelp(SphinxDirective):
    required_arguments = 1

    def run(self) -> list[nodes.Node]:
        module, _, func = self.arguments[0].partition(":")
        parser = getattr(importlib.import_module(module), func)()
        out: list[nodes.Node] = [_literal(_help(parser))]
        for name, sub in _subcommands(parser):
            section = nodes.section(ids=[nodes.make_id(f"{parser.prog} {name}")])
            section += nodes.title(text=f"{parser.prog} {name}")
            section += _literal(_help(sub))
            out.append(section)
        return out


def _literal(text: str) -> nodes.literal_block:
    block = nodes.literal_block(text, text)
    block["language"] = "text"  # as printed: no highlighting that would split the options
    return block


def _help(parser: argparse.ArgumentParser) -> str:
    # A fixed width, so that the page does not depend on the terminal that built it.
    formatter = parser.formatter_class
    parser.formatter_class = lambda prog: formatter(prog, width=100)  # type: ignore[misc]
    try:
        return parser.format_help()
    finally:
        parser.formatter_class = formatter


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return list(action.choices.items())
    return []


def setup(app: Any) -> dict[str, Any]:
    app.add_directive("cli-help", CliHelp)
    app.add_directive("options-table", OptionsTable)
    app.add_directive("campaign-keys", CampaignKeys)
    return {"parallel_read_safe": True}
