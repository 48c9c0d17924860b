"""`vbt report`'s page: one self-contained index.html (the figures embedded, no external reference).

The settings, the trials' and the aggregate's metrics, the figures with their captions, each
recording's streams, stops, pushes and files, and the run's graph, scenario and summary.json.
"""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Sequence
from typing import Any

from services.tools.report_figures import FEATURE_UNITS, FIGURE_CAPTIONS
from services.tools.report_load import Run


def format_value(value: Any, scale: float = 1.0, digits: int = 3) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int) and scale == 1.0:
        return str(value)  # counts and sizes whole
    if isinstance(value, int | float):
        return "—" if not math.isfinite(value) else f"{value * scale:.{digits}g}"
    return str(value)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(format_value(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


# Run once the page has loaded: how many images decoded, for tools/check_report.sh and the tests.
LOAD_CHECK = """<script>
window.addEventListener("load", function () {
  var images = document.images, loaded = 0;
  for (var i = 0; i < images.length; i++) {
    if (images[i].complete && images[i].naturalWidth > 0) loaded++;
  }
  document.body.setAttribute("data-images-loaded", loaded + "/" + images.length);
});
</script>"""

STYLE = """<style>
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.2em; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: left; }
th { background: #f0f0f0; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
pre { background: #f7f7f7; padding: 0.6em; overflow-x: auto; font-size: 0.8em; }
</style>"""


def index_html(summary: dict[str, Any], figures: dict[str, bytes], runs: Sequence[Run], title: str) -> str:
    s = runs[0].settings
    parts = [
        "<!doctype html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>",
        STYLE,
        "</head><body>",
        f"<h1>{html.escape(title)}</h1>",
        "<h2>Settings</h2>",
        _table(
            ("setting", "value"),
            [
                ("scenario", summary["scenario"]),
                ("controller", summary["controller"]),
                ("level", summary["level"]),
                ("vmax [m/s]", summary["vmax"]),
                ("seed", summary["seed"]),
                ("runs", ", ".join(r.label for r in runs)),
                ("truth", ", ".join(summary["truth"])),
                ("version", s.version),
                ("git commit", s.git_commit),
                ("files", ", ".join(summary["recording"])),
            ],
        ),
        "<h2>Trials</h2>",
    ]
    trial_rows = []
    for t in summary["trials"]:
        rmse = t.get("rmse") or {}
        solve = t.get("solve_time_ms") or {}
        trial_rows.append(
            (
                t["trial"],
                t["end_reason"],
                t.get("completed"),
                t.get("completion"),
                t.get("settling_time_s"),
                None if t.get("mean_forward_speed") is None else t["mean_forward_speed"] * 100,
                None if rmse.get("r") is None else rmse["r"] * 1e3,
                rmse.get("beta"),
                rmse.get("alpha"),
                None if rmse.get("delta") is None else rmse["delta"] * 1e3,
                None if t.get("path_error_rms_m") is None else t["path_error_rms_m"] * 1e3,
                solve.get("median"),
                solve.get("p99"),
            )
        )
    parts.append(
        _table(
            (
                "trial",
                "end",
                "completed",
                "completion",
                "settling [s]",
                "mean v_x [cm/s]",
                "RMSE r [mm]",
                "RMSE β [rad]",
                "RMSE α [rad]",
                "RMSE δ [mm]",
                "path error [mm]",
                "solve median [ms]",
                "solve p99 [ms]",
            ),
            trial_rows,
        )
    )
    agg = summary["aggregate"]
    parts.append(
        _table(
            ("aggregate", "value"),
            [
                ("completed", f"{agg['completed']}/{agg['trials']}"),
                *[
                    (
                        f"RMSE {n} [{unit}] (mean)",
                        None if agg["rmse_mean"][n] is None else agg["rmse_mean"][n] * k,
                    )
                    for n, unit, k in FEATURE_UNITS
                ],
                ("settling time [s] (mean)", agg["settling_time_s_mean"]),
                ("solve time p99 [ms] (max)", agg["solve_time_ms_p99_max"]),
            ],
        )
    )
    parts.append("<h2>Figures</h2>")
    for name, data in figures.items():
        encoded = base64.b64encode(data).decode("ascii")
        parts.append(
            f'<figure id="{name}"><img src="data:image/png;base64,{encoded}" alt="{name}.png">'
            f"<figcaption>{name}.png: {html.escape(FIGURE_CAPTIONS[name])}</figcaption></figure>"
        )
    for entry in summary["runs"]:
        parts.append(f"<h2>Recording: {html.escape(entry['label'])}</h2>")
        latency = entry["latency_ms"]["capture_to_twist"]
        parts.append(
            _table(
                ("", "value"),
                [
                    ("truth", entry["truth"]),
                    ("errors", entry["errors"]),
                    ("duration [s]", entry["duration_s"]),
                    ("messages", entry["messages"]),
                    ("rejected (did not decode)", entry["rejected"]),
                    ("skipped (implausible values)", sum(k["messages"] for k in entry["skipped"].values())),
                    ("capture to twist median [ms]", latency["median"]),
                    ("capture to twist p99 [ms]", latency["p99"]),
                    ("contour", entry["contour"]),
                    (
                        "other channels (Foxglove's views)",
                        f"{len(entry['other_channels'])} channels, "
                        f"{sum(entry['other_channels'].values())} messages",
                    ),
                ],
            )
        )
        parts.append(
            _table(
                ("stream", "schema", "messages", "rate [Hz]", "missing (sequence)", "gaps"),
                [
                    (name, st["schema"], st["messages"], st["rate_hz"], st["missing"], st["gaps"])
                    for name, st in entry["streams"].items()
                ],
            )
        )
        stops = entry["safety_stops"]
        parts.append(
            "<h3>Safety stops</h3>"
            + (
                _table(
                    ("t [s]", "reason", "duration [s]"),
                    [(x["t"], x["reason"], x["duration_s"]) for x in stops],
                )
                if stops
                else "<p>none</p>"
            )
        )
        pushes = entry["pushes"]
        parts.append(
            "<h3>Pushes</h3>"
            + (
                _table(
                    ("t [s]", "duration [s]", "velocity [m/s] (base)"),
                    [
                        (p["t"], p["duration_s"], ", ".join(f"{v:g}" for v in p["velocity_mps"]))
                        for p in pushes
                    ],
                )
                if pushes
                else "<p>none</p>"
            )
        )
        parts.append(
            _table(
                ("file", "bytes", "messages", "ending"),
                [(f["path"], f["size_bytes"], f["messages"], f["ending"]) for f in entry["files"]],
            )
        )
    parts.append("<h2>The run's graph and scenario (from the recording's metadata)</h2>")
    parts.append(
        f"<details><summary>graph</summary><pre>{html.escape(json.dumps(s.graph, indent=2))}</pre></details>"
    )
    scenario = html.escape(json.dumps(s.scenario, indent=2))
    parts.append(f"<details><summary>scenario</summary><pre>{scenario}</pre></details>")
    parts.append("<h2>summary.json</h2>")
    parts.append(
        f"<details><summary>summary.json</summary><pre>{html.escape(json.dumps(summary, indent=2))}</pre>"
        "</details>"
    )
    parts.append(LOAD_CHECK)
    parts.append("</body></html>")
    return "\n".join(parts)
