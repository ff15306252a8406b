"""DUO's three steps on hand-built inputs whose answers are known."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from trainer.buffer import ReplayBuffer
from trainer.config import preset
from trainer.loop import Trainer
from trainer.queries import diversity, uncertainty
from trainer.queries.candidates import onpolicy_priorities, uniform_pairs
from trainer.queries.schemes import select, step_rewards, trajectory_log_likelihoods
from trainer.reward_model import RewardConfig, RewardEnsemble
from trainer.sac import SAC, SACConfig


def test_priorities_are_rectified_z_scores():
    o = np.array([1.0, 2.0, 3.0, 4.0])
    std = math.sqrt(1.25)  # population std of 1..4 around 2.5
    expected = [0.0, 0.0, 0.5 / std, 1.5 / std]
    assert np.allclose(onpolicy_priorities(o), expected)


def test_no_positive_priority_falls_back():
    assert onpolicy_priorities(np.array([-3.0])) is None  # a single trajectory
    assert onpolicy_priorities(np.array([2.0, 2.0, 2.0])) is None  # all equally likely


def test_trajectories_are_sampled_in_proportion_to_priority():
    priorities = onpolicy_priorities(np.array([1.0, 2.0, 3.0, 4.0]))
    starts, lengths = np.array([0, 100, 200, 300]), np.array([100, 100, 100, 100])
    pairs = uniform_pairs(starts, lengths, 20_000, 10, np.random.default_rng(0), episode_weights=priorities)
    counts = np.bincount(np.concatenate([pairs.first_episode, pairs.second_episode]), minlength=4) / 40_000
    assert counts[0] == 0 and counts[1] == 0
    assert abs(counts[2] - 0.25) < 0.01 and abs(counts[3] - 0.75) < 0.01  # 0.447 : 1.342


def test_consensus_filter_keeps_exactly_the_mixed_pairs():
    p = np.array(
        [
            [0.9, 0.2, 0.6, 0.4, 0.55],
            [0.8, 0.1, 0.4, 0.45, 0.6],
            [0.7, 0.3, 0.5, 0.3, 0.9],
        ]
    )  # pair 0: all > 1/2, pair 1: all < 1/2; pair 2 has a member at exactly 1/2
    assert uncertainty.consensual(p).tolist() == [True, True, False, True, True]
    assert np.allclose(uncertainty.interval_length(p), [0.2, 0.2, 0.2, 0.15, 0.35])
    assert uncertainty.most_uncertain(p, 5).tolist() == [2]


def test_most_uncertain_orders_by_interval():
    p = np.array([[0.1, 0.4, 0.45, 0.9], [0.9, 0.6, 0.55, 0.8]])
    assert uncertainty.most_uncertain(p, 2).tolist() == [0, 1]  # intervals 0.8, 0.2, 0.1; pair 3 consensual


def three_blobs(rng: np.random.Generator, per_blob: int = 30) -> tuple[np.ndarray, np.ndarray]:
    centres = np.array([[0.0] * 8, [10.0] * 8, [-10.0, 10.0] * 4])
    points = np.concatenate([c + rng.normal(scale=0.3, size=(per_blob, 8)) for c in centres])
    return points, centres


def test_elbow_finds_three_clusters():
    points, _ = three_blobs(np.random.default_rng(0))
    clusters = diversity.representatives(points, max_k=10, seed=0)
    assert clusters.k == 3 and sorted(clusters.sizes.tolist()) == [30, 30, 30]
    assert len(clusters.inertias) == 10 and np.all(np.diff(clusters.inertias) <= 1e-6)


def test_chosen_query_is_the_one_nearest_each_centre():
    rng = np.random.default_rng(1)
    points, centres = three_blobs(rng)
    planted = np.array([5, 37, 71])  # make these exactly the blob centres' nearest points
    points[planted] = centres + 1e-3
    clusters = diversity.representatives(points, max_k=6, seed=0)
    assert sorted(clusters.chosen.tolist()) == planted.tolist()


def test_an_empty_cluster_has_no_representative():
    features = np.array([[0.0, 0.0], [0.1, 0.0], [5.0, 5.0]])
    labels = np.array([0, 0, 2])  # cluster 1 came out empty (duplicate rows can do that)
    centres = np.array([[0.04, 0.0], [9.0, 9.0], [5.0, 5.0]])
    chosen, sizes = diversity.nearest_to_centres(features, labels, centres)
    assert chosen.tolist() == [0, 2] and sizes.tolist() == [2, 1]


def test_duplicate_queries_do_not_break_the_clustering():
    rows = np.repeat(np.array([[0.0] * 4, [1.0] * 4, [3.0] * 4]), 10, axis=0)
    clusters = diversity.representatives(rows, max_k=20, seed=0)
    assert len(clusters.chosen) == len(set(map(tuple, rows[clusters.chosen]))) == len(clusters.sizes)
    assert clusters.sizes.sum() <= len(rows)


def test_elbow_rule_edge_cases():
    assert diversity.elbow(np.array([5.0])) == 1
    assert diversity.elbow(np.array([0.0, 0.0, 0.0])) == 1  # identical queries
    assert diversity.elbow(np.array([4.0, 1.0])) == 2 and diversity.elbow(np.array([4.0, 4.0])) == 1
    assert diversity.elbow(np.array([100.0, 10.0, 8.0, 7.0, 6.5])) == 2


def test_fewer_candidates_than_the_batch():
    points = np.random.default_rng(2).normal(size=(2, 5))
    clusters = diversity.representatives(points, max_k=10, seed=0)
    assert clusters.k <= 2 and len(clusters.chosen) == clusters.k


@pytest.fixture
def world():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(1000, 4, 2, 1)
    for t in range(1000):
        buffer.add(rng.normal(size=4), np.tanh(rng.normal(size=2)), 0.0, 0.0, rng.normal(size=4), False, np.zeros(1))
        if (t + 1) % 100 == 0:
            buffer.end_episode()
    agent = SAC(4, 2, SACConfig(hidden_dim=32), torch.device("cpu"))
    ensemble = RewardEnsemble(6, RewardConfig(hidden_dim=32, segment_length=20), torch.device("cpu"))
    return buffer, agent, ensemble


def test_trajectory_log_likelihood_is_the_sum_of_step_log_densities(world):
    buffer, agent, _ = world
    starts, lengths = buffer.stored_episodes()
    o = trajectory_log_likelihoods(buffer, starts, lengths, agent.policy_log_prob)
    by_hand = agent.policy_log_prob(buffer.obs[100:200], buffer.actions[100:200]).sum()
    assert len(o) == 10 and o[1] == pytest.approx(by_hand, rel=1e-9)


@pytest.mark.parametrize("scheme", ["duo", "duo-sign", "duo-pretanh", "duo-ev90", "duo-no-o", "duo-no-u", "duo-no-d"])
def test_duo_asks_at_most_the_batch_with_a_full_record(world, scheme):
    buffer, agent, ensemble = world
    chosen = select(scheme, buffer, ensemble, 8, 20, np.random.default_rng(3), log_prob=agent.policy_log_prob)
    assert 1 <= len(chosen.first) <= 8 and len(chosen.records) == len(chosen.first)
    record = chosen.records[0]
    assert record["scheme"] == scheme and len(record["member_probabilities"]) == 3
    assert {"onpolicy_first", "onpolicy_second", "interval_length", "cluster", "cluster_size", "k"} <= set(record)
    if scheme == "duo-no-d":
        assert len(chosen.first) == 8 and record["k"] is None
    else:
        assert (
            record["k"] == len(chosen.first)
            and sum(r["cluster_size"] for r in chosen.records) == record["kept_by_uncertainty"]
        )
        assert sorted(r["cluster"] for r in chosen.records) == list(range(record["k"]))  # k-means labels, one each
    if scheme == "duo-no-o":
        assert all(r["onpolicy_first"] == 0.0 for r in chosen.records)


def test_duo_falls_back_when_every_pair_is_consensual(world, monkeypatch, caplog):
    buffer, agent, ensemble = world
    monkeypatch.setattr(uncertainty, "consensual", lambda p: np.ones(p.shape[1], dtype=bool))
    chosen = select("duo", buffer, ensemble, 4, 20, np.random.default_rng(4), log_prob=agent.policy_log_prob)
    assert len(chosen.first) >= 1
    assert "every candidate was consensual" in chosen.records[0]["notes"][0]
    assert [r.getMessage() for r in caplog.records if r.name == "rlhf.trainer.queries"] == [
        "DUO: every candidate was consensual: longest intervals among all (40 candidates)"
    ]


def test_loop_runs_duo(tmp_path):
    config = replace(preset("tiny", "walker_walk"), scheme="duo")
    trainer = Trainer(config, tmp_path)
    counters = trainer.run(progress=False)
    assert counters.sessions >= 2 and 0 < counters.queries <= 30 and counters.labels == counters.queries


def test_bf16_log_density_keeps_the_order_of_trajectories():
    torch.manual_seed(1)
    rng = np.random.default_rng(1)
    agent = SAC(24, 6, SACConfig(hidden_dim=256), torch.device("cpu"))
    obs = rng.normal(size=(40 * 200, 24)).astype(np.float32)
    # trajectories whose actions are more or less likely under the policy
    mean_actions = agent.act(obs[0], deterministic=True)
    actions = np.tanh(
        np.arctanh(np.clip(mean_actions, -0.99, 0.99))
        + np.repeat(np.linspace(0.1, 2.0, 40), 200)[:, None] * rng.normal(size=(40 * 200, 6))
    )
    actions = actions.astype(np.float32)
    exact = agent.policy_log_prob(obs, actions).reshape(40, 200).mean(1)
    fast = agent.policy_log_prob(obs, actions, bf16=True).reshape(40, 200).mean(1)
    assert np.corrcoef(exact, fast)[0, 1] > 0.999
    assert np.abs(onpolicy_priorities(exact) - onpolicy_priorities(fast)).max() < 0.1


def test_selection_reads_the_buffers_member_rewards_when_current(world):
    buffer, _, ensemble = world
    starts = np.array([0, 130, 480])
    fresh = ensemble.segment_step_rewards(buffer.segment_inputs(starts, 20))
    stale = ReplayBuffer(1000, 4, 2, 1, reward_members=3)
    assert np.allclose(step_rewards(buffer, ensemble, starts, 20), fresh)  # no cache: the ensemble runs
    cached = ReplayBuffer(1000, 4, 2, 1, reward_members=3)
    for name in ("obs", "actions"):
        getattr(cached, name)[:] = getattr(buffer, name)
    cached.total = buffer.total
    cached.relabel(ensemble.predict_members)
    assert np.allclose(step_rewards(cached, ensemble, starts, 20), fresh, atol=1e-5)
    cached.member_rewards[:] = 7.0  # proof that it is read, not recomputed
    assert np.all(step_rewards(cached, ensemble, starts, 20) == 7.0)
    assert stale.segment_member_rewards(starts, 20) is None


def test_oriented_features_put_a_pair_and_its_swap_in_one_cluster(world, monkeypatch):
    """duo-sign: the k-means features of a pair and of the same pair swapped are one point."""
    buffer, agent, ensemble = world
    seen = {}

    def spy(features, max_k, seed, rule="chord"):
        seen["features"] = features
        return original(features, max_k, seed, rule)

    original = diversity.representatives
    monkeypatch.setattr(diversity, "representatives", spy)
    select("duo-sign", buffer, ensemble, 8, 20, np.random.default_rng(3), log_prob=agent.policy_log_prob)
    oriented = seen["features"]
    assert np.all(oriented.sum(axis=1) >= 0)  # every row oriented to a positive sum
    select("duo", buffer, ensemble, 8, 20, np.random.default_rng(3), log_prob=agent.policy_log_prob)
    plain = seen["features"]
    assert np.any(plain.sum(axis=1) < 0)  # the default keeps the order the pairs were drawn in
    assert np.allclose(np.abs(oriented), np.abs(plain))  # the same pairs, some flipped


def test_pre_tanh_log_density_is_exact_where_tanh_saturates():
    torch.manual_seed(2)
    agent = SAC(3, 2, SACConfig(hidden_dim=16), torch.device("cpu"))
    obs = np.zeros((2, 3), np.float32)
    pre_tanh = np.array([[0.3, -0.5], [12.0, -11.0]], np.float32)  # tanh(12) is 1.0 in float32
    actions = np.tanh(pre_tanh)
    assert np.all(np.abs(actions[1]) == 1.0)
    from_pre_tanh = agent.policy_log_prob(obs, pre_tanh, pre_tanh=True)
    from_actions = agent.policy_log_prob(obs, actions)
    assert from_pre_tanh[0] == pytest.approx(from_actions[0], abs=1e-3)  # the same where tanh is invertible
    mean, log_std = (t.double() for t in agent.actor.distribution_params(torch.as_tensor(obs[1:])))
    u = torch.as_tensor(pre_tanh[1:], dtype=torch.float64)
    exact = (
        (
            -0.5 * ((u - mean) / log_std.exp()) ** 2
            - log_std
            - 0.5 * math.log(2 * math.pi)
            - torch.log1p(-(torch.tanh(u) ** 2) + 1e-300)
        )
        .sum()
        .item()
    )
    assert exact < -30 and from_pre_tanh[1] == pytest.approx(exact, rel=1e-3)
    assert abs(from_actions[1] - exact) > 5  # atanh of the clamped action lands far from it


def test_the_loop_keeps_the_pre_tanh_sample_of_every_policy_action(tmp_path):
    config = replace(preset("tiny", "walker_walk"), scheme="duo-pretanh", steps=1200)
    trainer = Trainer(config, tmp_path)
    trainer.run(progress=False)
    buffer, random_steps = trainer.buffer, config.random_steps
    policy = slice(random_steps, buffer.total)
    assert np.allclose(np.tanh(buffer.pre_tanh[policy]), buffer.actions[policy], atol=1e-6)
    assert np.allclose(buffer.pre_tanh[:random_steps], np.arctanh(buffer.actions[:random_steps]), atol=1e-4)
    assert trainer.counters.queries > 0


def test_k_range_of_the_kept_candidates_can_exceed_the_batch_and_asks_the_largest_clusters(world, monkeypatch):
    buffer, agent, ensemble = world
    scans = []
    original = diversity.representatives

    def spy(features, max_k, seed, rule="chord"):
        clusters = original(features, max_k, seed, rule)
        scans.append((len(features), max_k, clusters))
        return clusters

    monkeypatch.setattr(diversity, "representatives", spy)
    monkeypatch.setattr(diversity, "elbow", lambda inertias: len(inertias))  # force the largest K
    chosen = select("duo-kq", buffer, ensemble, 4, 20, np.random.default_rng(5), log_prob=agent.policy_log_prob)
    kept, max_k, clusters = scans[-1]
    assert max_k == kept == 8 and clusters.k == 8 > 4  # scanned up to |Q_U| = 2 x batch
    assert len(chosen.first) == 4  # but asks at most the batch: the 4 largest clusters
    assert sorted(r["cluster_size"] for r in chosen.records) == sorted(clusters.sizes)[-4:]
    assert "K=8 above the batch: the 4 largest of its clusters asked" in chosen.records[0]["notes"]
    select("duo", buffer, ensemble, 4, 20, np.random.default_rng(5), log_prob=agent.policy_log_prob)
    assert scans[-1][1] == 4  # the default scans 1..batch


def test_explained_variance_rule():
    assert diversity.explained_variance_k(np.array([100.0, 50.0, 9.0, 5.0])) == 3
    assert diversity.explained_variance_k(np.array([100.0, 60.0, 30.0])) == 3  # never reached: the largest K
    assert diversity.explained_variance_k(np.array([0.0, 0.0])) == 1
    points, _ = three_blobs(np.random.default_rng(0))
    assert diversity.representatives(points, 10, seed=0, rule="ev90").k == 3
    with pytest.raises(ValueError, match="unknown elbow rule"):
        diversity.representatives(points, 10, seed=0, rule="knee")


def test_ev90_says_when_no_k_explains_its_share_and_records_the_inertia_ratio(world, monkeypatch):
    buffer, agent, ensemble = world
    chosen = select("duo-ev90", buffer, ensemble, 8, 20, np.random.default_rng(3), log_prob=agent.policy_log_prob)
    record = chosen.records[0]
    reached = record["inertia_ratio"] <= 1 - diversity.EV_SHARE
    assert reached == (not any(n.startswith("ev90:") for n in record["notes"]))
    # features with no cluster structure: no K up to the batch leaves 10% of the spread
    original = diversity.representatives

    def noise(features, max_k, seed, rule="chord"):
        return original(np.random.default_rng(seed).normal(size=features.shape), max_k, seed, rule)

    monkeypatch.setattr(diversity, "representatives", noise)
    fallback = select("duo-ev90", buffer, ensemble, 8, 20, np.random.default_rng(3), log_prob=agent.policy_log_prob)
    record = fallback.records[0]
    assert record["inertia_ratio"] > 0.1 and "ev90: no K up to 8 explains 90%: the largest taken" in record["notes"]
    plain = select("duo", buffer, ensemble, 8, 20, np.random.default_rng(3), log_prob=agent.policy_log_prob)
    assert not any(n.startswith("ev90:") for n in plain.records[0]["notes"])  # the default's rule is the chord


def test_duo_pretanh_scores_trajectories_from_the_stored_pre_tanh_samples(world):
    """The variant reads the buffer's pre-tanh column, the default does not: saturate one
    episode's stored samples (its actions stay as they are) and only duo-pretanh's on-policy
    priorities move."""
    buffer, agent, ensemble = world
    starts, lengths = buffer.stored_episodes()
    before = trajectory_log_likelihoods(buffer, starts, lengths, agent.policy_log_prob, pre_tanh=True)
    saturated = buffer.pre_tanh.copy()
    buffer.pre_tanh[starts[3] : starts[3] + lengths[3]] = 9.0  # far out along tanh
    try:
        after = trajectory_log_likelihoods(buffer, starts, lengths, agent.policy_log_prob, pre_tanh=True)
        plain = trajectory_log_likelihoods(buffer, starts, lengths, agent.policy_log_prob)
        assert after[3] != pytest.approx(before[3]) and np.allclose(np.delete(after, 3), np.delete(before, 3))
        assert np.allclose(plain, before, rtol=1e-3)  # duo's atanh(actions) is what the pre-tanh column held
        seen = {}

        def spy(obs, actions, pre_tanh=False):
            seen["pre_tanh"] = pre_tanh
            return agent.policy_log_prob(obs, actions, pre_tanh=pre_tanh)

        select("duo-pretanh", buffer, ensemble, 4, 20, np.random.default_rng(3), log_prob=spy)
        assert seen["pre_tanh"] is True
        select("duo", buffer, ensemble, 4, 20, np.random.default_rng(3), log_prob=spy)
        assert seen["pre_tanh"] is False
    finally:
        buffer.pre_tanh[:] = saturated
