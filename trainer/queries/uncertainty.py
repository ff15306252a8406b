"""Scores of how unsure the reward ensemble is about a pair, from members' P_i[second > first].

`probabilities` is always [E, N]: member i's Bradley-Terry probability for pair n.
"""

from __future__ import annotations

import numpy as np


def disagreement(probabilities: np.ndarray) -> np.ndarray:
    """BPref's `disagreement`: the standard deviation of the members' probabilities."""
    return probabilities.std(axis=0)


def binary_entropy(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-12, 1 - 1e-12)
    return -(p * np.log(p) + (1 - p) * np.log(1 - p))


def entropy(probabilities: np.ndarray) -> np.ndarray:
    """BPref's `entropy`: the mean over members of each member's binary entropy."""
    return binary_entropy(probabilities).mean(axis=0)


def top_k(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k highest scores, highest first; ties broken by lower index."""
    order = np.lexsort((np.arange(len(scores)), -scores))
    return order[: min(k, len(scores))]
