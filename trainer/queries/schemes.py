"""Each query scheme as a composition of candidate generation and selection, by name.

uniform       pairs drawn uniformly from the last `recent_episodes` episodes
qpa           the same, from QPA's window of the last 10 episodes (its other parts, hybrid
              replay and crop augmentation, live in the loop and the reward model)
disagreement  a pool of `pool_multiplier` x batch uniform pairs, the top by ensemble std
entropy       the same pool, the top by the members' mean binary entropy (PEBBLE's default)
duo           xi_D(xi_U(xi_O(B))), the DUO paper's eq. 3:
              xi_O  a pool of `pool_multiplier` x batch pairs from every stored trajectory,
                    trajectories drawn with probability proportional to O'(tau) (eq. 4-5),
                    random segment starts, random pairing;
              xi_U  drop the consensual pairs, keep the `uncertain_multiplier` x batch with the
                    longest member interval max_i P_i - min_i P_i;
              xi_D  k-means on the per-step reward differences, K by the elbow, one query
                    per cluster (so at most `batch` queries, often fewer).
duo-sign      DUO with each pair's reward differences oriented to a positive sum before k-means
              (a pair and its swap are one question; unoriented, their features are negatives)
duo-pretanh   DUO with log pi of the stored pre-tanh samples (exact at the tanh bounds, where
              atanh of a clamped action is near-arbitrary)
duo-kq        DUO with k-means scanning K = 1..|Q_U| (the other reading of the paper), asking at
              most `batch` of the representatives (those of the largest clusters)
duo-ev90      DUO with K the smallest that explains 90% of the spread (another elbow rule)
duo-no-o      DUO with uniform generation over the same trajectories (ablation)
duo-no-u      DUO without the uncertainty filter: xi_D on the whole pool (ablation)
duo-no-d      DUO without the diversity filter: the `batch` longest intervals (ablation)

Choices the paper leaves open (its appendix is not public), fixed here:
- O(tau) is the sum of log pi(a_t|s_t) over the trajectory; trajectories are compared by its
  per-step mean O(tau)/T, so that episodes cut short are not favoured for being short. On tasks
  of fixed episode length (all of dm_control's and Meta-World's) this is the paper's z-score.
- The pool is 10 x batch (as BPref's), xi_U keeps 2 x batch, k-means scans K = 1..batch.
- No candidate sets a segment against itself or repeats an earlier pair (either order): such
  draws are left out of the pool (`uniform_pairs(distinct=True)`), so that episodes a few steps
  longer than a segment (Hopper's falls) do not fill xi_U's keep with copies of one pair.
- Fallbacks, each named in the selection record: no trajectory with a positive priority
  (a single trajectory, or all equally likely), or positive ones that hold only a single
  segment between them -> uniform generation; every pair consensual
  -> the longest intervals among all pairs; fewer candidates than wanted -> all of them.

Every chosen pair carries a selection record (plain JSON-able values) saying why it was asked.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..buffer import ReplayBuffer
from ..reward_model import RewardEnsemble
from . import diversity, uncertainty
from .candidates import Pairs, onpolicy_priorities, uniform_pairs

DUO_VARIANTS = ("duo-sign", "duo-pretanh", "duo-kq", "duo-ev90")
DUO_ABLATIONS = ("duo-no-o", "duo-no-u", "duo-no-d")
# the paper's other baselines by name: each its mechanism (trainer/surf.py, rune.py, mrn.py) with
# the selection its own code's run commands use, ensemble disagreement (TrainConfig.selection_scheme)
METHOD_SCHEMES = ("surf", "rune", "mrn")
SCHEMES: tuple[str, ...] = (
    "uniform",
    "disagreement",
    "entropy",
    "qpa",
    "duo",
    *DUO_VARIANTS,
    *DUO_ABLATIONS,
    *METHOD_SCHEMES,
)
log = logging.getLogger("rlhf.trainer.queries")
# (obs [N, d], actions [N, a], pre_tanh=False) -> log pi(a|s) [N]; with pre_tanh=True the second
# argument holds the pre-tanh samples u of a = tanh(u)
LogProb = Callable[..., np.ndarray]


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
    uncertain_multiplier: int = 2,
    log_prob: LogProb | None = None,
) -> Selection:
    """Choose one feedback session's pairs of segments by the named query scheme.

    `uniform` and `qpa` draw random pairs from the last `recent_episodes` episodes (QPA's
    window is set by its caller); `disagreement` and `entropy` keep the `num_queries` most
    uncertain of a uniform pool; `duo` and its variants and ablations run DUO's
    xi_D(xi_U(xi_O(B))) (`select_duo`); `surf`, `rune` and `mrn` select by disagreement, as
    their code's run commands do. docs/training.md, "Query schemes", says what each does.

    Args:
        scheme: One of `SCHEMES`.
        buffer: The replay buffer the segments are cut from (with each stored trajectory's
            simulator states, actions and the members' rewards of the last relabel).
        ensemble: The reward ensemble whose members' predictions score the candidates.
        num_queries: How many pairs to ask (the batch). DUO may return fewer: its elbow picks
            K <= `num_queries` clusters.
        segment_length: Steps per segment (50 on the presets).
        rng: The session's random generator; the same state gives the same pairs.
        recent_episodes: How many of the latest finished episodes the candidates of `uniform`,
            `qpa`, `disagreement` and `entropy` come from (BPref's 100); DUO draws from every
            episode still wholly in the buffer.
        pool_multiplier: The candidate pool's size as a multiple of `num_queries`
            (disagreement, entropy and DUO's xi_O).
        uncertain_multiplier: How many of DUO's candidates xi_U keeps, as a multiple of
            `num_queries`.
        log_prob: log pi(a|s) of the current policy, for DUO's on-policy step (required by
            `duo` and every variant but `duo-no-o`).

    Returns:
        The chosen pairs as absolute start steps of the first and second segments, and one
        selection record per pair (the scheme, its scores, the members' predictions; DUO's
        O', interval length, cluster and K, and any fallback it took), which every asked query
        carries to the service.

    Raises:
        ValueError: `scheme` is not one of `SCHEMES`.
    """
    if scheme in METHOD_SCHEMES:
        scheme = "disagreement"
    if scheme.startswith("duo"):
        if scheme not in SCHEMES:
            raise ValueError(f"unknown query scheme {scheme!r}; choose from {', '.join(SCHEMES)}")
        return select_duo(
            buffer,
            ensemble,
            num_queries,
            segment_length,
            rng,
            onpolicy=scheme != "duo-no-o",
            uncertain=scheme != "duo-no-u",
            diverse=scheme != "duo-no-d",
            pool_multiplier=pool_multiplier,
            uncertain_multiplier=uncertain_multiplier,
            log_prob=log_prob,
            orient=scheme == "duo-sign",
            pre_tanh=scheme == "duo-pretanh",
            k_range="kept" if scheme == "duo-kq" else "batch",
            elbow_rule="ev90" if scheme == "duo-ev90" else "chord",
            name=scheme,
        )
    starts, lengths = buffer.stored_episodes(last=recent_episodes, min_length=segment_length)
    if scheme in ("uniform", "qpa"):
        pairs = uniform_pairs(starts, lengths, num_queries, segment_length, rng, distinct=True)
        return Selection(
            pairs.first,
            pairs.second,
            [{"scheme": scheme, "window_episodes": int(len(starts))} for _ in pairs.first],
        )
    if scheme not in ("disagreement", "entropy"):
        raise ValueError(f"unknown query scheme {scheme!r}; choose from {', '.join(SCHEMES)}")
    pool = uniform_pairs(starts, lengths, num_queries * pool_multiplier, segment_length, rng, distinct=True)
    if len(pool.first) == 0:  # the window holds a single segment's worth of steps
        return Selection(pool.first, pool.second, [])
    probabilities = member_probabilities(buffer, ensemble, pool, segment_length)
    score = uncertainty.disagreement(probabilities) if scheme == "disagreement" else uncertainty.entropy(probabilities)
    chosen = uncertainty.top_k(score, num_queries)
    records = [
        {"scheme": scheme, "score": float(score[i]), "member_probabilities": probabilities[:, i].round(4).tolist()}
        for i in chosen
    ]
    return Selection(pool.first[chosen], pool.second[chosen], records)


def step_rewards(buffer: ReplayBuffer, ensemble: RewardEnsemble, starts: np.ndarray, segment_length: int) -> np.ndarray:
    """Every member's per-step rewards [E, N, H] of segments: the buffer's copy from the last
    relabel while it is current (the same model), else the ensemble run on the segments."""
    cached = buffer.segment_member_rewards(starts, segment_length)
    if cached is not None:
        return cached
    return ensemble.segment_step_rewards(buffer.segment_inputs(starts, segment_length))


def preference_probabilities(step_first: np.ndarray, step_second: np.ndarray) -> np.ndarray:
    """P_i[second > first] [E, N] from per-step member rewards [E, N, H]."""
    return 1.0 / (1.0 + np.exp(-(step_second.sum(-1, dtype=np.float64) - step_first.sum(-1, dtype=np.float64))))


def member_probabilities(
    buffer: ReplayBuffer, ensemble: RewardEnsemble, pairs: Pairs, segment_length: int
) -> np.ndarray:
    return preference_probabilities(
        step_rewards(buffer, ensemble, pairs.first, segment_length),
        step_rewards(buffer, ensemble, pairs.second, segment_length),
    )


def trajectory_log_likelihoods(
    buffer: ReplayBuffer, starts: np.ndarray, lengths: np.ndarray, log_prob: LogProb, pre_tanh: bool = False
) -> np.ndarray:
    """O(tau) = sum_t log pi(a_t | s_t) of each stored trajectory under the current policy (eq. 4);
    `pre_tanh`: from the stored pre-tanh samples instead of atanh of the stored actions."""
    rows = np.concatenate([buffer.rows(np.arange(s, s + n)) for s, n in zip(starts, lengths)])
    if pre_tanh:
        per_step = log_prob(buffer.obs[rows], buffer.pre_tanh[rows], pre_tanh=True)
    else:
        per_step = log_prob(buffer.obs[rows], buffer.actions[rows])
    return np.add.reduceat(per_step, np.concatenate([[0], np.cumsum(lengths)[:-1]]))


def select_duo(
    buffer: ReplayBuffer,
    ensemble: RewardEnsemble,
    num_queries: int,
    segment_length: int,
    rng: np.random.Generator,
    *,
    onpolicy: bool = True,
    uncertain: bool = True,
    diverse: bool = True,
    pool_multiplier: int = 10,
    uncertain_multiplier: int = 2,
    log_prob: LogProb | None = None,
    orient: bool = False,
    pre_tanh: bool = False,
    k_range: str = "batch",
    elbow_rule: str = "chord",
    name: str | None = None,
) -> Selection:
    """DUO's selection, each step switchable for the ablations and each open numeric for the
    variants (see the module docstring)."""
    starts, lengths = buffer.stored_episodes(min_length=segment_length)
    notes: list[str] = []
    # xi_O: on-policy generation
    priorities = None
    if onpolicy:
        if log_prob is None:
            raise ValueError("DUO's on-policy step needs the policy's log-density")
        o = trajectory_log_likelihoods(buffer, starts, lengths, log_prob, pre_tanh=pre_tanh)
        priorities = onpolicy_priorities(o / lengths)
        if priorities is None:
            notes.append("no trajectory with positive on-policy priority: uniform generation")
            log.warning("DUO: %s (%d trajectories)", notes[-1], len(starts))
    pool = uniform_pairs(
        starts, lengths, num_queries * pool_multiplier, segment_length, rng, episode_weights=priorities, distinct=True
    )
    if len(pool.first) == 0 and priorities is not None:  # the likely episodes hold one segment between them
        notes.append("the on-policy episodes hold a single segment: uniform generation")
        log.warning("DUO: %s (%d trajectories)", notes[-1], len(starts))
        priorities = None
        pool = uniform_pairs(starts, lengths, num_queries * pool_multiplier, segment_length, rng, distinct=True)
    if len(pool.first) == 0:  # every stored episode together holds a single segment
        return Selection(pool.first, pool.second, [])
    step_first = step_rewards(buffer, ensemble, pool.first, segment_length)  # [E, N, H]
    step_second = step_rewards(buffer, ensemble, pool.second, segment_length)
    probabilities = preference_probabilities(step_first, step_second)
    intervals = uncertainty.interval_length(probabilities)
    # xi_U: drop consensual pairs, keep the longest intervals
    candidates = np.arange(len(pool.first))
    if uncertain:
        wanted = num_queries * uncertain_multiplier if diverse else num_queries
        candidates = uncertainty.most_uncertain(probabilities, wanted)
        if len(candidates) == 0:
            notes.append("every candidate was consensual: longest intervals among all")
            log.warning("DUO: %s (%d candidates)", notes[-1], len(pool.first))
            candidates = uncertainty.top_k(intervals, wanted)
        elif len(candidates) < wanted:
            notes.append(f"only {len(candidates)} non-consensual candidates of {wanted} wanted")
    # xi_D: one representative per cluster of reward-difference sequences
    if diverse:
        differences = (step_second - step_first).mean(axis=0)[candidates]  # [n, H], ensemble mean
        if orient:  # the predicted-better segment second: a pair and its swap get one feature
            differences = differences * np.where(differences.sum(axis=1, keepdims=True) < 0, -1.0, 1.0)
        max_k = len(candidates) if k_range == "kept" else num_queries
        clusters = diversity.representatives(differences, max_k, seed=int(rng.integers(2**31)), rule=elbow_rule)
        keep = np.argsort(-clusters.sizes, kind="stable")[:num_queries]  # all of them unless K > batch
        keep.sort()
        representatives, sizes = clusters.chosen[keep], clusters.sizes[keep]
        chosen = candidates[representatives]
        # the k-means label of each representative's cluster (empty clusters have none)
        cluster_of = {
            int(c): (int(clusters.labels[j]), int(size)) for c, j, size in zip(chosen, representatives, sizes)
        }
        k = clusters.k
        # the share of the one-cluster spread that K clusters leave (ev90 wants <= 1 - EV_SHARE)
        inertia_ratio = float(clusters.inertias[k - 1] / clusters.inertias[0]) if clusters.inertias[0] > 0 else 0.0
        if k > num_queries:
            notes.append(f"K={k} above the batch: the {num_queries} largest of its clusters asked")
        if elbow_rule == "ev90" and inertia_ratio > 1.0 - diversity.EV_SHARE:
            notes.append(
                f"ev90: no K up to {len(clusters.inertias)} explains {diversity.EV_SHARE:.0%}: the largest taken"
            )
    else:
        chosen = candidates[:num_queries]
        cluster_of, k, inertia_ratio = {}, None, None
    o_prime = priorities if priorities is not None else np.zeros(len(starts))
    name = name or {
        (False, True, True): "duo-no-o",
        (True, False, True): "duo-no-u",
        (True, True, False): "duo-no-d",
    }.get((onpolicy, uncertain, diverse), "duo")
    records = []
    for index in chosen:
        cluster, size = cluster_of.get(int(index), (None, None))
        records.append(
            {
                "scheme": name,
                "onpolicy_first": float(o_prime[pool.first_episode[index]]),
                "onpolicy_second": float(o_prime[pool.second_episode[index]]),
                "member_probabilities": probabilities[:, index].round(4).tolist(),
                "interval_length": float(intervals[index]),
                "cluster": cluster,
                "cluster_size": size,
                "k": k,
                "inertia_ratio": inertia_ratio,
                "pool_size": int(len(pool.first)),
                "kept_by_uncertainty": int(len(candidates)),
                "notes": notes,
            }
        )
    return Selection(pool.first[chosen], pool.second[chosen], records)
