"""The replay buffer: episodes, segments, relabelling after wrap-around, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trainer.buffer import ReplayBuffer


def fill(buffer: ReplayBuffer, steps: int, episode_length: int) -> None:
    for t in range(steps):
        obs = np.full(buffer.obs.shape[1], t, np.float32)
        action = np.full(buffer.actions.shape[1], -t, np.float32)
        buffer.add(obs, action, 0.0, float(t), obs + 1, False, np.full(buffer.sim_states.shape[1], t))
        if (t + 1) % episode_length == 0:
            buffer.end_episode()


@settings(max_examples=40, deadline=None)
@given(st.integers(5, 40), st.integers(1, 120), st.integers(1, 7))
def test_relabel_rewrites_every_stored_transition(capacity, steps, chunk):
    buffer = ReplayBuffer(capacity, 3, 2, 1)
    fill(buffer, steps, episode_length=4)
    calls = []

    def reward_fn(inputs):
        calls.append(len(inputs))
        return inputs[:, 0] * 2 + inputs[:, 3]  # 2 * obs[0] + action[0] = 2t - t = t

    assert buffer.relabel(reward_fn, chunk=chunk) == min(steps, capacity)
    stored = buffer.obs[: buffer.size, 0]
    assert np.array_equal(buffer.rewards[: buffer.size], stored)
    assert sum(calls) == buffer.size
    if steps > capacity:  # wrapped: the newest steps sit at the start of the arrays
        assert set(stored.astype(int)) == set(range(steps - capacity, steps))


def test_episodes_overwritten_by_wrap_are_dropped():
    buffer = ReplayBuffer(10, 1, 1, 1)
    fill(buffer, 25, episode_length=4)  # finished episodes start at 0, 4, ..., 20; steps 15..24 kept
    starts, lengths = buffer.stored_episodes()
    assert starts.tolist() == [16, 20] and lengths.tolist() == [4, 4]  # 12..15 lost its first steps
    with pytest.raises(IndexError):
        buffer.segment_inputs(np.array([12]), 3)
    assert buffer.segment_true_rewards(np.array([16]), 4).tolist() == [[16, 17, 18, 19]]


def test_segments_and_sim_states():
    buffer = ReplayBuffer(100, 2, 1, 3)
    fill(buffer, 20, episode_length=10)
    inputs = buffer.segment_inputs(np.array([3, 12]), 4)
    assert inputs.shape == (2, 4, 3)
    assert inputs[1, :, 0].tolist() == [12, 13, 14, 15] and inputs[1, :, 2].tolist() == [-12, -13, -14, -15]
    assert buffer.segment_sim_states(5, 3)[:, 0].tolist() == [5, 6, 7]
    assert buffer.stored_episodes(last=1)[0].tolist() == [10]


def test_save_and_load_round_trip(tmp_path):
    buffer = ReplayBuffer(12, 2, 2, 2)
    fill(buffer, 30, episode_length=5)
    buffer.save(tmp_path / "b.npz")
    loaded = ReplayBuffer.load(tmp_path / "b.npz")
    assert loaded.total == 30 and loaded.capacity == 12
    assert np.array_equal(loaded.obs, buffer.obs) and np.array_equal(loaded.sim_states, buffer.sim_states)
    assert loaded.stored_episodes()[0].tolist() == buffer.stored_episodes()[0].tolist()


def test_pre_tanh_samples_survive_a_checkpoint_and_older_checkpoints_get_atanh(tmp_path):
    buffer = ReplayBuffer(10, 2, 2, 1)
    rng = np.random.default_rng(0)
    for _ in range(6):
        u = rng.normal(scale=8.0, size=2).astype(np.float32)  # some far out along tanh
        buffer.add(np.zeros(2), np.tanh(u), 0.0, 0.0, np.zeros(2), False, np.zeros(1), pre_tanh=u)
    buffer.save(tmp_path / "b.npz")
    loaded = ReplayBuffer.load(tmp_path / "b.npz")
    assert np.array_equal(loaded.pre_tanh, buffer.pre_tanh) and np.abs(loaded.pre_tanh).max() > 8
    # a checkpoint written before the column existed: the samples come back as atanh of the actions
    data = dict(np.load(tmp_path / "b.npz"))
    del data["pre_tanh"]
    np.savez(tmp_path / "old.npz", **data)
    old = ReplayBuffer.load(tmp_path / "old.npz")
    assert np.allclose(old.pre_tanh[:6], np.arctanh(np.clip(buffer.actions[:6], -1 + 1e-6, 1 - 1e-6)))
    assert np.abs(old.pre_tanh).max() < 8  # the clamp: what duo-pretanh exists to avoid


def test_sample_returns_typed_tensors():
    import torch

    buffer = ReplayBuffer(50, 3, 2, 1)
    fill(buffer, 50, episode_length=10)
    batch = buffer.sample(16, np.random.default_rng(0), torch.device("cpu"))
    assert batch.obs.shape == (16, 3) and batch.rewards.shape == (16, 1) and batch.not_done.shape == (16, 1)
    assert torch.equal(batch.next_obs, batch.obs + 1)


def test_member_rewards_are_current_from_a_relabel_until_a_step_comes_without_them(tmp_path):
    buffer = ReplayBuffer(40, 2, 1, 1, reward_members=3)
    fill(buffer, 30, episode_length=10)
    assert buffer.segment_member_rewards(np.array([0]), 5) is None  # pre-training rewards only
    members = lambda x: np.stack([x[:, 0], 2 * x[:, 0], 3 * x[:, 0]], axis=1)  # noqa: E731
    assert buffer.relabel(members) == 30
    assert np.allclose(buffer.rewards[:30], 2 * buffer.obs[:30, 0])  # SAC's reward: the members' mean
    cached = buffer.segment_member_rewards(np.array([10, 20]), 5)
    assert cached.shape == (3, 2, 5) and cached[2, 1].tolist() == (3 * buffer.obs[20:25, 0]).tolist()
    buffer.add(np.ones(2), np.zeros(1), 1.0, 0.0, np.ones(2), False, np.zeros(1), member_rewards=np.array([1, 2, 3]))
    buffer.save(tmp_path / "b.npz")
    loaded = ReplayBuffer.load(tmp_path / "b.npz")
    assert loaded.members_current and np.array_equal(loaded.member_rewards, buffer.member_rewards)
    buffer.add(np.ones(2), np.zeros(1), 1.0, 0.0, np.ones(2), False, np.zeros(1))  # no member rewards: stale
    assert buffer.segment_member_rewards(np.array([10]), 5) is None
    buffer.relabel(lambda x: x[:, 0])  # a mean-only relabel does not make them current either
    assert not buffer.members_current
