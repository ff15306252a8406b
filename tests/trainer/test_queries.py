"""Query schemes: scores against hand-computed values, and candidates that stay in bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from trainer.buffer import ReplayBuffer
from trainer.queries import uncertainty
from trainer.queries.candidates import uniform_pairs
from trainer.queries.schemes import select
from trainer.reward_model import RewardConfig, RewardEnsemble

PROBS = np.array([[0.5, 0.9, 0.2], [0.5, 0.1, 0.2], [0.5, 0.5, 0.8]])  # [members, pairs]


def test_disagreement_is_member_std():
    expected = [0.0, math.sqrt(((0.9 - 0.5) ** 2 + (0.1 - 0.5) ** 2 + 0) / 3), math.sqrt((2 * 0.2**2 + 0.4**2) / 3)]
    assert np.allclose(uncertainty.disagreement(PROBS), expected)


def test_entropy_is_mean_member_entropy():
    h = lambda p: -(p * math.log(p) + (1 - p) * math.log(1 - p))  # noqa: E731
    expected = [math.log(2), (h(0.9) + h(0.1) + h(0.5)) / 3, (2 * h(0.2) + h(0.8)) / 3]
    assert np.allclose(uncertainty.entropy(PROBS), expected)


def test_top_k_is_stable():
    assert uncertainty.top_k(np.array([0.1, 0.5, 0.5, 0.9]), 3).tolist() == [3, 1, 2]
    assert uncertainty.top_k(np.array([1.0]), 5).tolist() == [0]


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(10, 60), min_size=1, max_size=8), st.integers(1, 10), st.integers(0, 2**31))
def test_uniform_pairs_stay_inside_their_episodes(lengths, segment_length, seed):
    lengths = np.array(lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]) + 1000
    pairs = uniform_pairs(starts, lengths, 25, segment_length, np.random.default_rng(seed))
    for seg_start, episode in ((pairs.first, pairs.first_episode), (pairs.second, pairs.second_episode)):
        assert np.all(seg_start >= starts[episode])
        assert np.all(seg_start + segment_length <= starts[episode] + lengths[episode])


def test_segment_longer_than_episode_is_an_error():
    with pytest.raises(ValueError, match="shorter than the segment"):
        uniform_pairs(np.array([0]), np.array([5]), 1, 10, np.random.default_rng(0))


@pytest.fixture
def filled():
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(400, 3, 1, 1)
    for t in range(400):
        buffer.add(rng.normal(size=3), rng.uniform(-1, 1, 1), 0.0, 0.0, rng.normal(size=3), False, np.zeros(1))
        if (t + 1) % 50 == 0:
            buffer.end_episode()
    torch.manual_seed(0)  # the same networks whichever tests ran before
    ensemble = RewardEnsemble(4, RewardConfig(hidden_dim=16), torch.device("cpu"))
    return buffer, ensemble


@pytest.mark.parametrize("scheme", ["uniform", "disagreement", "entropy"])
def test_select_returns_the_batch_with_records(filled, scheme):
    buffer, ensemble = filled
    chosen = select(scheme, buffer, ensemble, 7, 10, np.random.default_rng(1))
    assert len(chosen.first) == len(chosen.second) == len(chosen.records) == 7
    assert all(r["scheme"] == scheme for r in chosen.records)


@pytest.mark.parametrize("scheme", ["disagreement", "entropy"])
def test_select_takes_the_top_of_the_pool(filled, scheme):
    buffer, ensemble = filled
    chosen = select(scheme, buffer, ensemble, 5, 10, np.random.default_rng(2), pool_multiplier=10)
    scores = [r["score"] for r in chosen.records]
    assert scores == sorted(scores, reverse=True)
    # the same draws give the same pool: the chosen ones beat every other pool member
    pool = uniform_pairs(*buffer.stored_episodes(last=100), 50, 10, np.random.default_rng(2), distinct=True)
    p = ensemble.preference_probabilities(buffer.segment_inputs(pool.first, 10), buffer.segment_inputs(pool.second, 10))
    all_scores = uncertainty.disagreement(p) if scheme == "disagreement" else uncertainty.entropy(p)
    assert min(scores) >= np.sort(all_scores)[-5] - 1e-6  # the test recomputes in float32


def test_unknown_scheme(filled):
    buffer, ensemble = filled
    with pytest.raises(ValueError, match="unknown query scheme"):
        select("random-forest", buffer, ensemble, 3, 10, np.random.default_rng(0))


def test_distinct_pairs_leave_out_a_segment_against_itself_and_repeated_pairs():
    # three episodes exactly a segment long: each holds one segment, so three pairs can be asked
    starts, lengths = np.array([0, 10, 20]), np.array([10, 10, 10])
    every = uniform_pairs(starts, lengths, 40, 10, np.random.default_rng(0))
    unordered = [tuple(sorted(p)) for p in zip(every.first.tolist(), every.second.tolist())]
    assert (every.first == every.second).any() and len(set(unordered)) < len(unordered)  # what it removes
    pairs = uniform_pairs(starts, lengths, 40, 10, np.random.default_rng(0), distinct=True)
    kept = [tuple(sorted(p)) for p in zip(pairs.first.tolist(), pairs.second.tolist())]
    assert sorted(kept) == [(0, 10), (0, 20), (10, 20)] and len(pairs.first_episode) == 3
    # it draws nothing more: the kept pairs are the first of each pair among the plain draws, in order
    first_of_each = [p for i, p in enumerate(unordered) if p[0] != p[1] and p not in unordered[:i]]
    assert kept == first_of_each
    assert np.all(starts[pairs.first_episode] == pairs.first)


@pytest.mark.parametrize("scheme", ["uniform", "qpa", "disagreement", "entropy", "duo"])
def test_no_scheme_asks_a_segment_against_itself_or_one_pair_twice_on_falls(scheme):
    # Hopper-like falls: episodes 10-12 steps long with segments of 10, one to three starts each
    rng = np.random.default_rng(5)
    buffer = ReplayBuffer(400, 3, 1, 1)
    for length in rng.integers(10, 13, size=12):
        for _ in range(length):
            buffer.add(rng.normal(size=3), rng.uniform(-1, 1, 1), 0.0, 0.0, rng.normal(size=3), False, np.zeros(1))
        buffer.end_episode()
    torch.manual_seed(0)
    ensemble = RewardEnsemble(4, RewardConfig(hidden_dim=16), torch.device("cpu"))  # obs 3 + action 1
    log_prob = lambda obs, actions, pre_tanh=False: -(actions**2).sum(axis=1) - obs[:, 0]  # noqa: E731
    for seed in range(5):
        chosen = select(scheme, buffer, ensemble, 20, 10, np.random.default_rng(seed), log_prob=log_prob)
        pairs = [tuple(sorted(p)) for p in zip(chosen.first.tolist(), chosen.second.tolist())]
        assert pairs and all(a != b for a, b in pairs) and len(set(pairs)) == len(pairs)
        assert len(chosen.records) == len(pairs)


def test_duo_falls_back_to_uniform_generation_where_its_likely_episodes_hold_one_segment():
    # the one episode with a positive on-policy priority is exactly a segment long: every pair
    # xi_O draws from it is that segment against itself, so DUO draws from all episodes instead
    rng = np.random.default_rng(6)
    buffer = ReplayBuffer(400, 3, 1, 1)
    for episode, length in enumerate([10, 30, 30, 30, 30]):
        for _ in range(length):
            obs = np.r_[5.0 if episode == 0 else 0.0, rng.normal(size=2)]
            buffer.add(obs, rng.uniform(-1, 1, 1), 0.0, 0.0, obs, False, np.zeros(1))
        buffer.end_episode()
    torch.manual_seed(0)
    ensemble = RewardEnsemble(4, RewardConfig(hidden_dim=16), torch.device("cpu"))
    chosen = select(
        "duo", buffer, ensemble, 5, 10, np.random.default_rng(0), log_prob=lambda o, a, pre_tanh=False: o[:, 0]
    )
    assert len(chosen.first) > 0 and np.all(chosen.first != chosen.second)
    assert all("the on-policy episodes hold a single segment: uniform generation" in r["notes"] for r in chosen.records)
    assert all(r["onpolicy_first"] == r["onpolicy_second"] == 0.0 for r in chosen.records)  # no priority used
