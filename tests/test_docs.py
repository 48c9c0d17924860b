"""The documents: a README a new user can read, figures that say where they come from, and no
development history (that is git's and the changelog's) or tracker citations anywhere."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS = ROOT / "docs" / "results.md"
MAX_README_LINES = 300

# The README's two set-up commands: the main job, then the tests (what .ci/run runs).
MAIN_COMMAND = "python3 -m venv .venv && .venv/bin/pip install -e . && .venv/bin/vbt up"
TEST_COMMAND = "python3 -m venv .venv && .venv/bin/pip install -e '.[dev]' && .venv/bin/python -m pytest"

# What a document must not say: which machine or session measured what, the tracker's numbers.
HISTORY = [
    r"\bsession's\s+(\w+\s+)?machine",
    r"\b(this|earlier|later|previous|latest|last|slower|faster)\s+session\b",
    r"\b(earlier|later|slower|faster|previous|latest|older|newer)\s+(\d-core\s+)?machines?\b",
    r"\bthis\s+(\d-core\s+)?machine\b",
    r"\bmeasured\s+here\b",
    r"\bAVX-?512\b",
    r"\bAVX2\b",
    r"\bEPYC\b",
    r"\bearlier\s+in\s+development\b",
]
TRACKER = [r"\bissues?\s+#?\d+", r"(?<![\w&])#\d{1,5}\b"]

# A command that makes figures: a vbt command or a benchmark script, named in backticks.
COMMAND = re.compile(
    r"`(?:\.venv/bin/)?(?:vbt [a-z]|python3? [^`]*benchmarks/\w+\.py|benchmarks/\w+\.py|nice )"
)
# A cell that is a figure: a number, with a spread, a range, a unit or a fraction, and nothing else.
FIGURE_CELL = re.compile(
    r"^\*{0,2}-?\d+(\.\d+)?(e-?\d+)?( ?(±|–|-|/|to) ?-?\d+(\.\d+)?(e-?\d+)?)*( ?%)?\*{0,2}$"
)


def documents() -> list[Path]:
    return [README, ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]


def prose(text: str) -> str:
    """The text without code blocks (a command's output may name anything) and without the
    provenance headers above measured figures (services/tools/provenance.py: they name the CPU and
    the date by design)."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    return re.sub(r"^\*Written by `[^`\n]+` on [^\n]*$", "", text, flags=re.M)


def tables(text: str) -> list[tuple[int, list[list[str]]]]:
    """Each Markdown table: its first line's index and its body rows' cells (header and rule out)."""
    lines = text.splitlines()
    found, i = [], 0
    while i < len(lines):
        if (
            lines[i].lstrip().startswith("|")
            and i + 1 < len(lines)
            and re.match(r"^\s*\|[-| :]+\|\s*$", lines[i + 1])
        ):
            start, i = i, i + 2
            rows = []
            while i < len(lines) and lines[i].lstrip().startswith("|"):
                rows.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            found.append((start, rows))
        else:
            i += 1
    return found


def figure_tables(text: str) -> list[tuple[int, list[list[str]]]]:
    """Tables of measured figures: a body row with two or more cells that are numbers alone."""
    return [
        (start, rows)
        for start, rows in tables(text)
        if any(sum(bool(FIGURE_CELL.match(c)) for c in row) >= 2 for row in rows)
    ]


def context(text: str, line: int) -> str:
    """What names a table's source: the document's header (before its first `## `) and the text
    from the table's nearest heading down to it."""
    lines = text.splitlines()
    first_section = next((k for k, s in enumerate(lines) if s.startswith("## ")), len(lines))
    heading = max((k for k in range(line) if lines[k].startswith("#")), default=0)
    return "\n".join(lines[:first_section] + lines[heading:line])


