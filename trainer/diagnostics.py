"""How right the learned reward is where the policy goes (issue 16's mechanism measurement).

DUO's claim is that its labels teach the reward more about the state-action region the current
policy visits. The ensemble's accuracy on its own training labels cannot show that (it sits near
1.0). This measures it directly, at every evaluation, on transitions the current policy made:

- `onpolicy_accuracy`: the share of fresh pairs of segments, cut at random from those episodes,
  that the ensemble-mean reward orders as their true returns do (pairs with equal true returns
  left out). These pairs are never asked, so they cost no budget.
- `onpolicy_rank_corr`: Spearman's rank correlation between predicted and true per-step reward
  over the same transitions.

Both use a random generator of their own, so measuring changes nothing in the run.

The `onpolicy_*` pool is this evaluation's episodes and the last as many training episodes: the
latter are in the buffer, where DUO and QPA draw their labelled segments from, so part of it
scores the reward on transitions it was fitted to. The `heldout_*` figures (issue 37) are the same
measures on a pool that no label or candidate can touch: the evaluation episodes and stochastic
rollouts of the current policy (`TrainConfig.heldout_episodes`), none of which enter the buffer.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from scipy.stats import spearmanr

Predict = Callable[[np.ndarray], np.ndarray]  # [N, obs+act] -> predicted reward [N]


def reward_quality(
    predict: Predict,
    episodes: Sequence[tuple[np.ndarray, np.ndarray]],
    segment_length: int,
    num_pairs: int,
    rng: np.random.Generator,
    prefix: str = "onpolicy",
) -> dict[str, float]:
    """`episodes`: (inputs [T, obs+act], true rewards [T]) of each episode. NaN where nothing
    can be measured (no episode long enough, or every pair tied). The figures are named
    `{prefix}_accuracy` and `{prefix}_rank_corr`."""
    usable = [(x, r) for x, r in episodes if len(r) >= segment_length]
    if not usable:
        return {f"{prefix}_accuracy": math.nan, f"{prefix}_rank_corr": math.nan}
    inputs = np.concatenate([x for x, _ in usable])
    true = np.concatenate([r for _, r in usable]).astype(np.float64)
    predicted = np.asarray(predict(inputs), dtype=np.float64)
    offsets = np.concatenate([[0], np.cumsum([len(r) for _, r in usable])[:-1]])
    room = np.array([len(r) - segment_length + 1 for _, r in usable])
    episode = rng.integers(0, len(usable), size=(2, num_pairs))
    starts = offsets[episode] + (rng.random((2, num_pairs)) * room[episode]).astype(np.int64)
    rows = starts[..., None] + np.arange(segment_length)  # [2, N, H]
    predicted_returns, true_returns = predicted[rows].sum(-1), true[rows].sum(-1)
    strict = true_returns[0] != true_returns[1]
    agree = (predicted_returns[1] > predicted_returns[0]) == (true_returns[1] > true_returns[0])
    accuracy = float(agree[strict].mean()) if strict.any() else math.nan
    if np.ptp(true) == 0 or np.ptp(predicted) == 0:
        rank_corr = math.nan
    else:
        rank_corr = float(spearmanr(predicted, true).statistic)
    return {f"{prefix}_accuracy": accuracy, f"{prefix}_rank_corr": rank_corr}
