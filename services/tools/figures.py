"""Figures like the paper's, from trial results: the path's top view, feature errors, the twist."""

from __future__ import annotations

import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt
import numpy as np

from shared.sim.trial import TrialResult

FEATURE_LABELS = (r"$r_e$ [mm]", r"$\beta_e$ [rad]", r"$\alpha_e$ [rad]", r"$\delta_e$ [mm]")
FEATURE_SCALE = (1e3, 1.0, 1.0, 1e3)  # SI to the plotted unit
TWIST_LABELS = (r"$v_x$", r"$v_y$", r"$v_z$", r"$\omega_x$", r"$\omega_y$", r"$\omega_z$")


def path_figure(results: list[TrialResult], path: Path, title: str) -> None:
    """Top view (base x-y) of the gel's contact point over the contour, every trial."""
    fig, ax = plt.subplots(figsize=(6, 5))
    contour = results[0].contour_points
    ax.plot(contour[:, 0] * 1e3, contour[:, 1] * 1e3, color="0.6", lw=4, alpha=0.6, label="contour")
    for result in results:
        points = result.series["contact_point"]
        ok = np.all(np.isfinite(points), axis=1)
        label = f"trial {result.trial}" + ("" if result.metrics.completed else f" ({result.end_reason})")
        ax.plot(points[ok, 0] * 1e3, points[ok, 1] * 1e3, lw=1.2, label=label)
        if ok.any():
            ax.plot(points[ok, 0][0] * 1e3, points[ok, 1][0] * 1e3, "k.", ms=6)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    span = np.ptp(contour[:, :2], axis=0)
    if span.min() > 0.1 * span.max():
        ax.set_aspect("equal")
    else:  # a nearly straight contour: stretch the lateral axis so the path's deviations show
        ax.set_ylabel("y [mm] (not to scale)")
    ax.set_title(title)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _common_time(results: list[TrialResult], key: str) -> tuple[np.ndarray, np.ndarray]:
    """Stack one series of every trial on the shortest common time base (NaN-padded)."""
    length = max(len(r.series["t"]) for r in results)
    dt = results[0].series["t"][1] - results[0].series["t"][0] if length > 1 else 0.02
    width = results[0].series[key].shape[1]
    stacked = np.full((len(results), length, width), np.nan)
    for i, r in enumerate(results):
        stacked[i, : len(r.series["t"])] = r.series[key]
    return np.arange(length) * dt, stacked


def errors_figure(results: list[TrialResult], xi_desired: np.ndarray, path: Path, title: str) -> None:
    """True feature errors xi_d - xi: mean and spread (one standard deviation) over trials."""
    t, xi = _common_time(results, "xi_true")
    errors = xi_desired - xi
    fig, axes = plt.subplots(4, 1, figsize=(6, 7), sharex=True)
    for j, ax in enumerate(axes):
        e = errors[:, :, j] * FEATURE_SCALE[j]
        with warnings.catch_warnings():  # trials that ended early leave all-NaN columns
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(e, axis=0)
            std = np.nanstd(e, axis=0)
        ax.plot(t, mean, lw=1.2)
        ax.fill_between(t, mean - std, mean + std, alpha=0.3)
        ax.axhline(0, color="0.5", lw=0.6)
        ax.set_ylabel(FEATURE_LABELS[j])
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def twist_figure(results: list[TrialResult], path: Path, title: str) -> None:
    """The commanded twist: mean and spread over trials, with the desired forward speed."""
    t, twist = _common_time(results, "twist")
    fig, axes = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(twist, axis=0)
        std = np.nanstd(twist, axis=0)
    for j in range(3):
        axes[0].plot(t, mean[:, j] * 1e2, lw=1.2, label=TWIST_LABELS[j])
        axes[0].fill_between(t, (mean[:, j] - std[:, j]) * 1e2, (mean[:, j] + std[:, j]) * 1e2, alpha=0.25)
        axes[1].plot(t, mean[:, 3 + j], lw=1.2, label=TWIST_LABELS[3 + j])
        axes[1].fill_between(t, mean[:, 3 + j] - std[:, 3 + j], mean[:, 3 + j] + std[:, 3 + j], alpha=0.25)
    length = max(len(r.series["t"]) for r in results)
    v_xd = np.full((len(results), length), np.nan)
    for i, r in enumerate(results):
        v_xd[i, : len(r.series["t"])] = r.series["forward_speed_desired"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        axes[0].plot(t, np.nanmean(v_xd, axis=0) * 1e2, "k--", lw=0.8, label=r"$v_{xd}$")
    axes[0].set_ylabel("linear [cm/s]")
    axes[1].set_ylabel("angular [rad/s]")
    axes[1].set_xlabel("t [s]")
    axes[0].legend(fontsize=7, ncol=4)
    axes[1].legend(fontsize=7, ncol=3)
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def write_trial_figures(
    results: list[TrialResult], xi_desired: np.ndarray, out: Path, title: str
) -> list[Path]:
    paths = [out / "path.png", out / "errors.png", out / "twist.png"]
    path_figure(results, paths[0], title)
    errors_figure(results, xi_desired, paths[1], title)
    twist_figure(results, paths[2], title)
    return paths
