"""The loop with a label source that answers at a pace of its own (a stand-in for people):
the cap on unanswered queries, deferred sessions, and queries the service withdrew."""

from __future__ import annotations

from dataclasses import replace

from trainer.config import preset
from trainer.labels import PendingQuery, SessionContext
from trainer.loop import Trainer


class SlowSource:
    """Answers, at its n-th `collect`, as many of the oldest open queries as `schedule[n]` says
    (all: -1), and records what it was asked when; `withdraws` takes back every open query at
    each later session, as the service does with `withdraw_superseded` when nobody labels."""

    asynchronous = True

    def __init__(self, cap: int | None, schedule: dict[int, int], withdraws: bool = False) -> None:
        self.max_unanswered = cap
        self.schedule = schedule
        self.withdraws = withdraws
        self.open: list[int] = []
        self.collects = 0
        self.asked: list[tuple[int, int]] = []  # (step, queries) of each session
        self.most_open = 0
        self._withdrawn: list[int] = []

    def submit(self, queries: list[PendingQuery], context: SessionContext) -> None:
        if self.withdraws:
            self._withdrawn, self.open = self.open, []
        self.open += [q.key for q in queries]
        self.asked.append((context.step, len(queries)))
        self.most_open = max(self.most_open, len(self.open))

    def collect(self, wait: bool = False) -> list[tuple[int, float]]:
        self.collects += 1
        count = self.schedule.get(self.collects, 0)
        answered, self.open = (self.open, []) if count < 0 else (self.open[:count], self.open[count:])
        return [(key, 0.0) for key in answered]

    def withdrawn(self) -> list[int]:
        taken, self._withdrawn = self._withdrawn, []
        return taken


def tiny(steps: int):
    # walker's episodes are 1000 steps; with answers at moments of their own, sessions fall at an episode's end
    return replace(preset("tiny", "walker_walk"), scheme="uniform", steps=steps, eval_every_steps=steps)


def test_a_session_due_at_the_cap_is_deferred_until_answers_make_room(tmp_path):
    # collects: 1 in the session at 1000, 2 at 2000 (4 answers), 3 in that session, 4 at 3000, 5 at 4000 (all)
    source = SlowSource(cap=10, schedule={2: 4, 5: -1})
    trainer = Trainer(tiny(5000), tmp_path, label_source=source)
    counters = trainer.run(progress=False)
    # 1000: 10 asked; 2000: 4 answered, room for 4; 3000: 10 open, deferred; 4000: all answered, asked
    assert source.asked == [(1000, 10), (2000, 4), (4000, 10)]
    assert source.most_open == 10 and counters.sessions_deferred == 1 and not counters.deferring
    assert counters.queries == 24 and counters.labels == 14 and len(trainer.pending) == 10  # only what was asked
    assert counters.steps_since_session == 1000  # the deferral does not bring the next session sooner


def test_without_a_cap_every_due_session_is_asked(tmp_path):
    source = SlowSource(cap=None, schedule={})
    counters = Trainer(tiny(4000), tmp_path, label_source=source).run(progress=False)
    assert source.asked == [(1000, 10), (2000, 10), (3000, 10)] and source.most_open == 30
    assert counters.sessions_deferred == 0 and counters.queries == 30


def test_withdrawn_queries_give_their_budget_back(tmp_path):
    source = SlowSource(cap=None, schedule={}, withdraws=True)
    trainer = Trainer(tiny(4000), tmp_path, label_source=source)
    counters = trainer.run(progress=False)
    assert source.asked == [(1000, 10), (2000, 10), (3000, 10)]
    assert counters.withdrawn == 20 and counters.queries == 10  # the budget of 30 counts what is still asked
    assert sorted(trainer.pending) == sorted(source.open) and len(trainer.pending) == 10
