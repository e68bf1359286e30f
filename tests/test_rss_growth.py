"""The soak's RSS figures: the run's slope, and the second half's, which tells a leak (the
same slope) from a bounded fill (a falling one)."""

from piezo_bringup.soak import RssGrowth


def _text(reports):
    g = RssGrowth()
    for t, mb in reports:
        g.sample(t, mb)
    return g.text()


def test_a_leak_shows_the_same_slope_in_the_second_half():
    text = _text([(60.0 * k, 100.0 + 0.5 * k) for k in range(1, 61)])
    assert text == ', +0.500 MB/min from 60 to 3600 s (+0.500 MB/min from 1860 s)'


def test_a_fill_that_stops_shows_a_flat_second_half():
    # +10 MB over the first 20 minutes, then flat
    text = _text([(60.0 * k, 100.0 + 0.5 * min(k, 20)) for k in range(1, 61)])
    assert text == ', +0.161 MB/min from 60 to 3600 s (+0.000 MB/min from 1860 s)'


def test_under_a_minute_apart_says_nothing():
    assert _text([(60.0, 100.0), (100.0, 120.0)]) == ''


def test_a_short_run_gives_no_second_half():
    assert _text([(60.0, 100.0), (120.0, 101.0), (150.0, 101.5)]) == \
        ', +1.000 MB/min from 60 to 150 s'
