"""The lockstep sims' rule for asking again for a command (``piezo_sim.command_resend``)."""

from piezo_sim.command_resend import CommandResend


def test_attempts_every_after_s_of_waiting_and_afresh_for_a_new_sample():
    r = CommandResend(2.0)
    assert r.due(5, 1.9) == 0
    assert r.due(5, 2.0) == 1            # the same subscription
    assert r.due(5, 3.9) == 0
    assert r.due(5, 4.1) == 2            # from here on through a new one
    assert r.due(5, 5.0) == 0
    assert r.due(6, 0.5) == 0            # the next sample: counted from its own sending
    assert r.due(6, 2.0) == 1
    assert r.resent_samples == 3 and r.resubscriptions == 0
