"""When a lockstep sim asks again for the command of the sample it sent (one rule for the
one-axis and the stage sim).

Why: a lockstep sim advances only on the command of its last sample. If that command never
arrives while the compensation node is alive (a message or a match lost; seen when a sim
node was made anew in a process that had one before, whose command subscription then
delivered nothing), the clock would stop for good. So every ``after_s`` of waiting the
sample goes out again; from the second attempt on through a new command subscription. The
compensation node answers a repeated sample with the command it already computed.

Nothing here runs per sample: the attempts are counted against the sample index the
supervisor sees, so a new sample needs no reset.
"""


class CommandResend:
    __slots__ = ('after_s', 'resent_samples', 'resubscriptions', '_sample', '_attempts')

    def __init__(self, after_s: float) -> None:
        self.after_s = float(after_s)
        self.resent_samples = 0          # samples sent again (every attempt counts)
        self.resubscriptions = 0         # command subscriptions made anew (the node counts)
        self._sample = -1
        self._attempts = 0

    def due(self, sample: int, waited_s: float) -> int:
        """0, or the attempt to make now for ``sample`` after ``waited_s`` without its
        command: 1 through the same subscription, 2 and on through a new one."""
        if sample != self._sample:
            self._sample, self._attempts = sample, 0
        if waited_s < self.after_s * (self._attempts + 1):
            return 0
        self._attempts += 1
        self.resent_samples += 1
        return self._attempts
