"""QPA's pieces (huxiao09/QPA): the 10-episode query window, hybrid replay, temporal crops, and
the scheme's settings, each on inputs whose answers are known."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from trainer.buffer import ReplayBuffer
from trainer.config import preset
from trainer.loop import Trainer
from trainer.queries.schemes import select
from trainer.reward_model import RewardConfig, RewardEnsemble, crop_masks


def episodes_buffer(num_episodes: int = 30, length: int = 40) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(num_episodes * length + 25, 3, 1, 1)
    for t in range(num_episodes * length + 25):  # 25 steps of an open episode at the end
        buffer.add(
            rng.normal(size=3), rng.uniform(-1, 1, 1), float(t), float(t), rng.normal(size=3), False, np.zeros(1)
        )
        if (t + 1) % length == 0 and t < num_episodes * length:
            buffer.end_episode()
    return buffer


def test_queries_come_from_the_last_ten_episodes_only():
    buffer = episodes_buffer()
    ensemble = RewardEnsemble(4, RewardConfig(hidden_dim=8, ensemble_size=1), torch.device("cpu"))
    chosen = select("qpa", buffer, ensemble, 500, 10, np.random.default_rng(1), recent_episodes=10)
    starts = np.concatenate([chosen.first, chosen.second])
    window = (30 - 10) * 40  # the 21st episode's first step
    assert starts.min() >= window and (starts + 10).max() <= 30 * 40  # finished episodes only, not the open one
    episodes = np.unique((starts - window) // 40)
    assert episodes.tolist() == list(range(10))  # every one of the ten is drawn from
    assert all(r["scheme"] == "qpa" and r["window_episodes"] == 10 for r in chosen.records)


def test_hybrid_batch_is_half_recent_and_half_uniform():
    buffer = episodes_buffer()
    batch = buffer.sample_hybrid(
        256, np.random.default_rng(2), torch.device("cpu"), recent_episodes=10, recent_fraction=0.5
    )
    t = batch.rewards[:, 0].numpy()  # the reward of step t is t here
    uniform, recent = t[:128], t[128:]
    since = (30 - 10) * 40
    assert recent.min() >= since and recent.max() <= buffer.total - 1  # the open episode's steps count too
    assert recent.max() > 30 * 40  # ... and are drawn
    assert uniform.min() < since  # the other half reaches the whole buffer
    assert len(np.unique(recent)) > 100


def test_crop_masks_share_one_length_per_pair_with_starts_of_their_own():
    masks = crop_masks(400, 50, 20, (5, 15), np.random.default_rng(3))
    assert masks.shape == (2, 20, 400, 50) and masks.dtype == bool
    lengths = masks.sum(-1)
    assert np.array_equal(lengths[0], lengths[1])  # both segments of a pair: one length
    assert lengths.min() == 35 and lengths.max() == 45  # 50 - 15 .. 50 - 5, inclusive
    starts = masks.argmax(-1)
    # contiguous: the covered steps are exactly start .. start + length - 1
    steps = np.arange(50)
    rebuilt = (steps >= starts[..., None]) & (steps < (starts + lengths)[..., None])
    assert np.array_equal(rebuilt, masks)
    assert np.mean(starts[0] != starts[1]) > 0.8  # independent starts
    assert set(np.unique(lengths)) == set(range(35, 46))


def test_crops_mask_per_step_rewards_and_repeat_each_label():
    ensemble = RewardEnsemble(
        2, RewardConfig(hidden_dim=8, ensemble_size=1, crop_repeats=20, segment_length=50), torch.device("cpu")
    )
    steps = torch.ones(1, 7, 50)  # a reward of 1 per step: a cropped return is the crop's length
    first, second = ensemble._cropped_returns(steps, 2 * steps, np.random.default_rng(4))
    assert first.shape == second.shape == (1, 140)
    assert torch.equal(second, 2 * first) and first.min() >= 35 and first.max() <= 45
    # pair i's rewards are i per step: each of the 140 cropped returns is its own pair's, in
    # the order the labels are repeated in
    per_pair = torch.arange(1.0, 8.0)[None, :, None].expand(1, 7, 50)
    first, _ = ensemble._cropped_returns(per_pair, per_pair, np.random.default_rng(4))
    lengths = first / per_pair[0, :, 0].repeat(20)  # repeat-major: pairs 0..6, twenty times
    assert torch.allclose(lengths, lengths.round()) and lengths.min() >= 35 and lengths.max() <= 45


def test_an_ensemble_of_one_learns_through_crops():
    rng = np.random.default_rng(5)
    weights = rng.normal(size=4)
    first, second = rng.normal(size=(2, 200, 50, 4)).astype(np.float32)
    targets = ((second @ weights).sum(1) > (first @ weights).sum(1)).astype(np.float64)
    torch.manual_seed(0)
    ensemble = RewardEnsemble(
        4,
        RewardConfig(hidden_dim=32, ensemble_size=1, crop_repeats=20, max_epochs=30, accuracy_stop=0.98),
        torch.device("cpu"),
    )
    result = ensemble.fit(first, second, targets, rng)
    assert result.accuracy > 0.85  # on the cropped pairs
    test_first, test_second = rng.normal(size=(2, 200, 50, 4)).astype(np.float32)
    truth = (test_second @ weights).sum(1) > (test_first @ weights).sum(1)
    assert np.mean((ensemble.preference_probabilities(test_first, test_second)[0] > 0.5) == truth) > 0.8


def test_the_scheme_brings_qpas_settings():
    dmc = preset("cpu", "walker_walk", "qpa")
    assert (dmc.scheme, dmc.reward.ensemble_size, dmc.reward.crop_repeats, dmc.reward.accuracy_stop) == (
        "qpa",
        1,
        20,
        0.98,
    )
    assert (dmc.recent_episodes, dmc.hybrid_replay_fraction, dmc.hybrid_replay_episodes) == (10, 0.5, 10)
    drawer = preset("cpu", "drawer-open", "qpa").reward
    assert drawer.crop_repeats == 0 and drawer.accuracy_stop == 0.97  # QPA crops on DMC only; its Meta-World stop
    entropy = preset("cpu", "walker_walk", "entropy")
    assert entropy.reward.ensemble_size == 3 and entropy.hybrid_replay_fraction == 0.0


def test_hybrid_replay_runs_while_the_budget_lasts_and_stops_after(tmp_path, monkeypatch):
    config = replace(preset("tiny", "walker_walk", "qpa"), steps=2000, budget=20, session_every_steps=300)
    trainer = Trainer(config, tmp_path)
    calls = []
    original = trainer.buffer.sample_hybrid

    plain_sample, plain = trainer.buffer.sample, []

    def counted(*args, **kwargs):
        calls.append((trainer.counters.step, trainer.counters.queries))
        return original(*args, **kwargs)

    def counted_plain(*args, **kwargs):
        plain.append((trainer.counters.step, trainer.counters.queries))
        return plain_sample(*args, **kwargs)

    monkeypatch.setattr(trainer.buffer, "sample_hybrid", counted)
    monkeypatch.setattr(trainer.buffer, "sample", counted_plain)
    counters = trainer.run(progress=False)
    assert counters.queries == 20 and trainer.ensemble.config.ensemble_size == 1
    first_session_step = config.random_steps + config.pretrain_steps  # 10 queries at 1000, 10 more at 1300
    spent_step = min(step for step, queries in plain if queries == 20)
    assert (first_session_step, spent_step) == (1000, 1300)
    # one hybrid update at every step from the first session until the budget is spent, none else
    assert sorted(step for step, _ in calls) == list(range(first_session_step, spent_step))
    assert all(q < 20 for _, q in calls)
    # plain replay before (pre-training), for the reward reset's updates after the first session,
    # and after the budget is spent
    assert {step for step, _ in plain if step < spent_step} == set(range(config.random_steps, first_session_step + 1))
    assert len(plain) + len(calls) == trainer.agent.num_updates