@pytest.mark.parametrize("path", documents(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_document_tells_development_history_or_cites_the_tracker(path: Path) -> None:
    text = prose(path.read_text())
    patterns = TRACKER + ([] if path.name == "CHANGELOG.md" else HISTORY)
    found = [m.group(0) for p in patterns for m in re.finditer(p, text, flags=re.I)]
    assert not found, f"{path.name}: {found}"


@pytest.mark.parametrize("path", documents(), ids=lambda p: str(p.relative_to(ROOT)))
def test_each_figure_table_names_the_command_that_made_it(path: Path) -> None:
    text = path.read_text()
    for start, _rows in figure_tables(text):
        assert COMMAND.search(context(text, start)), (
            f"{path.name}, line {start + 1}: a table of figures without its command"
        )


def test_the_checks_catch_what_they_are_for() -> None:
    # Each pattern finds what it is written for, so that the tests above can fail.
    for bad in (
        "measured here",
        "on an earlier session's machine",
        "in this session",
        "on the slower machine",
        "on this 2-core machine",
        "an AVX-512 EPYC",
    ):
        assert any(re.search(p, bad, flags=re.I) for p in HISTORY), bad
    assert all(any(re.search(p, bad, flags=re.I) for p in TRACKER) for bad in ("see issue 10", "as in #12"))
    fine = "a Zenoh session, the session's timeout, a machine slower than yours, a `#` heading, &#3;"
    assert not any(re.search(p, fine, flags=re.I) for p in HISTORY + TRACKER)
    header = "*Written by `vbt experiments --write` on 2026-12-24 21:09 UTC, commit 0: AMD EPYC, 2 cores.*"
    assert prose(f"text\n{header}\nmore") == "text\n\nmore"  # the machine named where it belongs
    table = "text\n\n| a | b | c |\n|---|---|---|\n| x | 0.117 | 0.090 ± 0.022 |\n"
    assert figure_tables(table) and not COMMAND.search(context(table, 2))
    assert COMMAND.search(context("`vbt experiments` made it:\n" + table, 3))
    assert not figure_tables("| key | meaning |\n|---|---|\n| `deadman_s` | 0.1 s without a command |\n")


def test_the_readme_is_a_short_guide_with_its_two_set_up_commands() -> None:
    text = README.read_text()
    assert len(text.splitlines()) <= MAX_README_LINES
    assert MAIN_COMMAND in text and TEST_COMMAND in text
    # The test command is what CI runs (quietly).
    ci = (ROOT / ".ci" / "run").read_text()
    assert TEST_COMMAND.replace("pip install -e", "pip install -q -e") in ci


def test_the_readmes_results_are_the_generated_ones() -> None:
    text, results = README.read_text(), RESULTS.read_text()
    # Each block of docs/results.md stands under the header of the command that wrote it.
    assert results.count("*Written by `vbt experiments") >= 2, "docs/results.md without its generated headers"
    (_, rows), *_ = figure_tables(text)
    checked = 0
    for row in rows:
        if "paper" in " ".join(row):
            continue
        for cell in row:
            if FIGURE_CELL.match(cell) and "/" not in cell:
                assert cell in results, f"README's {cell} is not in docs/results.md"
                checked += 1
    assert checked >= 4


def test_the_readmes_generalization_figures_are_the_benchmarks() -> None:
    text, page = README.read_text(), (ROOT / "docs" / "generalization.md").read_text()
    assert "*Written by `python benchmarks/generalization.py" in page
    lines = text.splitlines()
    tables = [rows for start, rows in figure_tables(text) if "generated contours" in lines[start]]
    assert len(tables) == 1, "the README's table of generated contours"
    checked = 0
    for row in tables[0]:
        for cell in row[2:]:
            assert cell in page, f"README's {cell} is not in docs/generalization.md"
            checked += 1
    assert checked >= 12


def test_every_page_the_readme_names_exists() -> None:
    named = set(re.findall(r"`(docs/[\w-]+\.md|CHANGELOG\.md)`", README.read_text()))
    assert named and all((ROOT / n).is_file() for n in named), sorted(
        n for n in named if not (ROOT / n).is_file()
    )


def test_the_design_notes_are_short_and_every_section_cited_exists() -> None:
    design = (ROOT / "docs" / "design.md").read_text()
    assert len(design.splitlines()) <= 400
    headings = {line.lstrip("#").strip() for line in design.splitlines() if line.startswith("#")}
    cited = set()
    for path in [*ROOT.glob("*.md"), *(ROOT / "docs").glob("*.md"), *ROOT.glob("[sbtc]*/**/*.py")]:
        found = re.findall(r'design\.md`?,?\s+"([^"]+)"', path.read_text())
        cited |= {(path.name, re.sub(r"\s*\n\s*#?\s*", " ", s)) for s in found}  # wrapped, in comments too
    assert cited and not {c for c in cited if c[1] not in headings}, sorted(
        c for c in cited if c[1] not in headings
    )
