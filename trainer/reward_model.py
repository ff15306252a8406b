"""The reward ensemble and its Bradley-Terry training (eq. 1-2 of the DUO paper; PEBBLE).

Each member is an MLP on [s, a] with a tanh output. A segment's predicted return is the sum of
its per-step rewards; P[second > first] = sigmoid(R_second - R_first). Members are trained
side by side (one batched network), each on its own shuffle of the labelled pairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .networks import EnsembleMLP


@dataclass(frozen=True)
class RewardConfig:
    ensemble_size: int = 3
    hidden_dim: int = 256
    hidden_depth: int = 3
    lr: float = 3e-4
    batch_size: int = 128
    max_epochs: int = 200
    accuracy_stop: float = 0.97
    segment_length: int = 50
    # QPA's temporal-crop augmentation: every labelled pair used `crop_repeats` times per
    # minibatch, both segments cropped to one random length of H - crop_shorter_by[1] ..
    # H - crop_shorter_by[0] steps with starts of their own (0: off, as PEBBLE)
    crop_repeats: int = 0
    crop_shorter_by: tuple[int, int] = (5, 15)


def crop_masks(
    num_pairs: int, length: int, repeats: int, shorter_by: tuple[int, int], rng: np.random.Generator
) -> np.ndarray:
    """Masks [2, repeats, num_pairs, length] of QPA's temporal crops: per repeat and pair one crop
    length L drawn from length - shorter_by[1] .. length - shorter_by[0] (inclusive), shared by both
    segments, and a start of its own for each segment, so that mask[j] covers L consecutive steps."""
    low, high = max(1, length - shorter_by[1]), max(1, length - shorter_by[0])
    crop = rng.integers(low, high + 1, size=(repeats, num_pairs))
    starts = (rng.random((2, repeats, num_pairs)) * (length - crop + 1)).astype(np.int64)
    steps = np.arange(length)
    return (steps >= starts[..., None]) & (steps < (starts + crop)[..., None])


def bradley_terry_loss(
    returns_first: torch.Tensor, returns_second: torch.Tensor, targets: torch.Tensor
) -> torch.Tensor:
    """Cross-entropy of the Bradley-Terry model; `targets` is P[second better] (0.5 for equal)."""
    return F.binary_cross_entropy_with_logits(returns_second - returns_first, targets.expand_as(returns_first))


@dataclass(frozen=True)
class FitResult:
    epochs: int
    accuracy: float  # mean over members, on the labelled pairs with a strict preference
    loss: float
    num_pairs: int


class RewardEnsemble:
    def __init__(self, input_dim: int, config: RewardConfig, device: torch.device) -> None:
        self.config = config
        self.device = device
        self.input_dim = input_dim
        self.net = EnsembleMLP(
            config.ensemble_size,
            input_dim,
            1,
            config.hidden_dim,
            config.hidden_depth,
            activation=nn.LeakyReLU,
            output_activation=nn.Tanh(),
        ).to(device)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=config.lr)

    def member_rewards(self, inputs: torch.Tensor) -> torch.Tensor:
        """Every member on the same inputs: [..., D] -> [E, ...]."""
        flat = inputs.reshape(-1, self.input_dim)
        return self.net(flat).reshape(self.config.ensemble_size, *inputs.shape[:-1])

    def own_rewards(self, inputs: torch.Tensor) -> torch.Tensor:
        """Each member on its own inputs: [E, ..., D] -> [E, ...]."""
        flat = inputs.reshape(self.config.ensemble_size, -1, self.input_dim)
        return self.net(flat).reshape(inputs.shape[:-1])

    @torch.no_grad()
    def predict(self, inputs: np.ndarray, chunk: int = 65_536) -> np.ndarray:
        """Ensemble-mean reward of each row of `inputs` ([N, D] of concatenated [s, a])."""
        out = np.empty(len(inputs), dtype=np.float32)
        for start in range(0, len(inputs), chunk):
            x = torch.as_tensor(inputs[start : start + chunk], dtype=torch.float32, device=self.device)
            out[start : start + chunk] = self.member_rewards(x).mean(0).cpu().numpy()
        return out

    @torch.no_grad()
    def predict_members(self, inputs: np.ndarray, chunk: int = 65_536) -> np.ndarray:
        """Every member's reward of each row of `inputs`: [N, D] -> [N, E]."""
        out = np.empty((len(inputs), self.config.ensemble_size), dtype=np.float32)
        for start in range(0, len(inputs), chunk):
            x = torch.as_tensor(inputs[start : start + chunk], dtype=torch.float32, device=self.device)
            out[start : start + chunk] = self.member_rewards(x).T.cpu().numpy()
        return out

    @torch.no_grad()
    def segment_step_rewards(self, segments: np.ndarray) -> np.ndarray:
        """Per-member per-step rewards [E, N, H] of segments [N, H, D]."""
        x = torch.as_tensor(segments, dtype=torch.float32, device=self.device)
        return self.member_rewards(x).float().cpu().numpy()

    @torch.no_grad()
    def preference_probabilities(self, first: np.ndarray, second: np.ndarray) -> np.ndarray:
        """P_i[second > first] for each member i and pair: [E, N]."""
        returns_first = self.segment_step_rewards(first).sum(-1)
        returns_second = self.segment_step_rewards(second).sum(-1)
        return 1.0 / (1.0 + np.exp(-(returns_second - returns_first)))

    def fit(self, first: np.ndarray, second: np.ndarray, targets: np.ndarray, rng: np.random.Generator) -> FitResult:
        """Train on labelled pairs (first/second: [N, H, D]; targets: P[second better], NaN = skip)."""
        keep = ~np.isnan(targets)
        first, second, targets = first[keep], second[keep], targets[keep]
        num_pairs = len(targets)
        if num_pairs == 0:
            return FitResult(0, math.nan, math.nan, 0)
        ensemble, batch_size = self.config.ensemble_size, self.config.batch_size
        first_t = torch.as_tensor(first, dtype=torch.float32, device=self.device)
        second_t = torch.as_tensor(second, dtype=torch.float32, device=self.device)
        targets_t = torch.as_tensor(targets, dtype=torch.float32, device=self.device)
        strict = targets_t != 0.5  # accuracy counts the pairs with a side preferred (soft ones by majority)
        accuracy, loss_value, epoch = math.nan, math.nan, 0
        for epoch in range(1, self.config.max_epochs + 1):  # noqa: B007 (the epochs run, read after the loop)
            order = torch.as_tensor(np.stack([rng.permutation(num_pairs) for _ in range(ensemble)]), device=self.device)
            correct = torch.zeros(ensemble, device=self.device)
            counted = torch.zeros(ensemble, device=self.device)
            losses = []
            for start in range(0, num_pairs, batch_size):
                index = order[:, start : start + batch_size]  # [E, b]: each member its own pairs
                step_first = self.own_rewards(first_t[index])  # [E, b, H]
                step_second = self.own_rewards(second_t[index])
                batch_targets = targets_t[index]
                if self.config.crop_repeats:  # [E, b, H] -> [E, repeats * b] cropped returns
                    returns_first, returns_second = self._cropped_returns(step_first, step_second, rng)
                    batch_targets = batch_targets.repeat(1, self.config.crop_repeats)
                    mask = strict[index].repeat(1, self.config.crop_repeats)
                else:
                    returns_first, returns_second = step_first.sum(-1), step_second.sum(-1)  # [E, b]
                    mask = strict[index]
                loss = F.binary_cross_entropy_with_logits(
                    returns_second - returns_first, batch_targets, reduction="none"
                )
                loss = loss.mean(1).sum()  # each member's mean, summed: members learn independently
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                losses.append(loss.item() / ensemble)
                with torch.no_grad():
                    hit = ((returns_second > returns_first) == (batch_targets > 0.5)) & mask
                    correct += hit.sum(1)
                    counted += mask.sum(1)
            loss_value = float(np.mean(losses))
            accuracy = float((correct / counted.clamp(min=1)).mean()) if counted.sum() > 0 else 1.0
            if accuracy > self.config.accuracy_stop:
                break
        return FitResult(epoch, accuracy, loss_value, num_pairs)

    def _cropped_returns(
        self, step_first: torch.Tensor, step_second: torch.Tensor, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """QPA's crops as masks on per-step rewards: [E, b, H] each -> [E, repeats * b] each."""
        ensemble, b, length = step_first.shape
        masks = crop_masks(ensemble * b, length, self.config.crop_repeats, self.config.crop_shorter_by, rng)
        masks = torch.as_tensor(masks, dtype=step_first.dtype, device=self.device)
        masks = masks.reshape(2, self.config.crop_repeats, ensemble, b, length)
        returns = [(m * steps.unsqueeze(0)).sum(-1) for m, steps in zip(masks, (step_first, step_second))]
        return tuple(r.permute(1, 0, 2).reshape(ensemble, -1) for r in returns)  # repeat-major per member

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
