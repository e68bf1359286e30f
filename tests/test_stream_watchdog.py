"""The compensation node's stream watchdog rule (``core.supervision.StreamWatchdog``), on a
hand-driven clock: an outage while the checker runs on time is a fault; a pause of the
checker's own process is not (the soak's ``driver_watchdog`` case: a compensation node that
did not run for 0.1-0.15 s latched 'displacement stream stopped' on its first check back,
after the operator had reset it, and the stage never tracked again)."""

from piezo_compensation.core.supervision import StreamWatchdog

TIMEOUT, PERIOD = 0.1, 0.025


def _ticks(wd, t0, t1, sample_every=None):
    """Checks every PERIOD from t0 to t1 (samples every ``sample_every`` s); the first
    check that reported a stopped stream, or None."""
    t, next_sample = t0, t0
    while t <= t1 + 1e-12:
        if sample_every is not None and t >= next_sample:
            wd.sample(t)
            next_sample += sample_every
        if wd.check(t):
            return t
        t += PERIOD
    return None


def test_a_stream_that_stops_while_the_checker_runs_is_a_fault_within_the_timeout():
    wd = StreamWatchdog(TIMEOUT, PERIOD, 0.0)
    assert _ticks(wd, 0.0, 1.0, sample_every=0.001) is None
    fired = _ticks(wd, 1.0 + PERIOD, 2.0)
    assert fired is not None and TIMEOUT < fired - 1.0 <= TIMEOUT + PERIOD + 1e-9
    assert not wd.armed and _ticks(wd, 2.0, 3.0) is None, 'reported once, then disarmed'


def test_a_pause_of_the_checker_itself_is_not_an_outage():
    for pause_s in (0.06, 0.1, 0.15, 0.3, 5.0):
        wd = StreamWatchdog(TIMEOUT, PERIOD, 0.0)
        assert _ticks(wd, 0.0, 1.0, sample_every=0.001) is None
        t = 1.0 + pause_s            # the process was not running; samples queued meanwhile
        assert not wd.check(t), pause_s
        # back: the queued samples are taken within the next periods
        assert _ticks(wd, t + PERIOD, t + 1.0, sample_every=0.001) is None, pause_s


def test_after_a_pause_a_real_outage_is_still_caught():
    wd = StreamWatchdog(TIMEOUT, PERIOD, 0.0)
    _ticks(wd, 0.0, 1.0, sample_every=0.001)
    assert not wd.check(1.5)                          # paused 0.5 s, stream silent since
    fired = _ticks(wd, 1.5 + PERIOD, 2.5)
    assert fired is not None and fired - 1.5 <= TIMEOUT + PERIOD + 1e-9


def test_hold_stops_judging_until_the_next_sample():
    wd = StreamWatchdog(TIMEOUT, PERIOD, 0.0)
    _ticks(wd, 0.0, 1.0, sample_every=0.001)
    wd.hold()
    assert _ticks(wd, 1.0 + PERIOD, 3.0) is None, 'a planned stop is not a fault'
    wd.sample(3.0)
    assert _ticks(wd, 3.0 + PERIOD, 4.0) is not None, 'armed again by the next sample'
