"""The B-Pref scripted teachers (Lee et al. 2021), as one pure label function.

A teacher answers a pair of segments from their true per-step rewards. The rules apply in
B-Pref's order:

1. skip: if both segments' true returns are at or below `skip_threshold`, the pair is skipped;
2. equal: if the returns differ by less than `equal_threshold`, the answer is "equal";
3. myopic: returns are discounted towards the past, weight gamma^(H-1-t) (latest step 1);
4. stochastic: with a finite `beta`, a Bradley-Terry draw P[second] = sigmoid(beta * (R1 - R0));
   with beta = inf, the rational choice (ties go to "equal");
5. mistake: the answer is flipped with probability `mistake_prob`;
6. pairs masked in step 2 are reported as "equal" whatever steps 3-5 said.

Thresholds. B-Pref sets them as a fraction of the average true return of a segment, measured
over the last episodes; its code multiplies by the fraction again after the first session. Here
`thresholds()` computes them once per feedback session as

    threshold = fraction * segment_length * mean true reward per step over the last 10 episodes

and nothing else rescales them.

Answers are encoded as the target probability that the *second* segment is better:
1.0 second, 0.0 first, 0.5 equal, NaN skip. `OUTCOMES` maps these to the service's words.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

TeacherName = Literal["oracle", "noisy", "mistake", "skip", "myopic", "equal"]
FIRST, SECOND, EQUAL, SKIP = 0.0, 1.0, 0.5, math.nan


@dataclass(frozen=True)
class TeacherConfig:
    beta: float = math.inf  # inverse temperature of the Bradley-Terry draw; inf = rational
    gamma: float = 1.0  # myopia: weight of step t is gamma^(H-1-t)
    mistake_prob: float = 0.0
    skip_fraction: float = 0.0  # skip threshold as a fraction of the average segment return
    equal_fraction: float = 0.0  # equal threshold, likewise


TEACHERS: dict[str, TeacherConfig] = {
    "oracle": TeacherConfig(),
    "noisy": TeacherConfig(beta=1.0),
    "mistake": TeacherConfig(mistake_prob=0.1),
    "skip": TeacherConfig(skip_fraction=0.1),
    "myopic": TeacherConfig(gamma=0.9),
    "equal": TeacherConfig(equal_fraction=0.1),
}


@dataclass(frozen=True)
class Thresholds:
    skip: float = -math.inf
    equal: float = 0.0


def thresholds(config: TeacherConfig, mean_step_reward: float, segment_length: int) -> Thresholds:
    """The skip and equal thresholds for one feedback session (see the module docstring)."""
    segment_return = mean_step_reward * segment_length
    return Thresholds(
        skip=config.skip_fraction * segment_return if config.skip_fraction > 0 else -math.inf,
        equal=config.equal_fraction * segment_return if config.equal_fraction > 0 else 0.0,
    )


def preference_probability(rewards_first: np.ndarray, rewards_second: np.ndarray, config: TeacherConfig) -> np.ndarray:
    """P[second better] before the mistake and equal rules: 0, 1 or 0.5 (rational) or a sigmoid."""
    horizon = rewards_first.shape[-1]
    weights = config.gamma ** np.arange(horizon - 1, -1, -1, dtype=np.float64)
    margin = (np.asarray(rewards_second, np.float64) * weights).sum(-1) - (
        np.asarray(rewards_first, np.float64) * weights
    ).sum(-1)
    if math.isinf(config.beta):
        return np.where(margin > 0, 1.0, np.where(margin < 0, 0.0, 0.5))
    return 1.0 / (1.0 + np.exp(-config.beta * margin))


def label_pairs(
    rewards_first: np.ndarray,
    rewards_second: np.ndarray,
    config: TeacherConfig,
    limits: Thresholds,
    rng: np.random.Generator,
) -> np.ndarray:
    """Answers for a batch of pairs, each a [num_pairs, horizon] array of true rewards."""
    rewards_first = np.atleast_2d(np.asarray(rewards_first, np.float64))
    rewards_second = np.atleast_2d(np.asarray(rewards_second, np.float64))
    returns_first, returns_second = rewards_first.sum(-1), rewards_second.sum(-1)
    skipped = np.maximum(returns_first, returns_second) <= limits.skip  # B-Pref keeps only pairs above it
    equal = np.abs(returns_first - returns_second) < limits.equal
    probability = preference_probability(rewards_first, rewards_second, config)
    if math.isinf(config.beta):
        answers = probability.copy()  # rational: exact ties stay "equal"
    else:
        answers = (rng.random(probability.shape) < probability).astype(np.float64)
    if config.mistake_prob > 0:
        flip = rng.random(probability.shape) < config.mistake_prob
        answers = np.where(flip & (answers != EQUAL), 1.0 - answers, answers)
    answers = np.where(equal, EQUAL, answers)
    return np.where(skipped, SKIP, answers)


OUTCOMES = {FIRST: "first", SECOND: "second", EQUAL: "equal"}


def outcome_name(answer: float) -> str:
    return "skip" if math.isnan(answer) else OUTCOMES[float(answer)]


def answer_of(outcome: str) -> float:
    return {"first": FIRST, "second": SECOND, "equal": EQUAL, "skip": SKIP}[outcome]
