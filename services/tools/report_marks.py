"""What the report's figures draw beside the data: a stream's gaps (a service down), and the
safety stops' labels merged so that they do not pile up. Pure: numbers in, numbers out."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

GAP_PERIODS = 5.0  # a gap: more than this many of the stream's median periods without a message
MIN_GAP_S = 0.25  # and at least this long [s] (a late message is no gap)


def gaps(
    t: np.ndarray, periods: float = GAP_PERIODS, min_gap_s: float = MIN_GAP_S
) -> list[tuple[float, float]]:
    """The intervals [s] of ``t`` (sorted message times) with no message for longer than
    ``periods`` median periods and ``min_gap_s``: where the stream's service was down."""
    t = np.asarray(t, dtype=float)
    if t.size < 3:
        return []
    dt = np.diff(t)
    limit = max(periods * float(np.median(dt)), min_gap_s)
    return [(float(t[k]), float(t[k + 1])) for k in np.flatnonzero(dt > limit)]


def break_at_gaps(
    t: np.ndarray, y: np.ndarray, spans: Sequence[tuple[float, float]]
) -> tuple[np.ndarray, np.ndarray]:
    """``t`` and ``y`` (rows per time) with a NaN row inside each gap, so that a line plot does not
    draw straight across it."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if not spans:
        return t, y
    cuts = np.searchsorted(t, [b for _, b in spans])
    mids = [(a + b) / 2 for a, b in spans]
    nan_row = np.full((len(spans), *y.shape[1:]), np.nan)
    return np.insert(t, cuts, mids), np.insert(y, cuts, nan_row, axis=0)


def stop_labels(
    stops: Sequence[tuple[float, str]], span_s: float, share: float = 0.06
) -> list[tuple[float, str]]:
    """One label per run of stops with the same reason that lie within ``share`` of the time axis
    (``span_s``) of each other: (its first stop's time, "reason" or "reason x N")."""
    out: list[tuple[float, str]] = []
    width = max(span_s, 1e-9) * share
    group_start, reason, count, last = 0.0, "", 0, -np.inf
    for t, r in sorted(stops):
        if count and r == reason and t - last <= width:
            count += 1
        else:
            if count:
                out.append((group_start, reason if count == 1 else f"{reason} x {count}"))
            group_start, reason, count = t, r, 1
        last = t
    if count:
        out.append((group_start, reason if count == 1 else f"{reason} x {count}"))
    return out
