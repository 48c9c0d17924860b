"""The report's figure marks: a dead service's gap is found and not drawn across; stop labels
merge instead of piling up (services/tools/report_marks.py)."""

from __future__ import annotations

import numpy as np

from services.tools.report_marks import break_at_gaps, gaps, stop_labels


def test_a_gap_in_a_50_hz_stream_is_found_and_broken() -> None:
    t = np.r_[np.arange(0, 2, 0.02), np.arange(5, 6, 0.02)]  # the controller down from 2 to 5 s
    spans = gaps(t)
    assert len(spans) == 1 and abs(spans[0][0] - 1.98) < 1e-9 and abs(spans[0][1] - 5.0) < 1e-9
    y = np.ones((t.size, 2))
    t2, y2 = break_at_gaps(t, y, spans)
    assert t2.size == t.size + 1 and np.isnan(y2).sum() == 2
    k = int(np.flatnonzero(np.isnan(y2[:, 0]))[0])
    assert t2[k - 1] < t2[k] < t2[k + 1]  # the NaN lies inside the gap, in time order


def test_a_late_message_is_no_gap_and_short_streams_have_none() -> None:
    t = np.arange(0, 2, 0.02)
    t[50:] += 0.08  # one message 80 ms late: under MIN_GAP_S
    assert gaps(t) == []
    assert gaps(np.array([0.0, 10.0])) == []
    t1, y1 = break_at_gaps(np.arange(3.0), np.arange(3.0), [])
    assert t1.tolist() == [0, 1, 2] and y1.tolist() == [0, 1, 2]


def test_stop_labels_merge_repeats_and_keep_different_reasons() -> None:
    stops = [
        (1.0, "no_contact"),
        (1.2, "no_contact"),
        (1.5, "no_contact"),
        (1.6, "stale"),
        (9.0, "no_contact"),
    ]
    assert stop_labels(stops, span_s=20.0) == [
        (1.0, "no_contact x 3"),
        (1.6, "stale"),
        (9.0, "no_contact"),
    ]
    assert stop_labels([], 10.0) == []
