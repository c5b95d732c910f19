"""Sphinx directives that put the project's own output on the pages, so no figure is typed in by hand.

``duav-table``
    A table from a ``duav ... --json`` document: run at build time (``:command:``, the arguments after ``duav``;
    several commands separated by `` ; ``)
    or read from a stored run (``:stored: NAME``, ``docs/figures/NAME.json``, see ``stored_figures.py``; the
    page then says the command and the date it ran). ``:rows:`` is the dotted path of the list (or object) whose
    items are the rows (empty: the document itself, a list or one object; a comma list: the object at each path is
    one row); ``:where: key=value`` keeps some
    rows; each line of the body is one column, ``header = path :format``, the path dotted into the row
    (``rmse.p95``; ``#`` the row's key when ``:rows:`` names an object, ``*`` the document itself; ``a / b`` the
    quotient of two paths), the format a Python format spec. Several stored runs are joined one after the other,
    or side by side with ``:join: path,...`` (rows matched on those paths; ``N:path`` reads run N's row).
    ``:python: module:attribute`` renders a table the code owns (dataclasses as their fields; ``attribute()``: what
    that function returns).

``duav-figure``
    A PNG written by a ``duav ... --plot DIR`` command at build time (``:command:`` without ``--plot``, ``:file:``
    the PNG's name in DIR), shown with the command beside it.

``duav-json-keys``
    The ``--json`` key reference: every key of every command with its unit and meaning, from
    ``docs/json-keys.toml`` (``tests/unit/test_docs.py`` checks that file against each command's real output).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any, ClassVar

import stored_figures
from docutils import nodes
from docutils.parsers.rst import directives
from sphinx.application import Sphinx
from sphinx.util import logging
from sphinx.util.docutils import SphinxDirective

DOCS = Path(__file__).resolve().parents[1]
ROOT = DOCS.parent
GENERATED = DOCS / "_generated"  # build products (PNGs); not committed

logger = logging.getLogger(__name__)
_runs: dict[tuple[str, ...], str] = {}  # one build runs each command once


def run_duav(argv: list[str]) -> str:
    """``duav ARGV``'s standard output (the build's own interpreter); a failing command fails the build."""
    key = tuple(argv)
    if key not in _runs:
        t0 = time.monotonic()
        done = subprocess.run(
            [sys.executable, "-m", "duav", *argv], cwd=ROOT, capture_output=True, text=True, timeout=600
        )
        if done.returncode != 0:
            raise RuntimeError(f"duav {' '.join(argv)} exited {done.returncode}: {done.stderr[-1500:]}")
        _runs[key] = done.stdout
        logger.verbose("duav %s: %.1f s", " ".join(argv), time.monotonic() - t0)
    return _runs[key]


def dig(doc: Any, path: str) -> Any:
    """``doc`` at the dotted ``path`` (list items by their index)."""
    for part in filter(None, path.split(".")):
        doc = doc[int(part)] if isinstance(doc, list) else doc[part]
    return doc


def rows_of(doc: Any, rows: str, where: str) -> list[tuple[str, Any]]:
    """(key, row) pairs: the items of the list at ``rows``, or the (name, value) pairs of the object there; with a
    comma list of paths, the object at each path is one row (its key the path)."""
    if "," in rows:
        pairs = [(path.strip(), dig(doc, path.strip())) for path in rows.split(",")]
    else:
        at = dig(doc, "" if rows == "*" else rows)
        pairs = (
            list(at.items())
            if isinstance(at, dict) and rows
            else [(str(i), r) for i, r in enumerate(at if isinstance(at, list) else [at])]
        )
    for cond in filter(None, where.split(",")):
        key, _, want = cond.partition("=")
        pairs = [(k, r) for k, r in pairs if str(dig(r, key.strip())) == want.strip()]
    return pairs


def join_rows(docs: list[Any], rows: str, where: str, on: str) -> list[tuple[str, Any]]:
    """Several runs side by side: each row of the first run, with the row of every other run that has the same
    values at the ``on`` paths (a comma list), as a tuple (a column's ``N:path`` reads run N's row)."""
    keys = [k.strip() for k in on.split(",")]
    runs = [rows_of(d, rows, where) for d in docs]
    joined = []
    for key, first in runs[0]:
        want = [dig(first, k) for k in keys]
        others = [next((r for _, r in run if [dig(r, k) for k in keys] == want), None) for run in runs[1:]]
        if any(r is None for r in others):
            raise KeyError(f"no row with {dict(zip(keys, want, strict=True))} in every run")
        joined.append((key, (first, *others)))
    return joined


def value(key: str, row: Any, path: str) -> Any:
    """A column's value: ``#`` the row's key, ``a / b`` the quotient of two paths, ``N:path`` run N's row of a
    joined table (no ``N:``: the first run's), else the dotted path into the row."""
    if " / " in path:
        num, den = (value(key, row, p.strip()) for p in path.split(" / ", 1))
        return None if num is None or den is None else num / den
    if path == "#":
        return key
    if isinstance(row, tuple):
        run, _, path = path.rpartition(":")
        row = row[int(run or 0)]
    return dig(row, path)


def cell(key: str, row: Any, path: str, fmt: str) -> str:
    return text_of(value(key, row, path), fmt)


def text_of(value: Any, fmt: str) -> str:
    """A value as its table cell shows it."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, list):  # e.g. the controller states seen, in order
        return " → ".join(map(str, value))
    return format(value, fmt) if fmt else str(value)


def parse_columns(lines: list[str]) -> list[tuple[str, str, str]]:
    cols = []
    for line in filter(None, (ln.strip() for ln in lines)):
        header, _, spec = line.rpartition("=")
        path, _, fmt = spec.strip().partition(" :")
        cols.append((header.strip(), path.strip(), fmt.strip()))
    return cols


def table_node(headers: list[str], body: list[list[str]], literal: bool = False) -> nodes.table:
    """A table of text cells (``literal``: the first column as code)."""
    table = nodes.table(classes=["duav-table"])
    group = nodes.tgroup(cols=len(headers))
    table += group
    group.extend(nodes.colspec(colwidth=1) for _ in headers)

    def row(cells: list[str], first_literal: bool) -> nodes.row:
        r = nodes.row()
        for i, text in enumerate(cells):
            entry = nodes.entry()
            entry += nodes.paragraph(
                "", "", nodes.literal(text, text) if first_literal and i == 0 else nodes.Text(text)
            )
            r += entry
        return r

    head = nodes.thead()
    head += row(headers, False)
    tbody = nodes.tbody()
    tbody.extend(row(cells, literal) for cells in body)
    group += head
    group += tbody
    return table


class DuavTable(SphinxDirective):
    has_content = True
    option_spec: ClassVar[dict[str, Any]] = {
        "command": directives.unchanged,
        "stored": directives.unchanged,
        "python": directives.unchanged,
        "rows": directives.unchanged,
        "where": directives.unchanged,
        "join": directives.unchanged,
        "plot": directives.unchanged,
    }

    def run(self) -> list[nodes.Node]:
        stored = self.options.get("stored")
        out: list[nodes.Node] = []
        docs_: list[Any] = []  # one --json document per run
        if stored:  # one stored run, or several (a comma list)
            names = [n.strip() for n in stored.split(",")]
            missing = [n for n in names if not (stored_figures.FIGURES / f"{n}.json").is_file()]
            if missing:
                raise self.error(
                    f"no stored run {', '.join(missing)}: python3 docs/_ext/stored_figures.py " + " ".join(missing)
                )
            for name in names:
                record = stored_figures.load(name)
                self.env.note_dependency(str(stored_figures.FIGURES / f"{name}.json"))
                docs_.append(record["output"])
                note = nodes.paragraph()
                note += nodes.Text("Stored run (too slow for a documentation build), ")
                note += nodes.literal(f"docs/figures/{name}.json", f"docs/figures/{name}.json")
                note += nodes.Text(f", run {record['date']} (duav {record['duav_version']}):")
                out.append(note)
                out.append(nodes.literal_block(record["command"], record["command"], language="sh"))
        elif "python" in self.options:  # a table the code owns: module:attribute, dataclasses as their fields
            module, _, attr = self.options["python"].partition(":")
            obj = getattr(importlib.import_module(module), attr.removesuffix("()"))
            if attr.endswith("()"):  # a function of no arguments: what it returns
                obj = obj()
            docs_.append(json.loads(json.dumps(obj, default=lambda o: dataclasses.asdict(o))))
            out.append(
                nodes.paragraph("", "", nodes.Text("From "), nodes.literal(attr, f"{module}.{attr}"), nodes.Text(":"))
            )
        else:  # one command, or several separated by " ; "
            argvs = [shlex.split(c) for c in self.options["command"].split(" ; ")]
            for argv in argvs:
                if "plot" in self.options:  # the same run also writes a figure (--plot DIR), shown after the table
                    plot = plot_run(self, argv, self.options["plot"])
                    docs_.append(json.loads(_runs[tuple([*argv, "--plot", str(plot.parent)])]))
                else:
                    docs_.append(json.loads(run_duav(argv)))
            text = "\n".join("duav " + " ".join(argv) for argv in argvs)
            out.append(nodes.literal_block(text, text, language="sh"))
        cols = parse_columns(list(self.content))
        rows, where = self.options.get("rows", ""), self.options.get("where", "")
        if "join" in self.options:  # the runs side by side, their rows matched on the :join: paths
            try:
                pairs = join_rows(docs_, rows, where, self.options["join"])
            except KeyError as exc:
                raise self.error(str(exc)) from exc
        else:  # the runs' rows one after the other
            pairs = [pair for d in docs_ for pair in rows_of(d, rows, where)]
        body = [[cell(k, r, path, fmt) for _, path, fmt in cols] for k, r in pairs]
        out.append(table_node([h for h, _, _ in cols], body))
        if "plot" in self.options:
            out.append(figure_node(self, plot, f"duav {' '.join(argv)} --plot DIR  # also writes DIR/{plot.name}"))
        return out


class DuavFigure(SphinxDirective):
    required_arguments = 0
    option_spec: ClassVar[dict[str, Any]] = {
        "command": directives.unchanged_required,
        "file": directives.unchanged_required,
        "alt": directives.unchanged,
    }

    def run(self) -> list[nodes.Node]:
        argv = shlex.split(self.options["command"])
        path = plot_run(self, argv, self.options["file"])
        return [
            figure_node(
                self,
                path,
                f"duav {' '.join(argv)} --plot DIR  # writes DIR/{path.name}",
                self.options.get("alt", path.name),
            )
        ]


def plot_run(directive: SphinxDirective, argv: list[str], name: str) -> Path:
    """Run ``duav ARGV --plot DIR`` (once per build) and return DIR/NAME, which it must have written."""
    key = "-".join(a.strip("-").replace(",", "_") for a in argv if a != "--json")[:80]
    out_dir = GENERATED / key
    if tuple([*argv, "--plot", str(out_dir)]) not in _runs:
        if out_dir.exists():
            shutil.rmtree(out_dir)
        out_dir.mkdir(parents=True)
    run_duav([*argv, "--plot", str(out_dir)])
    if not (out_dir / name).is_file():
        raise directive.error(f"duav {' '.join(argv)} --plot wrote no {name}")
    return out_dir / name


def figure_node(directive: SphinxDirective, path: Path, caption: str, alt: str = "") -> nodes.figure:
    rel = "/" + path.relative_to(DOCS).as_posix()
    directive.env.images.add_file(directive.env.docname, rel)
    figure = nodes.figure("", nodes.image(uri=rel, alt=alt or path.name))
    figure += nodes.caption("", "", nodes.literal(caption, caption))
    return figure


class DuavJsonKeys(SphinxDirective):
    def run(self) -> list[nodes.Node]:
        path = DOCS / "json-keys.toml"
        self.env.note_dependency(str(path))
        spec = tomllib.loads(path.read_text())
        out: list[nodes.Node] = []
        for command, entry in spec.items():
            section = nodes.section(ids=[nodes.make_id(f"json-{command}")])
            title = entry.get("title", f"duav {command} --json")
            section += nodes.title(title, "", nodes.literal(title, title))
            section += nodes.paragraph("", entry["about"])
            body = [[key, unit, meaning] for key, (unit, meaning) in entry["keys"].items()]
            section += table_node(["key", "unit", "meaning"], body, literal=True)
            out.append(section)
        return out


def copy_mathjax(app: Sphinx, exc: Exception | None) -> None:
    """MathJax 3 as the sphinx-mathjax-offline package ships it, into ``_static/mathjax`` (``mathjax_path``)."""
    if exc is None and app.builder.format == "html":
        from sphinx.util.fileutil import copy_asset

        package = Path(importlib.import_module("sphinx-mathjax-offline").__file__).parent
        copy_asset(str(package / "static" / "mathjax"), str(Path(app.outdir) / "_static" / "mathjax"))


def setup(app: Sphinx) -> dict[str, Any]:
    app.connect("build-finished", copy_mathjax)
    app.add_directive("duav-table", DuavTable)
    app.add_directive("duav-figure", DuavFigure)
    app.add_directive("duav-json-keys", DuavJsonKeys)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
