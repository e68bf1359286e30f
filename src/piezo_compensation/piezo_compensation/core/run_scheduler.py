"""The loop's runs: the one playing, the one queued for a later sample, the learner of a run
that just ended, and the learned tables runs leave behind.

Apart from ``ControlLoop`` because it is bookkeeping between samples: a run is queued
(``queue``) where it is asked for, takes over at its start sample, ends after its last
one, and a learning run's period reports and best table are collected after each step
(``service``). The per-sample part, which run sample k plays, stays in
``ControlLoop._current_run``, reading this object's slots directly.
"""

from typing import Any

from .learning import LearningStore, PeriodicLearner, PeriodReport
from .loop_runs import PreparedRun, TrajectoryRun, learning_run, plain_run
from .loop_settings import LoopSettings


class RunScheduler:
    """Which runs exist: ``run`` (playing), ``pending`` (starts at its ``start_k``),
    ``ended_learner`` (its last report and table still to collect), ``store`` (the best
    table of each trajectory learned)."""

    __slots__ = ('run', 'pending', 'ended_learner', 'next_run_id', 'store')

    def __init__(self) -> None:
        self.run: TrajectoryRun | None = None
        self.pending: TrajectoryRun | None = None
        self.ended_learner: PeriodicLearner | None = None
        self.next_run_id = 1
        self.store = LearningStore()

    def queue(self, prepared: PreparedRun, settings: LoopSettings, start_k: int,
              reference_m: float) -> TrajectoryRun:
        """The run of ``prepared`` from sample ``start_k``, from the present reference
        ``reference_m`` (a learning run from the table stored for its trajectory)."""
        if prepared.learn:
            key = prepared.spec.period_key(settings.chain.rate_hz)
            run = learning_run(prepared, settings, self.next_run_id, start_k, reference_m,
                               self.store.get(key))
        else:
            run = plain_run(prepared, settings, self.next_run_id, start_k, reference_m)
        self.next_run_id += 1
        self.pending = run
        return run

    def stop(self) -> None:
        """No run from the next sample on (a learning run's table is still collected)."""
        self.end()
        self.pending = None

    def end(self) -> None:
        """The playing run is over."""
        if self.run is not None and self.run.learner is not None:
            self.ended_learner = self.run.learner
        self.run = None

    def service(self, last_k: int, rate_hz: float) -> PeriodReport | None:
        """After the step of sample ``last_k``: the report of a period that just ended
        (None if none), and the best table of a learning run whose last sample this was,
        or that ended, into ``store``."""
        report = None
        run = self.run
        lr = run.learner if run is not None else self.ended_learner
        if lr is not None and lr.due:
            report = lr.finish_period()
        if run is not None and lr is not None and last_k >= run.start_k + run.n_samples - 1:
            self._keep(lr, rate_hz)                   # its last sample has been stepped
        ended = self.ended_learner
        if ended is not None:
            self.ended_learner = None
            self._keep(ended, rate_hz)
        return report

    def _keep(self, lr: PeriodicLearner, rate_hz: float) -> None:
        if lr.history and not lr.stored and lr.best_erms < float('inf'):   # learned
            lr.stored = True
            self.store.put(lr.best_table(rate_hz))

    def snapshot(self) -> tuple[Any, Any, Any, int, tuple[Any, ...]]:
        """(run, pending, ended learner, next run id, tables) as plain data."""
        return (None if self.run is None else self.run.snapshot(),
                None if self.pending is None else self.pending.snapshot(),
                None if self.ended_learner is None else self.ended_learner.snapshot(),
                self.next_run_id, tuple(self.store.tables.values()))

    def restore(self, run: Any, pending: Any, ended: Any, next_run_id: int,
                tables: tuple[Any, ...]) -> None:
        """The state of ``snapshot``."""
        self.run = None if run is None else TrajectoryRun.from_snapshot(run)
        self.pending = None if pending is None else TrajectoryRun.from_snapshot(pending)
        self.ended_learner = None if ended is None else PeriodicLearner.from_snapshot(ended)
        self.next_run_id = next_run_id
        for table in tables:
            self.store.put(table)
