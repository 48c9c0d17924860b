"""`vbt report`'s figures (matplotlib, files only): the paper's, from the runs' series.

The sensor's path over the contour, each feature with its error and the contact band, the twist
applied and commanded with its bounds, each feature's RMSE, the safety states, and the latency and
solve times; the safety stops and the pushes marked wherever there is a time axis.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.tools.report_load import Run
from services.tools.report_marks import break_at_gaps, gaps, stop_labels
from services.tools.report_metrics import feature_errors, feature_rmse, percentiles

FIGURES = ("path", "features", "twist", "rmse", "safety", "timing")
FIGURE_CAPTIONS = {
    "path": "Top view (base frame) of the sensor's path over the contour",
    "features": "Each feature (left) and its error (right); the contact band on delta",
    "twist": "The twist applied by the bridge and commanded by the controller, with its bounds",
    "rmse": "RMSE of each feature",
    "safety": "The controller's safety states, its stops and the pushes",
    "timing": "Capture-to-twist latency and the controller's solve time",
}
FEATURE_UNITS = (("r", "mm", 1e3), ("beta", "rad", 1.0), ("alpha", "rad", 1.0), ("delta", "mm", 1e3))
TWIST_UNITS = (
    ("v_x", "cm/s", 1e2),
    ("v_y", "cm/s", 1e2),
    ("v_z", "cm/s", 1e2),
    ("w_x", "rad/s", 1.0),
    ("w_y", "rad/s", 1.0),
    ("w_z", "rad/s", 1.0),
)
DPI = 110
STOP_COLOUR, PUSH_COLOUR = "tab:red", "tab:orange"


def _plt() -> Any:
    # matplotlib on the first figure, not on import: `vbt --help` imports this module.
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def _colours(n: int) -> list[Any]:
    plt = _plt()
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return [cycle[i % len(cycle)] for i in range(n)]


def _mark_events(ax: Any, runs: Sequence[Run]) -> None:
    """The safety stops and the pushes as shaded spans on a time axis."""
    for run in runs:
        for stop in run.stops:
            ax.axvspan(
                stop.start_s,
                run.t_end_s if stop.end_s is None else stop.end_s,
                color=STOP_COLOUR,
                alpha=0.15,
                lw=0,
            )
        for push in run.pushes:
            ax.axvspan(push.start_s, push.start_s + push.duration_s, color=PUSH_COLOUR, alpha=0.25, lw=0)


def _event_handles(runs: Sequence[Run]) -> list[Any]:
    from matplotlib.patches import Patch

    handles = []
    stopped = [r.label for r in runs if r.stops]
    pushed = [r.label for r in runs if r.pushes]
    if stopped:
        label = "safety stop" if len(runs) == 1 else f"safety stop ({', '.join(stopped)})"
        handles.append(Patch(color=STOP_COLOUR, alpha=0.3, label=label))
    if pushed:
        label = "push" if len(runs) == 1 else f"push ({', '.join(pushed)})"
        handles.append(Patch(color=PUSH_COLOUR, alpha=0.4, label=label))
    return handles


def _save(fig: Any, path: Path) -> None:
    # Each figure's margins are set by hand: tight_layout would draw it twice (half the time here).
    plt = _plt()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _path_points(run: Run) -> tuple[np.ndarray, np.ndarray]:
    if run.has("status"):
        s = run.series["status"]
        ok = np.all(np.isfinite(s["contact_point"]), axis=1) & s["contact"]
        return s["t"][ok], s["contact_point"][ok]
    if run.has("sensor_path"):
        return run.series["sensor_path"]["t"], run.series["sensor_path"]["point"]
    return np.zeros(0), np.zeros((0, 3))


def path_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    contour = next((r.contour for r in runs if r.contour is not None), None)
    if contour is not None:
        ax.plot(contour[:, 0] * 1e3, contour[:, 1] * 1e3, color="0.6", lw=4, alpha=0.6, label="contour")
    spans = [] if contour is None else [contour[:, :2]]
    for run, colour in zip(runs, _colours(len(runs)), strict=True):
        times, points = _path_points(run)
        if not len(points):
            continue
        spans.append(points[:, :2])
        source = "contact point" if run.has("status") else "sensor (joint states)"
        ax.plot(points[:, 0] * 1e3, points[:, 1] * 1e3, lw=1.2, color=colour, label=f"{run.label}: {source}")
        ax.plot(points[0, 0] * 1e3, points[0, 1] * 1e3, "o", color=colour, ms=5)
        for stop in run.stops:
            i = min(int(np.searchsorted(times, stop.start_s)), len(times) - 1)
            ax.plot(points[i, 0] * 1e3, points[i, 1] * 1e3, "x", color=STOP_COLOUR, ms=9, mew=2)
        for push in run.pushes:
            inside = (times >= push.start_s) & (times <= push.start_s + push.duration_s)
            if inside.any():
                ax.plot(points[inside, 0] * 1e3, points[inside, 1] * 1e3, color=PUSH_COLOUR, lw=4, alpha=0.7)
    from matplotlib.lines import Line2D

    handles, _ = ax.get_legend_handles_labels()
    if any(r.stops for r in runs):
        handles.append(Line2D([], [], ls="", marker="x", color=STOP_COLOUR, mew=2, label="safety stop"))
    if any(r.pushes for r in runs):
        handles.append(Line2D([], [], color=PUSH_COLOUR, lw=4, alpha=0.7, label="push"))
    if not spans:
        ax.text(0.5, 0.5, "no path in the recording", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("x [mm] (base frame)")
    ax.set_ylabel("y [mm] (base frame)")
    if spans:
        span = np.ptp(np.vstack(spans), axis=0)
        if span.min() > 0.1 * span.max():
            ax.set_aspect("equal", adjustable="datalim")
        else:  # nearly straight: stretch the lateral axis so the deviations show
            ax.set_ylabel("y [mm] (base frame, not to scale)")
    ax.set_title(title, fontsize=10)
    if handles:
        ax.legend(handles=handles, fontsize=7, loc="best")
    fig.subplots_adjust(left=0.12, right=0.97, top=0.94, bottom=0.09)
    _save(fig, path)


def features_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(4, 2, figsize=(11, 9), sharex=True)
    single = len(runs) == 1
    colours = _colours(len(runs))
    for run, colour in zip(runs, colours, strict=True):
        xi_d = run.settings.xi_desired
        times, errors, source = feature_errors(run)
        rmse = feature_rmse(errors)
        for j, (name, unit, scale) in enumerate(FEATURE_UNITS):
            ax, ax_e = axes[j]
            if run.has("status"):
                s = run.series["status"]
                ax.plot(
                    s["t"],
                    s["xi_true"][:, j] * scale,
                    color=colour,
                    lw=1.2,
                    label=f"{run.label}: true" if j == 0 else None,
                )
            # Several runs with the truth: the truth alone (their estimates would hide it).
            if run.has("estimate") and (single or not run.has("status")):
                e = run.series["estimate"]
                ls = "--" if run.has("status") else "-"
                ax.plot(
                    e["t"],
                    e["xi"][:, j] * scale,
                    color=colour,
                    lw=0.9,
                    ls=ls,
                    label=f"{run.label}: estimate" if j == 0 else None,
                )
                if single:
                    lo = (e["xi"][:, j] - e["std"][:, j]) * scale
                    hi = (e["xi"][:, j] + e["std"][:, j]) * scale
                    label = "estimate ±1σ" if j == 0 else None
                    ax.fill_between(e["t"], lo, hi, color=colour, alpha=0.1, lw=0, label=label)
            if run.has("measurement") and single:
                m = run.series["measurement"]
                label = "measurements" if j == 0 else None
                ax.plot(m["t"], m["xi"][:, j] * scale, ".", color="0.25", ms=2.5, label=label)
                if not run.has("status"):  # no truth: the measurements' own error beside the estimate's
                    errors_m = (xi_d[j] - m["xi"][:, j]) * scale
                    ax_e.plot(m["t"], errors_m, ".", color="0.25", ms=2.5, label=label)
            if len(times):
                value = rmse[name]
                label = f"{run.label}: RMSE {value * scale:.3g} {unit}" if value is not None else run.label
                ax_e.plot(times, errors[:, j] * scale, color=colour, lw=1.0, label=label)
            elif j == 0:
                ax_e.text(
                    0.5, 0.5, "no estimate and no truth", ha="center", va="center", transform=ax_e.transAxes
                )
            if run is runs[0]:
                ax.axhline(xi_d[j] * scale, color="k", ls=":", lw=0.9, label="desired" if j == 0 else None)
                ax_e.axhline(0.0, color="0.5", lw=0.6)
                ax.set_ylabel(f"{name} [{unit}]")
                ax_e.set_ylabel(f"{name} error [{unit}]")
                ax_e.set_title(f"{source}" if j == 0 else "", fontsize=8)
        lo, hi = run.settings.contact_band
        if run is runs[0]:
            ax = axes[3][0]
            ax.axhspan(lo * 1e3, hi * 1e3, color="tab:green", alpha=0.08, label="contact band (dashed: stop)")
            margin = run.settings.band_margin
            for edge in (lo - margin, hi + margin):
                ax.axhline(edge * 1e3, color="tab:green", ls="--", lw=0.7)
    for row in axes:
        for ax in row:
            _mark_events(ax, runs)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6, loc="upper right")
    handles = _event_handles(runs)
    if handles:
        fig.legend(handles=handles, loc="upper left", fontsize=7, ncol=2)
    for ax in axes[-1]:
        ax.set_xlabel("t [s] from the start of the motion")
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.93, bottom=0.06, hspace=0.12, wspace=0.3)
    _save(fig, path)


def twist_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(3, 2, figsize=(11, 7.5), sharex=True)
    colours = _colours(len(runs))
    lower, upper = runs[0].settings.bounds
    for j, (name, unit, scale) in enumerate(TWIST_UNITS):
        ax = axes[j % 3][j // 3]
        peak = 0.0
        for run, colour in zip(runs, colours, strict=True):
            if run.has("applied"):
                a = run.series["applied"]
                ax.plot(
                    a["t"],
                    a["twist"][:, j] * scale,
                    color=colour,
                    lw=1.1,
                    label=f"{run.label}: applied" if j == 0 else None,
                )
                peak = max(peak, float(np.nanmax(np.abs(a["twist"][:, j]))) * scale)
            if run.has("twist"):
                c = run.series["twist"]
                down = gaps(c["t"])  # the controller sent nothing: not drawn across, marked
                t_c, twist_c = break_at_gaps(c["t"], c["twist"][:, j], down)
                for k, (a, b) in enumerate(down):
                    label = "no commands (controller down)" if j == 0 and k == 0 and run is runs[0] else None
                    ax.axvspan(a, b, facecolor="none", edgecolor="0.4", hatch="xx", lw=0, label=label)
                ax.plot(
                    t_c,
                    twist_c * scale,
                    color=colour,
                    lw=0.8,
                    ls="--",
                    alpha=0.8,
                    label=f"{run.label}: commanded" if j == 0 else None,
                )
                peak = max(peak, float(np.nanmax(np.abs(c["twist"][:, j]))) * scale)
                if j == 0:
                    t_d, v_xd = break_at_gaps(c["t"], c["v_xd"], down)
                    ax.plot(
                        t_d,
                        v_xd * scale,
                        color="k",
                        lw=0.7,
                        ls=":",
                        label="desired forward speed" if run is runs[0] else None,
                    )
        if j == 0 and not any(r.has("applied") or r.has("twist") for r in runs):
            ax.text(0.5, 0.5, "no twists in the recording", ha="center", va="center", transform=ax.transAxes)
        lo, hi = lower[j] * scale, upper[j] * scale
        if lo == hi:
            ax.axhline(lo, color="tab:red", lw=0.8, ls="--", label=f"bound: held at {lo:g}")
        elif peak > 0 and max(abs(lo), abs(hi)) > 4 * peak:
            # Drawn, a far bound (v_x's 1 m/s) would flatten the data: said in words instead.
            ax.plot([], [], color="tab:red", ls="--", label=f"bounds {lo:g} .. {hi:g} (off scale)")
        else:
            ax.axhline(lo, color="tab:red", lw=0.8, ls="--", label="bounds")
            ax.axhline(hi, color="tab:red", lw=0.8, ls="--")
        ax.set_ylabel(f"{name} [{unit}]")
        _mark_events(ax, runs)
        if j == 0:  # v_x's legend is the long one: above its plot, not over the data
            ax.legend(fontsize=6, loc="lower left", bbox_to_anchor=(0.0, 1.02), ncol=3, frameon=False)
        else:
            ax.legend(fontsize=6, loc="upper right", framealpha=0.6)
    handles = _event_handles(runs)
    if handles:
        fig.legend(handles=handles, loc="upper right", fontsize=7, ncol=2)
    for ax in axes[-1]:
        ax.set_xlabel("t [s] from the start of the motion")
    fig.suptitle(title + " (twist of the sensor in C)", fontsize=10)
    fig.subplots_adjust(left=0.08, right=0.98, top=0.86, bottom=0.08, hspace=0.12, wspace=0.22)
    _save(fig, path)


def rmse_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(11, 3.6))
    colours = _colours(len(runs))
    errors = [feature_errors(r) for r in runs]
    for j, (name, unit, scale) in enumerate(FEATURE_UNITS):
        ax = axes[j]
        values = [feature_rmse(e)[name] for _, e, _ in errors]
        heights = [0.0 if v is None else v * scale for v in values]
        bars = ax.bar(range(len(runs)), heights, color=colours)
        for bar, value in zip(bars, values, strict=True):
            text = "n/a" if value is None else f"{value * scale:.3g}"
            ax.annotate(
                text,
                (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                ha="center",
                va="bottom",
                fontsize=7,
            )
        ax.set_xticks(range(len(runs)), [r.label for r in runs], rotation=30, ha="right", fontsize=7)
        ax.set_title(f"RMSE {name} [{unit}]", fontsize=9)
    sources = sorted({s for _, _, s in errors})
    fig.suptitle(f"{title}: {'; '.join(sources)}", fontsize=9)
    fig.subplots_adjust(left=0.06, right=0.99, top=0.85, bottom=0.25, wspace=0.3)
    _save(fig, path)


MODE_COLOURS = {"waiting": "0.75", "running": "tab:green", "stopped": STOP_COLOUR}


def safety_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 2.0 + 0.5 * len(runs)))
    for i, run in enumerate(runs):
        y = len(runs) - 1 - i
        if run.has("safety"):
            s = run.series["safety"]
            times = np.append(s["t"], run.t_end_s)
            start = 0
            for k in range(1, len(s["mode"]) + 1):
                if k == len(s["mode"]) or s["mode"][k] != s["mode"][start]:
                    ax.broken_barh(
                        [(times[start], times[k] - times[start])],
                        (y - 0.3, 0.6),
                        color=MODE_COLOURS.get(str(s["mode"][start]), "0.5"),
                    )
                    start = k
        else:
            ax.text(0.0, y, "  no safety states recorded", va="center", fontsize=8)
        labels = stop_labels([(stop.start_s, stop.reason) for stop in run.stops], run.t_end_s)
        for k, (t_stop, text) in enumerate(labels):
            # Alternating heights: neighbouring labels of different reasons do not overlap.
            ax.annotate(text, (t_stop, y + 0.32 + 0.12 * (k % 2)), fontsize=7, color=STOP_COLOUR)
        for push in run.pushes:
            ax.broken_barh(
                [(push.start_s, push.duration_s)],
                (y - 0.45, 0.9),
                facecolor="none",
                edgecolor=PUSH_COLOUR,
                hatch="///",
                lw=1.2,
            )
    from matplotlib.patches import Patch

    handles = [Patch(color=c, label=m) for m, c in MODE_COLOURS.items()]
    if any(r.pushes for r in runs):
        handles.append(Patch(facecolor="none", edgecolor=PUSH_COLOUR, hatch="///", label="push"))
    ax.legend(handles=handles, fontsize=7, loc="upper right", ncol=len(handles))
    ax.set_yticks(range(len(runs)), [r.label for r in reversed(runs)], fontsize=8)
    ax.set_ylim(-0.7, len(runs) - 0.3 + 0.5)
    ax.set_xlabel("t [s] from the start of the motion")
    ax.set_title(f"{title}: safety states", fontsize=10)
    fig.subplots_adjust(left=0.08, right=0.99, top=0.85, bottom=0.25)
    _save(fig, path)


def timing_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    colours = _colours(len(runs))
    for ax, key, what in (
        (axes[0], "latency_ms", "capture to twist [ms]"),
        (axes[1], "solve_ms", "solve time [ms]"),
    ):
        drawn = False
        for run, colour in zip(runs, colours, strict=True):
            values = run.series["twist"][key] if run.has("twist") else np.zeros(0)
            values = values[values > 0] if key == "solve_ms" else values
            if len(values):
                p = percentiles(values)
                ax.hist(
                    values,
                    bins=40,
                    color=colour,
                    alpha=0.55,
                    label=f"{run.label}: median {p['median']:.3g}, p99 {p['p99']:.3g}",
                )
                drawn = True
        if drawn:
            ax.legend(fontsize=7)
        else:
            ax.text(
                0.5,
                0.5,
                "no twists with this in the recording",
                ha="center",
                va="center",
                transform=ax.transAxes,
            )
        ax.set_xlabel(what)
        ax.set_ylabel("twists")
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.06, right=0.99, top=0.88, bottom=0.15, wspace=0.15)
    _save(fig, path)


DRAW = {
    "path": path_figure,
    "features": features_figure,
    "twist": twist_figure,
    "rmse": rmse_figure,
    "safety": safety_figure,
    "timing": timing_figure,
}


def write_figures(runs: Sequence[Run], out: Path, title: str) -> list[Path]:
    """Every figure of ``runs`` as ``out/NAME.png``, in FIGURES' order."""
    paths = []
    with warnings.catch_warnings():  # all-NaN stretches (no contact yet) are expected
        warnings.simplefilter("ignore", RuntimeWarning)
        for name in FIGURES:
            path = out / f"{name}.png"
            DRAW[name](runs, path, title)
            paths.append(path)
    return paths
