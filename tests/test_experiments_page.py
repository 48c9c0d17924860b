"""`vbt experiments --write`: the tables go into a docs page under the header of what made them."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.cli import build_parser
from services.tools.experiments import PAGE_SECTIONS, experiments_command, write_page

TABLE = "### s-shape\n\n| controller | RMSE r [mm] |\n|---|---|\n| vbt-mpc | 0.090 |\n"


def results(tmp_path: Path, text: str = TABLE) -> Path:
    path = tmp_path / "results.md"
    path.write_text(text)
    return path


def test_each_model_has_its_block_under_its_command_and_the_rest_of_the_page_stays(tmp_path: Path) -> None:
    page = tmp_path / "docs" / "results.md"
    page.parent.mkdir()
    page.write_text("# Simulation results\n\nWhat the tables are.\n")
    write_page(results(tmp_path), page, None, "vbt experiments --write")
    write_page(results(tmp_path, TABLE.replace("0.090", "0.203")), page, "white", "vbt experiments --w white")
    text = page.read_text()
    assert text.startswith("# Simulation results\n\nWhat the tables are.\n")
    measured, white = text.index(PAGE_SECTIONS["measured"]), text.index(PAGE_SECTIONS["white"])
    assert measured < white and "0.090" in text[measured:white] and "0.203" in text[white:]
    # Each block's header names its command, the commit and the machine, above its tables.
    headers = [line for line in text.splitlines() if line.startswith("*Written by `")]
    assert len(headers) == 2 and "`vbt experiments --write`" in headers[0] and "commit" in headers[0]
    assert all("cores" in h and "Python" in h for h in headers)

    # Rerun: the measured block is replaced where it stands, the white one kept byte for byte.
    before_white = text[text.index("<!-- BEGIN experiments-white") :]
    write_page(
        results(tmp_path, TABLE.replace("0.090", "0.095")), page, "measured", "vbt experiments --write"
    )
    again = page.read_text()
    assert "0.095" in again and "0.090" not in again
    assert again.endswith(before_white)


def test_no_tables_writes_nothing(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    with pytest.raises(ValueError, match="no tables"):
        write_page(results(tmp_path, "\n"), page, None, "vbt experiments --write")
    assert not page.exists()


def test_the_header_names_the_command_as_given() -> None:
    parser = build_parser()
    args = parser.parse_args(["experiments", "--only", "s-shape", "--measurement-model", "white", "--write"])
    assert experiments_command(args) == "vbt experiments --only s-shape --measurement-model white --write"
    args = parser.parse_args(["experiments", "--out", "r", "--tables-only", "--write", "x.md"])
    assert experiments_command(args) == "vbt experiments --out r --tables-only --write x.md"
    assert parser.parse_args(["experiments"]).write is None
