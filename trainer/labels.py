"""Where labels come from: one small interface for a scripted teacher and the service.

The loop `submit`s the queries of a feedback session and later `collect`s whatever answers have
arrived. A scripted teacher answers at once; people answer whenever they get to it.
Answers are P[second better]: 1.0, 0.0, 0.5 (equal), NaN (skip; never trained on).

What only an asynchronous source has, the loop looks up by name: `max_unanswered` (the cap on
queries asked and not yet answered), `withdrawn()` (queries the service took back), `progress()`
(where training is, for the age of each answer), `report()` and `finish()`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from . import teachers


@dataclass
class PendingQuery:
    key: int  # the trainer's own id for the query
    first_start: int
    second_start: int
    first_inputs: np.ndarray  # [H, obs+act], copied at query time (the buffer may overwrite them)
    second_inputs: np.ndarray
    first_true_rewards: np.ndarray  # [H]
    second_true_rewards: np.ndarray
    selection: dict = field(default_factory=dict)
    first_sim_states: np.ndarray | None = None  # [H, sim_state_dim], for rendering the pair
    second_sim_states: np.ndarray | None = None


@dataclass(frozen=True)
class SessionContext:
    mean_step_reward: float  # true reward per step over the last 10 episodes (teacher thresholds)
    segment_length: int
    step: int = 0  # env steps and SAC updates when the pairs were selected: each answer's age counts from here
    updates: int = 0


class LabelSource(Protocol):
    asynchronous: bool  # True: the loop keeps training and folds answers in as they come

    def submit(self, queries: list[PendingQuery], context: SessionContext) -> object: ...
    def collect(self, wait: bool = False) -> list[tuple[int, float]]: ...


class ScriptedTeacher:
    """An in-process B-Pref teacher: answers every submitted query at once."""

    asynchronous = False

    def __init__(self, name: str, rng: np.random.Generator) -> None:
        if name not in teachers.TEACHERS:
            raise ValueError(f"unknown teacher {name!r}; choose from {', '.join(teachers.TEACHERS)}")
        self.name = name
        self.config = teachers.TEACHERS[name]
        self.rng = rng
        self._answered: list[tuple[int, float]] = []

    def submit(self, queries: list[PendingQuery], context: SessionContext) -> None:
        if not queries:
            return
        limits = teachers.thresholds(self.config, context.mean_step_reward, context.segment_length)
        answers = teachers.label_pairs(
            np.stack([q.first_true_rewards for q in queries]),
            np.stack([q.second_true_rewards for q in queries]),
            self.config,
            limits,
            self.rng,
        )
        self._answered += [(q.key, float(a)) for q, a in zip(queries, answers)]

    def collect(self, wait: bool = False) -> list[tuple[int, float]]:
        answered, self._answered = self._answered, []
        return answered

    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "answered": list(self._answered)}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        self._answered = list(state["answered"])


class LabelDataset:
    """Every labelled pair so far, with the segment inputs copied at query time."""

    def __init__(self, segment_length: int, input_dim: int) -> None:
        self.first = np.zeros((0, segment_length, input_dim), np.float32)
        self.second = np.zeros((0, segment_length, input_dim), np.float32)
        self.answers = np.zeros(0, np.float64)

    def __len__(self) -> int:
        return len(self.answers)

    def add(self, queries: list[PendingQuery], answers: list[float]) -> None:
        if not queries:
            return
        self.first = np.concatenate([self.first, np.stack([q.first_inputs for q in queries])])
        self.second = np.concatenate([self.second, np.stack([q.second_inputs for q in queries])])
        self.answers = np.concatenate([self.answers, np.asarray(answers, np.float64)])

    def counts(self) -> dict[str, int]:
        a = self.answers
        return {
            "first": int(np.sum(a == 0.0)),
            "second": int(np.sum(a == 1.0)),
            "equal": int(np.sum(a == 0.5)),
            "skip": int(np.sum(np.isnan(a))),
        }

    def state(self) -> dict:
        return {"first": self.first, "second": self.second, "answers": self.answers}

    def load_state(self, state: dict) -> None:
        self.first, self.second, self.answers = state["first"], state["second"], state["answers"]
