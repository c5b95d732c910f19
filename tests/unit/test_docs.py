"""The documentation site: a broken cross-reference fails its build, every `--json` key is on the keys page with its
unit, the stored runs are what their commands print and hold every figure a page shows, and the README stays short."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from testbed.bootstrap import build_docs

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_ext"))

import duav_docs  # noqa: E402
import stored_figures  # noqa: E402

KEYS = tomllib.loads((DOCS / "json-keys.toml").read_text())


def _tiny_site(tmp_path: Path, page: str) -> Path:
    """The site's own conf.py and extensions around one page: what the test command's build sees of a page."""
    src = tmp_path / "docs"
    src.mkdir(parents=True)
    shutil.copy(DOCS / "conf.py", src)
    for part in ("_ext", "_static"):
        shutil.copytree(DOCS / part, src / part, ignore=shutil.ignore_patterns("__pycache__"))
    (src / "index.md").write_text("# index\n\n```{toctree}\nother\n```\n\n" + page)
    (src / "other.md").write_text("# other\n\n(a-label)=\n## A section\n")
    return src


def test_a_broken_cross_reference_fails_the_docs_build(tmp_path: Path) -> None:
    """The test command builds the site with -W --keep-going: the same build of the same configuration fails on a
    cross-reference to a page that does not exist and on one to a missing label, and passes once they are right."""
    good = _tiny_site(tmp_path / "good", "See {doc}`other` and {ref}`a-label`.\n")
    assert build_docs(good, tmp_path / "good-html") == 0
    for broken in ("See {doc}`no-such-page`.\n", "See {ref}`no-such-label`.\n"):
        site = _tiny_site(tmp_path / str(abs(hash(broken))), broken)
        assert build_docs(site, tmp_path / f"html-{abs(hash(broken))}") != 0, broken


def _flatten(doc: object, prefix: str = "") -> set[str]:
    """Every key path of a --json document: objects dotted, a list of objects as ``[]`` (all its items)."""
    if isinstance(doc, dict):
        out: set[str] = set()
        for k, v in doc.items():
            out |= _flatten(v, f"{prefix}.{k}" if prefix else k)
        return out
    if isinstance(doc, list) and doc and all(isinstance(x, dict) for x in doc):
        return set().union(*(_flatten(x, prefix + "[]") for x in doc))
    return {prefix}


def _pattern(key: str) -> re.Pattern[str]:
    """A key of docs/json-keys.toml as a pattern: ``<name>`` one segment, a trailing ``.*`` anything under it."""
    rx = re.escape(key).replace(r"\[\]", r"\[\]")
    rx = re.sub(r"<[^>]+>", r"[^.]+", rx.replace(r"\<", "<").replace(r"\>", ">"))
    if rx.endswith(r"\.\*"):
        rx = rx[: -len(r"\.\*")] + r"(\..+|\[\]\..+)"
    return re.compile(rx)


def _output(section: dict, tmp_path: Path) -> object:
    if "stored" in section:
        return stored_figures.load(section["stored"])["output"]
    argv = section["check"].split()
    if "{log}" in argv:  # a recording to score: a short lockstep run of its own
        log = tmp_path / "run.log"
        subprocess.run(
            [
                sys.executable,
                "-m",
                "duav",
                "hil",
                "--interface",
                "virtual",
                "--lockstep",
                "--law",
                "smc",
                "--duration",
                "0.2",
                "--log",
                str(log),
            ],
            check=True,
            capture_output=True,
            cwd=ROOT,
            timeout=300,
        )
        argv = [str(log) if a == "{log}" else a for a in argv]
    out = subprocess.run([sys.executable, "-m", "duav", *argv], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


@pytest.mark.parametrize("command", sorted(KEYS))
def test_the_json_keys_page_lists_exactly_what_each_command_prints(command: str, tmp_path: Path) -> None:
    """Generated from the code's own output: every key a command prints is on the page with a unit, and every key on
    the page is printed (a ``<name>`` or ``.*`` entry may match nothing in this one run, e.g. no E2E errors)."""
    section = KEYS[command]
    doc = _output(section, tmp_path)
    docs_ = doc if isinstance(doc, list) else [doc]
    seen = set().union(*(_flatten(d) for d in docs_))
    listed = {key: _pattern(key) for key in section["keys"]}
    unlisted = sorted(k for k in seen if not any(p.fullmatch(k) for p in listed.values()))
    assert not unlisted, f"duav {command} --json prints keys docs/json-keys.toml does not list: {unlisted}"
    absent = sorted(
        key
        for key, p in listed.items()
        if "<" not in key and not key.endswith(".*") and not any(p.fullmatch(k) for k in seen)
    )
    assert not absent, f"docs/json-keys.toml lists keys duav {command} --json does not print: {absent}"
    for key, (unit, meaning) in section["keys"].items():
        assert unit and meaning, key


def test_a_key_means_one_quantity_the_error_of_the_measured_yaw_is_named_so_everywhere() -> None:
    """The bare ``rmse`` (and itae, iae, max_abs_error) is the true yaw's: no command that scores the bus prints it."""
    for command in ("hil", "metrics"):
        keys = set(KEYS[command]["keys"])
        assert {"rmse_measured", "itae_measured", "iae_measured", "max_abs_error_measured"} <= keys
        assert not keys & {"rmse", "itae", "iae", "max_abs_error"}, command
    sim = set(KEYS["sim"]["keys"])
    assert {"results[].rmse", "results[].rmse_measured", "results[].iae_measured"} <= sim


