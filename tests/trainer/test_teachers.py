"""The B-Pref teachers' rules on hand-made reward sequences, and their symmetry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from trainer.teachers import (
    EQUAL,
    FIRST,
    SECOND,
    TEACHERS,
    TeacherConfig,
    Thresholds,
    label_pairs,
    outcome_name,
    preference_probability,
    thresholds,
)

rng = lambda seed=0: np.random.default_rng(seed)  # noqa: E731
NO_LIMITS = Thresholds()


def test_oracle_prefers_the_larger_return():
    first = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    second = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 2.0]])
    answers = label_pairs(first, second, TEACHERS["oracle"], NO_LIMITS, rng())
    assert answers.tolist() == [FIRST, SECOND, EQUAL]  # exact tie: equal


def test_skip_rule_uses_the_larger_return():
    first = np.array([[0.1, 0.1], [0.1, 0.1]])
    second = np.array([[0.2, 0.2], [0.9, 0.9]])
    answers = label_pairs(first, second, TEACHERS["oracle"], Thresholds(skip=1.0), rng())
    assert math.isnan(answers[0]) and answers[1] == SECOND  # max(0.2, 0.4) < 1 skipped; 1.8 kept


def test_equal_rule_masks_close_pairs_after_other_rules():
    first = np.array([[1.0, 1.0], [1.0, 1.0]])
    second = np.array([[1.0, 1.2], [3.0, 3.0]])
    config = TeacherConfig(mistake_prob=1.0)  # would flip every answer
    answers = label_pairs(first, second, config, Thresholds(equal=0.5), rng())
    assert answers[0] == EQUAL  # |2.0 - 2.2| < 0.5: equal, whatever the mistake did
    assert answers[1] == FIRST  # a strict preference, flipped by the certain mistake


def test_myopic_weights_recent_steps_more():
    # plain sums: first 10 > second 9; with gamma = 0.9, 10 * 0.9**3 = 7.29 < 9: the late reward wins
    first = np.array([[10.0, 0.0, 0.0, 0.0]])
    second = np.array([[0.0, 0.0, 0.0, 9.0]])
    assert label_pairs(first, second, TEACHERS["oracle"], NO_LIMITS, rng())[0] == FIRST
    assert label_pairs(first, second, TEACHERS["myopic"], NO_LIMITS, rng())[0] == SECOND
    weights = 0.9 ** np.arange(3, -1, -1)
    assert weights[-1] == 1.0  # the latest step has weight 1


def test_mistake_flips_about_a_tenth():
    first = np.zeros((20_000, 3))
    second = np.ones((20_000, 3))
    answers = label_pairs(first, second, TEACHERS["mistake"], NO_LIMITS, rng(3))
    assert abs(np.mean(answers == FIRST) - 0.1) < 0.01


def test_noisy_teacher_follows_bradley_terry():
    first = np.zeros((40_000, 1))
    second = np.full((40_000, 1), 1.0)
    answers = label_pairs(first, second, TEACHERS["noisy"], NO_LIMITS, rng(4))
    assert abs(np.mean(answers == SECOND) - 1 / (1 + math.exp(-1.0))) < 0.01


def test_thresholds_scale_with_the_average_segment_return():
    limits = thresholds(TEACHERS["skip"], mean_step_reward=0.5, segment_length=50)
    assert limits.skip == pytest.approx(0.1 * 25.0) and limits.equal == 0.0
    assert thresholds(TEACHERS["equal"], 0.5, 50).equal == pytest.approx(2.5)
    assert thresholds(TEACHERS["oracle"], 0.5, 50) == Thresholds()


def test_outcome_names():
    assert [outcome_name(a) for a in (FIRST, SECOND, EQUAL, math.nan)] == ["first", "second", "equal", "skip"]


rewards = arrays(np.float64, (6, 5), elements=st.floats(-10, 10, allow_nan=False))


@settings(max_examples=60, deadline=None)
@given(rewards, rewards, st.sampled_from(["oracle", "skip", "myopic", "equal"]))
def test_deterministic_teachers_are_antisymmetric(first, second, name):
    config = TEACHERS[name]
    limits = thresholds(config, mean_step_reward=1.0, segment_length=5)
    forward = label_pairs(first, second, config, limits, rng())
    backward = label_pairs(second, first, config, limits, rng())
    skipped = np.isnan(forward)
    assert np.array_equal(skipped, np.isnan(backward))
    assert np.allclose(forward[~skipped], 1.0 - backward[~skipped])


@settings(max_examples=60, deadline=None)
@given(rewards, rewards, st.sampled_from(list(TEACHERS)))
def test_every_teacher_is_antisymmetric_in_probability(first, second, name):
    config = TEACHERS[name]
    p = preference_probability(first, second, config)
    q = preference_probability(second, first, config)
    assert np.allclose(p, 1.0 - q)


def test_stochastic_teachers_are_antisymmetric_in_frequency():
    r = rng(9)
    first, second = r.normal(size=(1, 4)).repeat(20_000, 0), r.normal(size=(1, 4)).repeat(20_000, 0)
    for name in ("noisy", "mistake"):
        forward = label_pairs(first, second, TEACHERS[name], NO_LIMITS, rng(1))
        backward = label_pairs(second, first, TEACHERS[name], NO_LIMITS, rng(2))
        assert abs(np.mean(forward == SECOND) - np.mean(backward == FIRST)) < 0.02
