"""RUNE's exploration bonus (Liang et al. 2022, as rll-research/rune's code does it).

The critic's target becomes r_hat + beta_t r_int + gamma V', where r_int is the standard deviation
(ddof 0, not normalised) over the reward ensemble's members of the transition's predicted reward,
kept for every stored row and refreshed at every relabel (the replay buffer's member rewards), and
beta_t = beta_init (1 - beta_decay)^t decays in the global env step t (random and pre-training
steps included). The actor's loss is unchanged: the bonus reaches the policy only through Q.
"""

from __future__ import annotations


def bonus_weight(step: int, beta_init: float, beta_decay: float) -> float:
    """beta_t = beta_init (1 - beta_decay)^t: exponential in the global step (RUNE calls it linear)."""
    return beta_init * (1.0 - beta_decay) ** step