def _stored_tables() -> list[tuple[str, list[str], str, str, str, list[tuple[str, str, str]]]]:
    """Every ``duav-table`` of the pages that reads stored runs: (page, names, rows, where, join, columns)."""
    found = []
    for page in sorted(DOCS.glob("*.md")):
        for block in re.findall(r"```\{duav-table\}\n(.*?)```", page.read_text(), flags=re.S):
            options = dict(re.findall(r"^:(\w+): (.*)$", block, flags=re.M))
            if "stored" in options:
                body = [ln for ln in block.splitlines() if ln and not ln.startswith(":")]
                found.append(
                    (
                        page.name,
                        [n.strip() for n in options["stored"].split(",")],
                        options.get("rows", ""),
                        options.get("where", ""),
                        options.get("join", ""),
                        duav_docs.parse_columns(body),
                    )
                )
    return found


def test_every_stored_run_is_the_command_its_page_names_and_holds_every_figure_the_page_shows() -> None:
    tables = _stored_tables()
    shown = {n for _, names, *_ in tables for n in names}
    assert shown >= {"robustness-seed0", "bound", "bench", "identify-montecarlo", "identify-lockstep"}
    assert shown == set(stored_figures.COMMANDS), set(stored_figures.COMMANDS) ^ shown  # none stored for nothing
    for path in sorted(stored_figures.FIGURES.glob("*.json")):
        record = json.loads(path.read_text())
        assert record["name"] == path.stem and path.stem in stored_figures.COMMANDS, path
        assert record["command"] == stored_figures.command_text(path.stem), path  # the command the page shows
        assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d UTC", record["date"]), path
    for page, names, rows, where, join, columns in tables:
        outputs = [stored_figures.load(name)["output"] for name in names]
        if join:  # runs side by side: every run has the same rows (by the join's keys), none left out
            on = join.split(",")
            keys = [
                sorted(str([duav_docs.dig(r, k) for k in on]) for _, r in duav_docs.rows_of(o, rows, where))
                for o in outputs
            ]
            assert all(k == keys[0] for k in keys), (page, names)
            runs = [duav_docs.join_rows(outputs, rows, where, join)]
        else:
            runs = [duav_docs.rows_of(o, rows, where) for o in outputs]
        for name, pairs in zip(names, runs, strict=False):
            assert pairs, (page, name, rows, where)
            for key, row in pairs:  # every cell the page renders is a value of the stored --json
                for header, path, fmt in columns:
                    parts = [p.strip() for p in path.split(" / ")]
                    values = [
                        key
                        if p == "#"
                        else duav_docs.dig(row[int(p.rpartition(":")[0] or 0)] if join else row, p.rpartition(":")[2])
                        for p in parts
                    ]
                    value = values[0] if len(values) == 1 else values[0] / values[1]
                    want = (
                        "-"
                        if value is None
                        else ("yes" if value else "no")
                        if isinstance(value, bool)
                        else " → ".join(map(str, value))
                        if isinstance(value, list)
                        else format(value, fmt)
                    )
                    assert duav_docs.cell(key, row, path, fmt) == want, (page, name, header)


