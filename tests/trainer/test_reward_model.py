"""The Bradley-Terry loss and the reward ensemble's training."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from trainer.reward_model import RewardConfig, RewardEnsemble, bradley_terry_loss


def test_loss_values_by_hand():
    returns_first, returns_second = torch.tensor([0.0, 2.0]), torch.tensor([0.0, 0.0])
    # equal returns: P = 1/2, loss log 2 for any target
    assert bradley_terry_loss(returns_first[:1], returns_second[:1], torch.tensor([1.0])).item() == pytest.approx(
        math.log(2)
    )
    # first better by 2, labelled first (target 0): -log(1 - sigmoid(-2)) = log(1 + e^-2)
    loss = bradley_terry_loss(returns_first[1:], returns_second[1:], torch.tensor([0.0]))
    assert loss.item() == pytest.approx(math.log(1 + math.exp(-2)))


def test_equal_label_is_a_soft_target():
    """With target 0.5 the loss is smallest where the two returns are equal."""
    margins = torch.linspace(-3, 3, 61)
    losses = torch.stack([bradley_terry_loss(torch.zeros(1), m.view(1), torch.tensor([0.5])) for m in margins])
    assert margins[losses.argmin()].item() == pytest.approx(0.0, abs=1e-6)
    grad_margin = torch.tensor([0.0], requires_grad=True)
    bradley_terry_loss(torch.zeros(1), grad_margin, torch.tensor([0.5])).backward()
    assert grad_margin.grad.item() == pytest.approx(0.0, abs=1e-7)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-5, 5), min_size=8, max_size=8),
    st.lists(st.floats(-5, 5), min_size=8, max_size=8),
    st.floats(-100, 100),
    st.sampled_from([0.0, 0.5, 1.0]),
)
def test_loss_ignores_a_constant_added_to_every_reward(first, second, constant, target):
    first_r, second_r = torch.tensor(first, dtype=torch.float64), torch.tensor(second, dtype=torch.float64)
    t = torch.tensor([target], dtype=torch.float64)
    base = bradley_terry_loss(first_r.sum().view(1), second_r.sum().view(1), t)
    shifted = bradley_terry_loss((first_r + constant).sum().view(1), (second_r + constant).sum().view(1), t)
    assert shifted.item() == pytest.approx(base.item(), rel=1e-9, abs=1e-9)


def _synthetic_pairs(num_pairs: int, horizon: int, dim: int, rng: np.random.Generator, weights=None):
    """Pairs whose preference follows a linear true reward (the same `weights` for train and test)."""
    weights = np.linspace(-1.0, 1.0, dim) if weights is None else weights
    first, second = rng.normal(size=(num_pairs, horizon, dim)), rng.normal(size=(num_pairs, horizon, dim))
    margin = (second @ weights).sum(1) - (first @ weights).sum(1)
    return first.astype(np.float32), second.astype(np.float32), (margin > 0).astype(np.float64)


def test_fit_learns_a_linear_preference():
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    first, second, targets = _synthetic_pairs(300, 10, 6, rng)
    ensemble = RewardEnsemble(6, RewardConfig(hidden_dim=64, max_epochs=60, segment_length=10), torch.device("cpu"))
    result = ensemble.fit(first, second, targets, rng)
    assert result.num_pairs == 300 and result.accuracy > 0.9
    test_first, test_second, test_targets = _synthetic_pairs(300, 10, 6, np.random.default_rng(1))
    p = ensemble.preference_probabilities(test_first, test_second)
    assert p.shape == (3, 300)
    assert np.mean((p.mean(0) > 0.5) == test_targets) > 0.8  # generalises to new pairs


def test_fit_skips_nan_and_stops_early():
    rng = np.random.default_rng(0)
    first, second, targets = _synthetic_pairs(40, 5, 4, rng)
    targets[:10] = np.nan
    ensemble = RewardEnsemble(4, RewardConfig(hidden_dim=32, max_epochs=200, accuracy_stop=0.97), torch.device("cpu"))
    result = ensemble.fit(first, second, targets, rng)
    assert result.num_pairs == 30
    assert result.epochs < 200 and result.accuracy > 0.97


def test_members_differ_and_predict_is_their_mean():
    ensemble = RewardEnsemble(5, RewardConfig(), torch.device("cpu"))
    inputs = np.random.default_rng(0).normal(size=(7, 5)).astype(np.float32)
    members = ensemble.member_rewards(torch.as_tensor(inputs)).detach().numpy()
    assert members.shape == (3, 7) and not np.allclose(members[0], members[1])
    assert np.allclose(ensemble.predict(inputs), members.mean(0), atol=1e-6)
    assert np.all(np.abs(members) <= 1.0)  # tanh output


def test_soft_targets_count_toward_accuracy_by_their_majority_side():
    """A pair several annotators answered 2:1 (target 1/3 or 2/3) is a hit when the preferred side
    has the larger return, as its hard label would be; 0.5 (equal) is not counted."""
    rng = np.random.default_rng(3)
    first, second, hard = _synthetic_pairs(60, 5, 4, rng)
    soft = np.where(hard > 0.5, 2 / 3, 1 / 3)

    def first_epoch_accuracy(targets):  # one batch, one epoch: hits come from the initial networks
        torch.manual_seed(0)
        config = RewardConfig(hidden_dim=32, max_epochs=1, batch_size=128, segment_length=5)
        return (
            RewardEnsemble(4, config, torch.device("cpu"))
            .fit(first, second, targets, np.random.default_rng(0))
            .accuracy
        )

    accuracy = first_epoch_accuracy(hard)
    assert 0.0 < accuracy < 1.0  # untrained: some right, some wrong
    assert first_epoch_accuracy(soft) == pytest.approx(accuracy)
    flipped = first_epoch_accuracy(1.0 - soft)
    assert flipped == pytest.approx(1.0 - accuracy)
