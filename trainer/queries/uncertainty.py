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


# DUO's xi_U (paper section 4.2): epistemic uncertainty from the spread of the members.


def consensual(probabilities: np.ndarray) -> np.ndarray:
    """Pairs on which every member prefers the same side (all P_i > 1/2, or all P_i < 1/2)."""
    return np.all(probabilities > 0.5, axis=0) | np.all(probabilities < 0.5, axis=0)


def interval_length(probabilities: np.ndarray) -> np.ndarray:
    """max_i P_i - min_i P_i: the length of the members' predicted-preference interval."""
    return probabilities.max(axis=0) - probabilities.min(axis=0)


def most_uncertain(probabilities: np.ndarray, keep: int) -> np.ndarray:
    """Indices of the non-consensual pairs with the longest intervals, longest first (at most `keep`)."""
    mixed = np.flatnonzero(~consensual(probabilities))
    order = top_k(interval_length(probabilities)[mixed], keep)
    return mixed[order]
