"""learn_scan's closing summary: period 0 (the run's start, faded in) is not read as first
sight; period 1 is printed beside it, and a stall says so."""

from types import SimpleNamespace

from piezo_bringup.learn_scan import print_summary


def _period(k, pct, state='learning'):
    return SimpleNamespace(period=k, erms_pct=pct, erms_m=pct * 6e-7, state=state)


def test_the_summary_names_period_0_as_the_start_and_gives_period_1(capsys):
    runs = [_period(0, 0.186, 'start transient: not learned'), _period(1, 0.290),
            *[_period(k, 0.0125 + 0.001 * (k % 2)) for k in range(2, 20)]]
    print_summary(runs)
    out = capsys.readouterr().out
    assert 'e_rms first 0.18600 % (period 0, the start), period 1 0.29000 %' in out
    assert 'best 0.01250 % (period 2)' in out
    assert 'stopped improving: no period better than period 2 in the last 17' in out


def test_one_period_prints_no_period_1(capsys):
    print_summary([_period(0, 0.1, 'start transient: not learned')])
    out = capsys.readouterr().out
    assert 'period 1' not in out and 'e_rms first 0.10000 %' in out
