"""Wilson score intervals against values computed by hand (eventvla.stats)."""

import math

import pytest

from eventvla.stats import format_rate, intervals_overlap, wilson_interval


def test_wilson_interval_known_values():
    # 10 of 20: p = 0.5, z = 1.96: centre 0.5, half-width z sqrt(0.25/20 + z^2/1600) / (1 + z^2/20)
    z = 1.959963984540054
    half = z * math.sqrt(0.25 / 20 + z * z / 1600) / (1 + z * z / 20)
    assert wilson_interval(10, 20) == pytest.approx((0.5 - half, 0.5 + half))
    assert wilson_interval(10, 20) == pytest.approx((0.299298, 0.700702), abs=1e-6)
    # the ends never collapse: 0 of 20 is 0-16 %, 20 of 20 is 84-100 %
    assert wilson_interval(0, 20) == pytest.approx((0.0, 0.161125), abs=1e-6)
    assert wilson_interval(20, 20) == pytest.approx((0.838875, 1.0), abs=1e-6)
    assert wilson_interval(1, 1) == pytest.approx((0.206549, 1.0), abs=1e-6)
    # 40 trials are narrower than 20 at the same rate
    lo20, hi20 = wilson_interval(10, 20)
    lo40, hi40 = wilson_interval(20, 40)
    assert hi40 - lo40 < hi20 - lo20
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 4)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(-1, 4)


def test_formatting_and_overlap():
    assert format_rate(10, 20) == "50 [30-70]"
    assert format_rate(0, 20) == "0 [0-16]"
    assert format_rate(0, 0) == "-"
    # 50 % of 20 and 65 % of 20 overlap (within noise); 10 % and 90 % of 20 do not
    assert intervals_overlap(wilson_interval(10, 20), wilson_interval(13, 20))
    assert not intervals_overlap(wilson_interval(2, 20), wilson_interval(18, 20))
    assert intervals_overlap(None, (0.1, 0.2))
