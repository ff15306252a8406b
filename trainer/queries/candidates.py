"""Candidate pairs of segments, cut from whole episodes of the buffer.

A pair is two absolute start steps (`first`, `second`); each segment spans `segment_length`
steps inside one stored episode.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Pairs(NamedTuple):
    first: np.ndarray  # [N] absolute start step of the first segment
    second: np.ndarray  # [N] absolute start step of the second segment
    first_episode: np.ndarray  # [N] index into the episode arrays the pairs were drawn from
    second_episode: np.ndarray


def segment_starts(
    episode_starts: np.ndarray,
    episode_lengths: np.ndarray,
    episodes: np.ndarray,
    segment_length: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """A uniformly random start inside each chosen episode so the segment fits in it."""
    room = episode_lengths[episodes] - segment_length + 1
    if np.any(room < 1):
        raise ValueError(f"an episode is shorter than the segment length {segment_length}")
    return episode_starts[episodes] + (rng.random(len(episodes)) * room).astype(np.int64)


def uniform_pairs(
    episode_starts: np.ndarray,
    episode_lengths: np.ndarray,
    num_pairs: int,
    segment_length: int,
    rng: np.random.Generator,
    episode_weights: np.ndarray | None = None,
    distinct: bool = False,
) -> Pairs:
    """Each segment from an episode drawn independently (uniformly, or by `episode_weights`).

    `distinct` (every query scheme's candidates): a pair that sets a segment against itself, or
    the same two segments as a pair drawn before it (in either order), is left out, so that no one
    is asked to compare a clip with itself or asked the same question twice. Fewer than
    `num_pairs` then come back. Where episodes are long (dm_control's 1000 steps) such a pair
    is rare; where they end a few steps after a segment's length (Hopper's falls) a segment has
    few starts and they are common. Leaving them out draws nothing more from `rng`, so the
    other pairs are those drawn without it."""
    if len(episode_starts) == 0:
        raise ValueError("no finished episode to draw segments from")
    p = None if episode_weights is None else episode_weights / episode_weights.sum()
    episodes = rng.choice(len(episode_starts), size=2 * num_pairs, replace=True, p=p)
    starts = segment_starts(episode_starts, episode_lengths, episodes, segment_length, rng)
    pairs = Pairs(starts[:num_pairs], starts[num_pairs:], episodes[:num_pairs], episodes[num_pairs:])
    if distinct:
        keep = ~repeated(pairs.first, pairs.second)
        pairs = Pairs(*(a[keep] for a in pairs))
    return pairs


def repeated(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Which pairs are a segment against itself, or the same two segments (either order) as an
    earlier pair; the first of each set of equal pairs is not."""
    unordered = np.stack([np.minimum(first, second), np.maximum(first, second)], axis=1)
    seen = np.zeros(len(first), dtype=bool)
    seen[np.unique(unordered, axis=0, return_index=True)[1]] = True
    return (first == second) | ~seen


# DUO's xi_O (paper section 4.1): trajectories more likely under the current policy first.


def onpolicy_priorities(log_likelihoods: np.ndarray) -> np.ndarray | None:
    """O'(tau) = max(0, z-score of O(tau)) over the buffer's trajectories (eq. 5).

    None when no trajectory has a positive priority (one trajectory, or all equally likely):
    the caller then falls back to uniform sampling."""
    o = np.asarray(log_likelihoods, dtype=np.float64)
    if len(o) < 2 or o.std() <= 0:
        return None
    priorities = np.maximum(0.0, (o - o.mean()) / o.std())
    return priorities if priorities.sum() > 0 else None
