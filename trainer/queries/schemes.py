"""Each query scheme as a composition of candidate generation and selection, by name.

uniform       pairs drawn uniformly from the last `recent_episodes` episodes
disagreement  a pool of `pool_multiplier` x batch uniform pairs, the top by ensemble std
entropy       the same pool, the top by the members' mean binary entropy (PEBBLE's default)

Every chosen pair carries a selection record (plain JSON-able values) saying why it was asked.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..buffer import ReplayBuffer
from ..reward_model import RewardEnsemble
from . import uncertainty
from .candidates import Pairs, uniform_pairs

Scheme = Literal["uniform", "disagreement", "entropy"]
SCHEMES: tuple[str, ...] = ("uniform", "disagreement", "entropy")


@dataclass(frozen=True)
class Selection:
    first: np.ndarray  # absolute start steps of the chosen pairs
    second: np.ndarray
    records: list[dict] = field(default_factory=list)


def select(
    scheme: str,
    buffer: ReplayBuffer,
    ensemble: RewardEnsemble,
    num_queries: int,
    segment_length: int,
    rng: np.random.Generator,
    *,
    recent_episodes: int = 100,
    pool_multiplier: int = 10,
) -> Selection:
    starts, lengths = buffer.stored_episodes(last=recent_episodes)
    if scheme == "uniform":
        pairs = uniform_pairs(starts, lengths, num_queries, segment_length, rng)
        return Selection(pairs.first, pairs.second, [{"scheme": "uniform"} for _ in range(num_queries)])
    if scheme not in ("disagreement", "entropy"):
        raise ValueError(f"unknown query scheme {scheme!r}; choose from {', '.join(SCHEMES)}")
    pool = uniform_pairs(starts, lengths, num_queries * pool_multiplier, segment_length, rng)
    probabilities = member_probabilities(buffer, ensemble, pool, segment_length)
    score = uncertainty.disagreement(probabilities) if scheme == "disagreement" else uncertainty.entropy(probabilities)
    chosen = uncertainty.top_k(score, num_queries)
    records = [
        {"scheme": scheme, "score": float(score[i]), "member_probabilities": probabilities[:, i].round(4).tolist()}
        for i in chosen
    ]
    return Selection(pool.first[chosen], pool.second[chosen], records)


def member_probabilities(buffer: ReplayBuffer, ensemble: RewardEnsemble, pairs: Pairs, segment_length: int) -> np.ndarray:
    return ensemble.preference_probabilities(
        buffer.segment_inputs(pairs.first, segment_length), buffer.segment_inputs(pairs.second, segment_length)
    )
