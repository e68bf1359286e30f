"""A ``ControlLoop``'s state as a value (``snapshots.LoopSnapshot``) and back.

Why apart from the loop: taking and restoring the state is one concern (the loop process
hands a running loop over as plain data, and tests compare a restored twin sample by
sample), and it touches every part of the loop at once; the loop itself only says when.
"""

from typing import Any

from .snapshots import LoopSnapshot


def take(loop: Any) -> LoopSnapshot:
    """Everything the next samples of ``loop`` (a ``ControlLoop``) depend on."""
    mailbox = loop._mailbox
    run, pending_run, ended, next_run_id, tables = loop.runs.snapshot()
    preview = loop._preview
    return LoopSnapshot(
        loop.settings, mailbox[0] if mailbox else None, loop.lockstep, loop.chain.snapshot(),
        loop.supervisor.state(), tuple(loop.counters.as_dict().items()), loop.setpoint_m,
        loop.last_k, loop._last_y, next_run_id, None if preview is None else preview.state(),
        run, pending_run, ended, tables)


def restore(loop: Any, s: LoopSnapshot) -> None:
    """``loop``, built from ``s.settings``, in the state ``s`` was taken in."""
    loop.chain.restore(s.chain)
    loop.supervisor.restore(s.supervisor)
    for name, value in s.counters:
        setattr(loop.counters, name, value)
    loop.setpoint_m, loop.last_k, loop._last_y = s.setpoint_m, s.last_k, s.last_y_m
    loop._preview = loop._make_preview(s.settings)
    if loop._preview is not None and s.preview is not None:
        loop._preview.restore(s.preview)
    loop.runs.restore(s.run, s.pending_run, s.ended_learner, s.next_run_id, s.tables)
    if s.pending_settings is not None:
        loop._mailbox.append(s.pending_settings)