def test_the_stored_robustness_figures_are_what_the_command_prints_now() -> None:
    """A stored run repeated (one law of it, the draws seeded alike): the same command today prints the stored
    figures, within the tolerance a recording is held to (another CPU's last bits)."""
    record = stored_figures.load("robustness-seed0")
    argv = list(stored_figures.COMMANDS["robustness-seed0"][0])
    argv[argv.index("--law") + 1] = "tde-ismc-smooth"
    out = subprocess.run([sys.executable, "-m", "duav", *argv], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    now = json.loads(out.stdout)
    stored = next(r for r in record["output"] if r["law"] == "tde-ismc-smooth")
    assert set(now) == set(stored)
    for key, value in stored.items():
        if isinstance(value, dict):
            assert now[key] == pytest.approx(value, rel=1e-9), key
        else:
            assert now[key] == (pytest.approx(value, rel=1e-9) if isinstance(value, float) else value), key


def test_every_command_has_its_cli_page_and_every_page_is_in_the_toctree() -> None:
    import duav

    for name in duav.COMMANDS:
        page = (DOCS / "cli" / f"{name}.md").read_text()
        assert f":path: {name}" in page, name
    index = (DOCS / "cli" / "index.md").read_text()
    assert all(f"\n{name}\n" in index for name in duav.COMMANDS)
    toc = (DOCS / "index.md").read_text()
    for page in DOCS.glob("*.md"):
        assert page.stem == "index" or f"\n{page.stem}\n" in toc, page.name


def test_the_readme_is_short_and_names_the_two_commands() -> None:
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    assert "python3 -m testbed demo" in readme and "python3 -m testbed test" in readme
    assert (ROOT / readme.split("](", 2)[1].split(")")[0]).is_file()  # the demo's plot it shows
    assert "MIT" in (ROOT / "LICENSE").read_text()


def test_duav_version_is_the_package_metadata() -> None:
    from importlib import metadata

    out = subprocess.run(
        [sys.executable, "-m", "duav", "--version"], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert out.returncode == 0 and out.stdout.strip() == f"duav {metadata.version('duav')}"


def test_the_hand_recorded_mutation_counts_add_up() -> None:
    """docs/mutation-testing.md's table is hand-recorded (mutmut has no JSON report): each module's mutants are its
    killed, timeout, survived and not judged, and the row ``all`` is the sum of the modules'."""
    page = (DOCS / "mutation-testing.md").read_text()
    table = re.search(r"^\| module \| mutants \|.*?\n((?:\|.*\n)+)", page, flags=re.M)
    assert table, "the per-module table of docs/mutation-testing.md"
    rows = {}
    for line in table.group(1).splitlines()[1:]:  # after the |---| line
        name, *counts = (c.strip() for c in line.strip("|").split("|"))
        rows[name] = [int(c) for c in counts]
    for name, (mutants, *parts) in rows.items():
        assert mutants == sum(parts), name
    total = rows.pop("all")
    assert total == [sum(col) for col in zip(*rows.values(), strict=True)]
