"""The header above every measured figure, and the marked sections benchmarks write into docs."""

from __future__ import annotations

import pytest

from services.tools.provenance import machine_info, provenance_header, write_section


def test_machine_info_names_the_machine_and_the_code() -> None:
    info = machine_info()
    assert set(info) >= {"date", "commit", "cpu", "cores", "usable_cores", "load_1min", "python", "packages"}
    assert info["cores"] >= 1 and 1 <= info["usable_cores"] <= info["cores"]
    assert "numpy" in info["packages"] and "casadi" in info["packages"]
    assert info["commit"] != ""


def test_header_names_the_command_and_every_field() -> None:
    info = {
        "date": "2026-01-02 03:04 UTC",
        "commit": "0123456789abcdef0123",
        "cpu": "Some CPU",
        "cores": 2,
        "usable_cores": 1,
        "load_1min": 0.5,
        "python": "3.11.7",
        "packages": {"numpy": "2.4.0", "torch": "2.13.0"},
    }
    header = provenance_header("python benchmarks/x.py --write", info)
    for part in (
        "`python benchmarks/x.py --write`",
        "2026-01-02 03:04 UTC",
        "0123456789ab",
        "Some CPU",
        "2 cores (1 usable)",
        "load 0.5",
        "Python 3.11.7",
        "numpy 2.4.0",
        "torch 2.13.0",
    ):
        assert part in header, part


def test_write_section_replaces_its_block_and_keeps_the_rest(tmp_path) -> None:
    page = tmp_path / "docs" / "page.md"
    write_section(page, "speed", "| a | b |\n|---|---|\n| 1 | 2 |", "cmd one")
    assert page.read_text().count("<!-- BEGIN speed -->") == 1
    page.write_text("# Title\n\nintro\n\n" + page.read_text() + "\nafter\n")
    write_section(page, "other", "x", "cmd two")
    write_section(page, "speed", "| a | b |\n|---|---|\n| 3 | 4 |", "cmd three")
    text = page.read_text()
    assert text.startswith("# Title\n\nintro\n\n")
    assert "| 3 | 4 |" in text and "| 1 | 2 |" not in text
    assert "`cmd three`" in text and "`cmd one`" not in text and "`cmd two`" in text
    assert text.index("<!-- END speed -->") < text.index("after") < text.index("<!-- BEGIN other -->")


def test_write_section_refuses_a_bad_name_or_a_broken_block(tmp_path) -> None:
    with pytest.raises(ValueError, match="section name"):
        write_section(tmp_path / "p.md", "two words", "x", "cmd")
    page = tmp_path / "broken.md"
    page.write_text("<!-- BEGIN s -->\nno end\n")
    with pytest.raises(ValueError, match="has no"):
        write_section(page, "s", "x", "cmd")
    assert page.read_text() == "<!-- BEGIN s -->\nno end\n"
