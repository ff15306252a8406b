"""SURF's reward learning (Park et al. 2022, as alinlab/SURF's code does it): labels and confident
pseudo-labels, both on temporal crops.

A query's segments are stored `window` steps longer on each side than the part the teacher
judges (so 60 steps for a judged 50). Every gradient step, each ensemble member takes

- a batch of labelled pairs: Bradley-Terry cross-entropy on crops of the padded segments, one crop
  length L ~ U{H - crop_range .. H + crop_range} per pair, shared by its two segments, each with a
  start of its own (`crop_masks`);
- `mu` times as many unlabelled pairs: the member's own preference on the uncropped judged part
  (no gradient) is the pseudo-label where its probability is at least `threshold`
  (`pseudo_labels`); the loss is the cross-entropy on crops, times that mask, averaged over every
  unlabelled pair of the batch (masked ones count in the mean), times `lambda_u`.

The members' losses are summed and one Adam step taken. A fit runs
ceil(update_multiplier x labels / batch) steps with no early stop (SURF comments its out).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from .reward_model import FitResult, RewardEnsemble, crop_masks

# index array [E, n] of unlabelled pairs -> (first, second) inputs [E, n, P, D]
UnlabelledInputs = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def surf_crop_masks(
    num_pairs: int, padded_length: int, segment_length: int, crop_range: int, rng: np.random.Generator
) -> np.ndarray:
    """Masks [2, num_pairs, padded_length]: per pair one crop length in segment_length -+ crop_range
    (inclusive, at most the padded length), shared by both segments, and a start of each's own."""
    longest = min(padded_length, segment_length + crop_range)
    shortest = max(1, segment_length - crop_range)
    return crop_masks(num_pairs, padded_length, 1, (padded_length - longest, padded_length - shortest), rng)[:, 0]


def pseudo_labels(
    returns_first: torch.Tensor, returns_second: torch.Tensor, threshold: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each member's own hard label (1.0: second better) from its summed rewards, and the mask of
    the pairs it is at least `threshold` sure of (max of the two-way softmax)."""
    logits = returns_second - returns_first
    confidence = torch.sigmoid(logits.abs())
    return (logits > 0).to(returns_first.dtype), confidence >= threshold


def fit_surf(
    ensemble: RewardEnsemble,
    first: np.ndarray,
    second: np.ndarray,
    targets: np.ndarray,
    unlabelled: UnlabelledInputs,
    num_unlabelled: int,
    *,
    segment_length: int,
    window: int,
    threshold: float,
    mu: int,
    lambda_u: float,
    crop_range: int,
    update_multiplier: int,
    rng: np.random.Generator,
) -> FitResult:
    """SURF's semi-supervised training (module docstring). first/second: labelled padded segments
    [N, P, D]; targets P[second better] (0.5 equal, NaN skip: left out); `unlabelled(index)` gives
    the unlabelled pairs' padded inputs, of which there are `num_unlabelled`."""
    keep = ~np.isnan(targets)
    first, second, targets = first[keep], second[keep], targets[keep]
    num_pairs = len(targets)
    if num_pairs == 0:
        return FitResult(0, math.nan, math.nan, 0)
    members, batch_size, device = ensemble.config.ensemble_size, ensemble.config.batch_size, ensemble.device
    padded = first.shape[1]
    steps = math.ceil(update_multiplier * num_pairs / batch_size)
    first_t = torch.as_tensor(first, dtype=torch.float32, device=device)
    second_t = torch.as_tensor(second, dtype=torch.float32, device=device)
    targets_t = torch.as_tensor(targets, dtype=torch.float32, device=device)
    strict = targets_t != 0.5
    labelled_order = _Cycler(num_pairs, members, batch_size, rng)
    unlabelled_order = _Cycler(num_unlabelled, members, batch_size * mu, rng) if num_unlabelled and lambda_u else None
    correct, counted, losses = torch.zeros(members), torch.zeros(members), []
    for _ in range(steps):
        index = torch.as_tensor(labelled_order.next(), device=device)  # [E, b]
        step_first, step_second = ensemble.own_rewards(first_t[index]), ensemble.own_rewards(second_t[index])
        returns_first, returns_second = _cropped(step_first, step_second, segment_length, crop_range, rng)
        batch_targets = targets_t[index]
        # each member's mean over its batch, summed over members (they learn independently)
        loss = (
            F.binary_cross_entropy_with_logits(returns_second - returns_first, batch_targets, reduction="none")
            .mean(1)
            .sum()
        )
        if unlabelled_order is not None:
            u_first, u_second = (
                torch.as_tensor(x, dtype=torch.float32, device=device) for x in unlabelled(unlabelled_order.next())
            )
            u_step_first, u_step_second = ensemble.own_rewards(u_first), ensemble.own_rewards(u_second)
            with torch.no_grad():
                judged = slice(window, padded - window)
                labels, mask = pseudo_labels(
                    u_step_first[..., judged].sum(-1), u_step_second[..., judged].sum(-1), threshold
                )
            u_returns_first, u_returns_second = _cropped(u_step_first, u_step_second, segment_length, crop_range, rng)
            u_loss = F.binary_cross_entropy_with_logits(u_returns_second - u_returns_first, labels, reduction="none")
            loss = loss + lambda_u * (u_loss * mask).mean(1).sum()
        ensemble.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        ensemble.optimizer.step()
        losses.append(loss.item() / members)
        with torch.no_grad():
            mask = strict[index]
            correct += (((returns_second > returns_first) == (batch_targets > 0.5)) & mask).sum(1).cpu()
            counted += mask.sum(1).cpu()
    accuracy = float((correct / counted.clamp(min=1)).mean()) if counted.sum() > 0 else 1.0
    return FitResult(steps, accuracy, float(np.mean(losses)), num_pairs)


def _cropped(
    step_first: torch.Tensor, step_second: torch.Tensor, segment_length: int, crop_range: int, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cropped returns [E, b] of per-step rewards [E, b, P]: a crop of its own for every member's pair."""
    members, b, padded = step_first.shape
    masks = surf_crop_masks(members * b, padded, segment_length, crop_range, rng).reshape(2, members, b, padded)
    masks = torch.as_tensor(masks, dtype=step_first.dtype, device=step_first.device)
    return (masks[0] * step_first).sum(-1), (masks[1] * step_second).sum(-1)


class _Cycler:
    """SURF's batches: each member walks its own shuffle of the pairs `batch` at a time (the last
    batch of a pass shorter), drawing a new shuffle when a pass ends."""

    def __init__(self, size: int, members: int, batch: int, rng: np.random.Generator) -> None:
        self.size, self.members, self.batch, self.rng = size, members, batch, rng
        self._shuffle()

    def _shuffle(self) -> None:
        self.order = np.stack([self.rng.permutation(self.size) for _ in range(self.members)])
        self.start = 0

    def next(self) -> np.ndarray:
        stop = min(self.start + self.batch, self.size)
        index = self.order[:, self.start : stop]
        self.start = stop
        if stop == self.size:
            self._shuffle()
        return index
