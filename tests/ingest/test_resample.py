"""The resampling rule on hand-made stamps (golden values)."""

import numpy as np

from eventvla.ingest.resample import event_frames, hold, latency_stats, make_grid


def test_grid_starts_half_a_period_after_the_latest_first_stamp_and_covers_the_overlap():
    stamps = {"cam": np.array([0.002, 0.035, 0.068, 0.101]), "state": np.arange(0.0, 0.12, 0.01)}
    grid = make_grid(stamps, fps=30, phase=0.5)
    t0 = 0.002 + 0.5 / 30
    np.testing.assert_allclose(grid, t0 + np.arange(3) / 30)
    # with stamp jitter < half a period, the 30 Hz stream gives each frame its own sample
    index, ok, age = hold(stamps["cam"], grid, max_age_s=0.05)
    assert index.tolist() == [0, 1, 2] and ok.all()
    np.testing.assert_allclose(age, grid - stamps["cam"][:3])


def test_hold_marks_samples_older_than_max_age_missing_and_never_looks_ahead():
    stamps = np.array([0.0, 0.1, 0.5])
    grid = np.array([-0.01, 0.05, 0.12, 0.3, 0.5])
    index, ok, age = hold(stamps, grid, max_age_s=0.05)
    assert ok.tolist() == [False, True, True, False, True]
    assert index.tolist() == [0, 0, 1, 1, 2]
    assert np.isinf(age[0]) and abs(age[3] - 0.2) < 1e-12


def test_disjoint_streams_give_an_empty_grid():
    assert len(make_grid({"a": np.array([0.0, 0.1]), "b": np.array([1.0, 1.1])}, 30, 0.5)) == 0


def test_event_marks_first_frame_at_or_after_it_and_minus_one_past_the_end():
    grid = np.array([0.0, 0.1, 0.2])
    assert event_frames(np.array([0.05, 0.1, 0.25, -1.0]), grid).tolist() == [1, 1, -1, 0]


def test_latency_stats_in_milliseconds():
    s = latency_stats(np.array([0.001, 0.002, 0.003]))
    assert s["mean_ms"] == 2.0 and s["max_ms"] == 3.0 and s["p50_ms"] == 2.0
