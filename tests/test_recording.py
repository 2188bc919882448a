"""The in-memory recording model: column validation, polarity encodings, windows and bin counts."""

from __future__ import annotations

import numpy as np
import pytest

from evlcal.service.errors import RecordingError
from evlcal.service.recording import EventArray, LidarPoints, MemoryRecording


def _ev(p, n=None):
    p = np.asarray(p)
    n = p.shape[0] if n is None else n
    return EventArray(np.arange(n) % 300, np.arange(n) % 200, np.arange(n) * 10, p)


@pytest.mark.parametrize("p", [np.array([0, 1, 1, 0], np.uint8), np.array([0, 1, 1, 0], np.int8),
                               np.array([0, 1, 1, 0], np.int64), np.array([False, True, True, False]),
                               np.array([-1, 1, 1, -1], np.int16), np.array([0.0, 1.0, 1.0, 0.0])])
def test_polarity_encodings(p):
    ev = _ev(p)
    assert ev.p.dtype == np.int8
    assert ev.p.tolist() == [-1, 1, 1, -1]


def test_polarity_all_same_sign():
    assert _ev(np.ones(5, np.int8)).p.tolist() == [1] * 5
    assert _ev(-np.ones(5, np.int8)).p.tolist() == [-1] * 5
    assert _ev(np.zeros(5, np.uint8)).p.tolist() == [-1] * 5


@pytest.mark.parametrize("p, bad", [([-1, 0, 1], "0"), ([1, 2, 1], "2"), ([0, 2, 1], "0"), ([1, -3, 1], "-3")])
def test_bad_polarity_named(p, bad):
    with pytest.raises(RecordingError, match=f"field 'p' must hold -1/\\+1 \\(or 0/1\\), got {bad}"):
        _ev(np.array(p, np.int8))


def test_columns_out_of_range_are_errors_not_wraps():
    with pytest.raises(RecordingError, match=r"field 'x' holds -1, outside the uint16 range"):
        EventArray(np.array([3, -1]), np.array([1, 2]), np.array([0, 1]), np.array([1, 1]))
    with pytest.raises(RecordingError, match=r"field 'y' holds 70000"):
        EventArray(np.array([3, 1]), np.array([1, 70000]), np.array([0, 1]), np.array([1, 1]))
    with pytest.raises(RecordingError, match=r"field 't' holds non-finite"):
        EventArray(np.array([3, 1]), np.array([1, 2]), np.array([0.0, np.nan]), np.array([1, 1]))
    with pytest.raises(RecordingError, match=r"field 'y' has 1 values, expected 2"):
        EventArray(np.array([3, 1]), np.array([1]), np.array([0, 1]), np.array([1, 1]))
    with pytest.raises(RecordingError, match=r"'xyz' must have shape \(N, 3\)"):
        LidarPoints(np.zeros((4, 2)), np.zeros(4), np.zeros(4), 0)


def test_indexing_and_slicing():
    ev = _ev(np.array([0, 1, 1, 0, 1], np.uint8))
    one = ev[2]
    assert len(one) == 1 and one.t.tolist() == [20] and one.p.tolist() == [1]
    assert ev[-1].t.tolist() == [40] and ev[-2].t.tolist() == [30]
    assert ev[1:3].t.tolist() == [10, 20]
    assert ev[ev.p > 0].t.tolist() == [10, 20, 40]
    assert ev.time_slice(10, 40).t.tolist() == [10, 20, 30]
    cat = EventArray.concatenate([ev[:2], EventArray.empty(), ev[2:]])
    assert cat.t.tolist() == ev.t.tolist() and cat.p.dtype == np.int8


def test_event_counts_stop_at_t1():
    t = np.array([0, 5, 10, 14, 15, 19, 20, 24, 25, 29])
    rec = MemoryRecording(EventArray(np.zeros(10), np.zeros(10), t, np.ones(10)))
    starts, counts = rec.event_counts(10, 0, 25)
    assert starts.tolist() == [0, 10, 20]
    assert counts.tolist() == [2, 4, 2]  # [20, 25) only: 20, 24; not 25, 29
    starts, counts = rec.event_counts(10, 0, 30)
    assert counts.tolist() == [2, 4, 4]
    with pytest.raises(RecordingError, match="bin_ns must be positive, got 0"):
        rec.event_counts(0)
