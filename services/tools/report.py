"""`vbt report`: the paper's figures, a summary and one self-contained page, from any recording.

The work is in one module each: ``report_files`` reads the logger's MCAP files (one file, the
files of one run after rotation, or several trials' files) and groups them into runs;
``report_load`` decodes a run's raw channels into its series (where the truth is, the contour and
the pushes, the twists, the safety states, the latency); ``report_metrics`` computes the errors and
summary.json; ``report_figures`` draws the figures and ``report_html`` writes the page. This one
writes them and is the `vbt report` command.

Writes ``DIR/summary.json`` (the fields of `vbt run`'s summary.json, plus what a recording tells),
the figures ``DIR/*.png`` and ``DIR/index.html`` (figures embedded, no external reference).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.commands import add_command
from services.tools.report_figures import write_figures
from services.tools.report_files import ReportError
from services.tools.report_html import format_value, index_html
from services.tools.report_load import Run, load_runs
from services.tools.report_metrics import summary_json


@dataclass
class Report:
    out: Path
    summary: dict[str, Any]
    figures: list[Path]
    index: Path


def default_title(runs: Sequence[Run]) -> str:
    s = runs[0].settings
    scenario = (s.scenario or {}).get("name") or "recording"
    words = [scenario]
    if s.controller:
        words.append(s.controller)
    if s.vmax is not None:
        words.append(f"vmax {s.vmax * 100:.2f} cm/s")
    return ", ".join(words)


def write_report(paths: Sequence[str | Path], out: str | Path, title: str | None = None) -> Report:
    """The report of the recordings in ``paths`` written to ``out`` (ReportError for bad input)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ReportError(f"{out}: exists and is not a folder")
    runs = load_runs(paths)
    title = title or default_title(runs)
    summary = summary_json(runs)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ReportError(f"{out}: cannot make the folder: {error.strerror or error}") from None
    paths_out = write_figures(runs, out, title)
    figures = {path.stem: path.read_bytes() for path in paths_out}
    summary["figures"] = [p.name for p in paths_out]
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    index = out / "index.html"
    index.write_text(index_html(summary, figures, runs, title), encoding="utf-8")
    return Report(out, summary, paths_out, index)


def write_run_report(
    files: Sequence[Path], out: Path, title: str | None = None, log: Callable[[str], None] | None = None
) -> bool:
    """The report of one run's recordings (what `vbt run` and `vbt up` end with), True if written.
    Says what went wrong (to ``log``, else stderr) rather than raise: the run's own summary stands
    whatever happens here."""

    def failed(text: str) -> bool:
        (log or (lambda t: print(t, file=sys.stderr)))(text)
        return False

    if not files:
        return failed(f"no recording in this run: no report in {out}")
    try:
        report = write_report(files, out, title)
    except (ReportError, OSError) as error:
        return failed(f"the report failed: {error}")
    except Exception as error:  # a bug here must not take the run's outputs with it
        return failed(f"the report failed: {type(error).__name__}: {error}")
    for run in report.summary["runs"]:
        for line in run["warnings"]:
            (log or print)(f"report: warning: {run['label']}: {line}")
    (log or print)(f"report in {report.index}")
    return True


def cmd_report(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path(args.files[0]).parent / "report"
    try:
        report = write_report(args.files, out, args.title)
    except ReportError as error:
        print(f"vbt report: {error}", file=sys.stderr)
        return 2
    runs = report.summary["runs"]
    for run in runs:
        for line in run["warnings"]:
            print(f"vbt report: warning: {run['label']}: {line}", file=sys.stderr)
    print(f"{len(runs)} run(s), {sum(r['messages'] for r in runs)} messages; report in {report.index}")
    for t in report.summary["trials"]:
        rmse = ", ".join(f"{k} {format_value(v)}" for k, v in (t.get("rmse") or {}).items())
        print(f"  trial {t['trial']}: {t['end_reason']}, rmse {rmse}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    report = add_command(
        sub,
        "report",
        description="The paper's figures (path over the contour, each feature with its error and "
        "the contact band, the RMSE, the twist with its bounds, safety stops and pushes marked), "
        "DIR/summary.json and one self-contained DIR/index.html, from any recording: one file, the files "
        "of one run (rotated), or several trials' files.",
    )
    report.add_argument("files", nargs="+", metavar="FILE", help="MCAP recordings (or folders of them)")
    report.add_argument("--out", default=None, help="output folder (default: report/ beside the first file)")
    report.add_argument("--title", default=None, help="the figures' and the page's title")
    report.set_defaults(func=cmd_report)
