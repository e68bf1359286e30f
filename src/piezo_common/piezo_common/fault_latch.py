"""One fault latch, shared by every part of a stage that must stop when any part faults.

A stage's parts each detect faults of their own: a driver core (ADC, DAC, watchdog), a
controller (non-finite input, a stream that restarted, an exception in its step). A fault
anywhere must bring every axis to its safe voltage, and one reset must bring every part
back: so the parts do not each keep a fault and copy it to the others; they all hold the
*same* ``FaultLatch``. A part latches it, every part sees it at once (a read of
``latch.reason`` in its hot path), and a reset from any part clears it for all.

Each part (an *owner*) joins the latch with a label, the name a stage reason gives it
("driver", "compensation", "axis x: driver"...). The reason an owner reads
(``seen_by``) is what it would have latched itself: the owner that latched reads its own
words, every other reads the stage's reason, which names the origin by its label::

    >>> latch = FaultLatch(shared=True)
    >>> class Part:
    ...     def fault_latched(self): pass
    ...     def fault_cleared(self): pass
    >>> core, ctl = Part(), Part()
    >>> latch.join(core, 'driver'); latch.join(ctl, 'compensation')
    >>> latch.latch(core, 'DAC write failed')
    True
    >>> latch.seen_by(core), latch.seen_by(ctl)
    ('DAC write failed', 'driver: DAC write failed')
    >>> latch.reset()
    'driver: DAC write failed'

An owner has two hooks, called on every owner (the origin too) when the latch latches and
when it is reset: the consequences that belong to the part (a counter, an integrator
frozen, a command forgotten), not the fault itself. A part's own latch (not ``shared``)
gives its reason alone, nothing prefixed.

Not thread safe by itself: a loop and its owners share one thread, or the loop's
operations between two ticks (``FastLoop``'s request queue) serialise every change.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol


class LatchHooks(Protocol):
    """A part of a stage that holds the stage's latch (``FaultLatch.join``)."""

    def fault_latched(self) -> None:
        """The latch latched (by this owner or another): this part's consequences."""

    def fault_cleared(self) -> None:
        """The latch was reset: this part's state for control again."""


class FaultLatch:
    """The stage's one fault: '' or the first reason latched, until one reset (module
    docstring)."""

    __slots__ = ('reason', 'stage_reason', 'origin', 'latches', 'shared', '_owners',
                 '_labels')

    def __init__(self, shared: bool = False) -> None:
        # shared: a stage's latch (``share_one_latch``), whose reasons name their origin;
        # else one part's own, whose reason is the part's words alone
        self.shared = shared
        self.reason = ''                 # the origin's own words ('' : no fault)
        self.stage_reason = ''           # what every other owner reads: "<label>: reason"
        self.origin: object | None = None
        self.latches = 0                 # faults latched over the latch's life
        self._owners: list[LatchHooks] = []
        self._labels: dict[int, str] = {}

    @property
    def latched(self) -> bool:
        return self.reason != ''

    @property
    def owners(self) -> tuple[LatchHooks, ...]:
        return tuple(self._owners)

    def join(self, owner: LatchHooks, label: str = '') -> None:
        """``owner`` holds this latch from now on, named ``label`` in a stage reason."""
        if all(o is not owner for o in self._owners):
            self._owners.append(owner)
        self._labels[id(owner)] = label

    def latch(self, owner: object, reason: str) -> bool:
        """Latch ``reason`` on behalf of ``owner``; True if this latched a new fault (the
        first reason stays until ``reset``). Every owner's ``fault_latched`` runs. An empty
        reason still latches (a fault is never dropped for want of words)."""
        if self.reason:
            return False
        self._set(owner, reason or 'fault (no reason given)')
        for o in self._owners:
            o.fault_latched()
        return True

    def _set(self, owner: object, reason: str) -> None:
        label = self._labels.get(id(owner), '') if self.shared else ''
        self.reason, self.origin = reason, owner
        self.stage_reason = f'{label}: {reason}' if label else reason
        self.latches += 1

    def reset(self) -> str:
        """Clear the fault for every owner (each one's ``fault_cleared`` runs, latched or
        not: a reset also forgets what a part held for the fault); returns the stage reason
        it had ('' if none)."""
        had = self.stage_reason
        self.reason = self.stage_reason = ''
        self.origin = None
        for o in self._owners:
            o.fault_cleared()
        return had

    def seen_by(self, owner: object) -> str:
        """The reason as ``owner`` reads it: its own words if it latched, else the stage's."""
        return self.reason if owner is self.origin else self.stage_reason

    def restore(self, owner: object, reason: str) -> None:
        """A fault that ``owner`` held when its state was taken (a snapshot), without the
        hooks: a restored part is already in its fault's state."""
        self.reason = self.stage_reason = reason
        self.origin = owner if reason else None


class LatchHolder:
    """A part that holds a latch (its own until ``use_latch`` gives it a stage's): the
    fault as that part reads it. The part sets ``latch`` and joins it when built."""

    latch: FaultLatch

    @property
    def fault(self) -> bool:
        return self.latch.reason != ''

    @property
    def fault_reason(self) -> str:
        """'' or why the stage is faulted, as this part reads it (its own words if it
        latched the fault, else the stage's reason naming where it came from)."""
        return self.latch.seen_by(self)

    def use_latch(self, latch: FaultLatch, label: str) -> None:
        """Hold ``latch`` (a stage's) from now on, named ``label`` in its reasons."""
        latch.join(self, label)
        self.latch = latch

    def fault_latched(self) -> None:
        """The latch latched: this part's consequences (none by default)."""

    def fault_cleared(self) -> None:
        """The latch was reset: this part's state for control again (none by default)."""


class Shareable(Protocol):
    """What ``share_one_latch`` moves: a holder, or a loop that holds its chain's."""

    @property
    def latch(self) -> FaultLatch: ...

    @property
    def fault_reason(self) -> str: ...

    def use_latch(self, latch: FaultLatch, label: str) -> None: ...


def share_one_latch(parts: Sequence[tuple[Shareable, str]]) -> FaultLatch:
    """One new latch for every part (``(part, label)``, in order), each leaving its own.

    A fault a part held carries over as the stage's. Its origin is the faulted part with
    the shortest reason (the others read it with a label before it: the parts of a stage
    handed back from a loop process each carry their own view), its reason as that part
    read it. Every owner that was not faulted then latches it (its ``fault_latched`` runs,
    as for a new fault); one that was is already in its fault's state."""
    olds = [p.latch for p, _label in parts]
    views = [p.fault_reason for p, _label in parts]
    latch = FaultLatch(shared=True)
    for part, label in parts:
        part.use_latch(latch, label)
    faulted = [i for i, old in enumerate(olds) if old.latched]
    if faulted:
        first = min(faulted, key=lambda i: len(views[i]))
        latch._set(olds[first].origin, views[first])
        done = {id(o) for i in faulted for o in olds[i].owners}
        for o in latch.owners:
            if id(o) not in done:
                o.fault_latched()
    return latch
