"""benchmarks/drills.py, the drills' runner: discovery, one JSON line per drill, a failing drill."""

from __future__ import annotations

from pathlib import Path

from tests.helpers import load_benchmark


def test_discovers_drill_modules_and_reports_failures(tmp_path: Path) -> None:
    drills = load_benchmark("drills")
    (tmp_path / "drill_good.py").write_text("def run(long):\n    return {'n': 1000 if long else 10}\n")
    (tmp_path / "drill_bad.py").write_text("def run(long):\n    raise RuntimeError('boom')\n")
    (tmp_path / "other.py").write_text("raise SystemExit('not a drill')\n")
    found = drills.discover(tmp_path)
    assert sorted(found) == ["bad", "good"]
    good = drills.run_one("good", found["good"], long=False)
    assert good["n"] == 10 and good["variant"] == "short" and "error" not in good
    assert "cores" in good["machine"]
    bad = drills.run_one("bad", found["bad"], long=True)
    assert bad["error"] == "RuntimeError: boom"


def test_no_run_is_an_error(tmp_path: Path) -> None:
    drills = load_benchmark("drills")
    (tmp_path / "drill_empty.py").write_text("x = 1\n")
    try:
        drills.discover(tmp_path)
    except ValueError as error:
        assert "drill_empty.py has no run" in str(error)
    else:
        raise AssertionError("a drill module without run() was accepted")


def test_write_puts_each_drill_in_its_own_section(tmp_path: Path) -> None:
    drills = load_benchmark("drills")
    doc = tmp_path / "safety.md"
    doc.write_text("# Safety and security\n\nText that stays.\n")
    drills.write_doc([{"drill": "a", "n": 1, "machine": {}}, {"drill": "b", "n": 2}], "cmd --write", doc)
    drills.write_doc([{"drill": "a", "n": 3}], "cmd --only a --write", doc)
    text = doc.read_text()
    assert "Text that stays." in text and text.count("<!-- BEGIN drill-a -->") == 1
    assert '"n": 3' in text and '"n": 2' in text and '"n": 1' not in text
    assert "`cmd --only a --write`" in text and "`cmd --write`" in text
