"""The replay buffer: transitions, their episodes, and the simulator state of every step.

Positions are absolute step counts (`t = 0, 1, ...`); the stored row of t is `t % capacity`,
and t is still held while `t >= total - capacity`. Episodes are recorded by their first t and
length, so segments for queries are cut from whole stored episodes only.

With `reward_members = E > 0` the buffer also keeps every ensemble member's reward of every
row, as the last relabel (and the steps added since, with the same model) computed them.
Query selection reads them from here instead of running the ensemble again over the pool:
they are current from a relabel until a step is added without them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from .sac import Batch


class ReplayBuffer:
    def __init__(
        self, capacity: int, obs_dim: int, action_dim: int, sim_state_dim: int, reward_members: int = 0
    ) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.pre_tanh = np.zeros((capacity, action_dim), np.float32)  # u of each action a = tanh(u)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)  # what SAC learns from: true or predicted
        self.true_rewards = np.zeros(capacity, np.float32)
        self.not_done = np.zeros(capacity, np.float32)
        self.sim_states = np.zeros((capacity, sim_state_dim), np.float64)
        self.member_rewards = np.zeros((capacity, reward_members), np.float32)
        self.members_current = False  # member_rewards hold the current model's rewards of every row
        self.total = 0
        self.episode_starts: list[int] = []  # absolute t of each finished episode's first step
        self.episode_lengths: list[int] = []
        self._open_episode_start = 0

    @property
    def size(self) -> int:
        return min(self.total, self.capacity)

    def add(
        self,
        obs,
        action,
        reward: float,
        true_reward: float,
        next_obs,
        terminated: bool,
        sim_state,
        member_rewards=None,
        pre_tanh=None,
    ) -> None:
        """`pre_tanh`: the policy's sample u of action = tanh(u); None for actions not drawn so
        (the random warm-up), whose u is atanh(action)."""
        row = self.total % self.capacity
        self.pre_tanh[row] = pre_tanh if pre_tanh is not None else _atanh(action)
        if member_rewards is None:
            self.members_current = False
        else:
            self.member_rewards[row] = member_rewards
        self.obs[row] = obs
        self.actions[row] = action
        self.rewards[row] = reward
        self.true_rewards[row] = true_reward
        self.next_obs[row] = next_obs
        self.not_done[row] = 0.0 if terminated else 1.0
        self.sim_states[row] = sim_state
        self.total += 1

    def end_episode(self) -> None:
        self.episode_starts.append(self._open_episode_start)
        self.episode_lengths.append(self.total - self._open_episode_start)
        self._open_episode_start = self.total

    def stored_episodes(self, last: int | None = None, min_length: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(starts, lengths) of finished episodes still wholly in the buffer, oldest first: of those
        of at least `min_length` steps, the `last` ones. Segments are cut from these with
        `min_length` the segment's length, so a segment never spans two episodes, and an episode cut
        short (a Gymnasium robot that fell) shorter than a segment gives none: its steps train SAC
        but are never asked about, and every segment's true return stays exact (no padding). The
        window counts only episodes a segment can come from, so a run of falls (the last ten
        Hopper episodes all shorter than a segment) leaves QPA's window its last ten long ones,
        not none."""
        starts = np.asarray(self.episode_starts, dtype=np.int64)
        lengths = np.asarray(self.episode_lengths, dtype=np.int64)
        keep = (starts >= self.total - self.capacity) & (lengths >= min_length)
        starts, lengths = starts[keep], lengths[keep]
        if last is not None:
            starts, lengths = starts[-last:], lengths[-last:]
        return starts, lengths

    def rows(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t)
        if np.any(t < self.total - self.capacity) or np.any(t >= self.total):
            raise IndexError("step no longer (or not yet) in the buffer")
        return t % self.capacity

    def sample(
        self, batch_size: int, rng: np.random.Generator, device: torch.device, spread_weight: float = 0.0
    ) -> Batch:
        """A uniform batch; with `spread_weight` > 0 its `critic_bonus` is that weight times the std
        over ensemble members of each row's reward (RUNE), from the members the buffer keeps."""
        return self._batch(rng.integers(0, self.size, size=batch_size), device, spread_weight)

    def sample_hybrid(
        self,
        batch_size: int,
        rng: np.random.Generator,
        device: torch.device,
        recent_episodes: int,
        recent_fraction: float,
        spread_weight: float = 0.0,
    ) -> Batch:
        """QPA's hybrid experience replay: `recent_fraction` of the batch drawn uniformly from the
        steps since the start of the last `recent_episodes` finished episodes (the open episode's
        steps included), the rest uniformly from the whole buffer."""
        starts, _ = self.stored_episodes(last=recent_episodes)
        since = int(starts[0]) if len(starts) else max(0, self.total - self.size)
        num_recent = int(batch_size * recent_fraction)
        uniform = rng.integers(0, self.size, size=batch_size - num_recent)
        recent = self.rows(rng.integers(since, self.total, size=num_recent))
        return self._batch(np.concatenate([uniform, recent]), device, spread_weight)

    def _batch(self, index: np.ndarray, device: torch.device, spread_weight: float = 0.0) -> Batch:
        as_tensor = lambda a: torch.as_tensor(a[index], device=device)  # noqa: E731
        bonus = None
        if spread_weight > 0:
            if not self.members_current or self.member_rewards.shape[1] < 2:
                raise ValueError("the ensemble's spread needs every member's current reward of every row")
            # numpy's std (ddof 0), as RUNE computes r_int
            spread = self.member_rewards[index].std(axis=1, dtype=np.float64).astype(np.float32)
            bonus = torch.as_tensor(spread_weight * spread, device=device).unsqueeze(-1)
        return Batch(
            obs=as_tensor(self.obs),
            actions=as_tensor(self.actions),
            rewards=as_tensor(self.rewards).unsqueeze(-1),
            next_obs=as_tensor(self.next_obs),
            not_done=as_tensor(self.not_done).unsqueeze(-1),
            critic_bonus=bonus,
        )

    def relabel(self, reward_fn: Callable[[np.ndarray], np.ndarray], chunk: int = 100_000) -> int:
        """Rewrite the reward of every stored transition, wrapped-around rows included.

        `reward_fn` maps [n, obs+act] inputs to rewards [n], or to every member's rewards
        [n, E]: then SAC's reward is their mean and the members are kept for query selection."""
        with_members = False
        for start in range(0, self.size, chunk):
            stop = min(start + chunk, self.size)
            inputs = np.concatenate([self.obs[start:stop], self.actions[start:stop]], axis=1)
            rewards = reward_fn(inputs)
            with_members = rewards.ndim == 2
            if with_members:
                self.member_rewards[start:stop] = rewards
                rewards = rewards.mean(axis=1)
            self.rewards[start:stop] = rewards
        self.members_current = with_members
        return self.size

    def segment_rows(self, starts: np.ndarray, length: int) -> np.ndarray:
        """[N, length] buffer rows of segments starting at absolute steps `starts`."""
        t = np.asarray(starts, dtype=np.int64)[:, None] + np.arange(length)
        return self.rows(t)

    def segment_inputs(self, starts: np.ndarray, length: int) -> np.ndarray:
        rows = self.segment_rows(starts, length)
        return np.concatenate([self.obs[rows], self.actions[rows]], axis=-1)  # [N, H, obs+act]

    def segment_true_rewards(self, starts: np.ndarray, length: int) -> np.ndarray:
        return self.true_rewards[self.segment_rows(starts, length)]

    def segment_member_rewards(self, starts: np.ndarray, length: int) -> np.ndarray | None:
        """Every member's per-step rewards [E, N, H] of segments, or None while not current."""
        if not self.members_current:
            return None
        return np.moveaxis(self.member_rewards[self.segment_rows(starts, length)], -1, 0)

    def segment_sim_states(self, start: int, length: int) -> np.ndarray:
        return self.sim_states[self.segment_rows(np.array([start]), length)[0]]

    # checkpoints

    def save(self, path: Path) -> None:
        np.savez(
            path,
            obs=self.obs,
            actions=self.actions,
            pre_tanh=self.pre_tanh,
            next_obs=self.next_obs,
            rewards=self.rewards,
            true_rewards=self.true_rewards,
            not_done=self.not_done,
            sim_states=self.sim_states,
            member_rewards=self.member_rewards,
            counters=np.array([self.total, self._open_episode_start, self.capacity, int(self.members_current)]),
            episode_starts=np.asarray(self.episode_starts, np.int64),
            episode_lengths=np.asarray(self.episode_lengths, np.int64),
        )

    @classmethod
    def load(cls, path: Path) -> ReplayBuffer:
        data = np.load(path)
        total, open_start, capacity, members_current = (int(x) for x in data["counters"])
        buffer = cls(
            capacity,
            data["obs"].shape[1],
            data["actions"].shape[1],
            data["sim_states"].shape[1],
            data["member_rewards"].shape[1],
        )
        for name in (
            "obs",
            "actions",
            "next_obs",
            "rewards",
            "true_rewards",
            "not_done",
            "sim_states",
            "member_rewards",
        ):
            getattr(buffer, name)[:] = data[name]
        # checkpoints from before the pre-tanh samples were kept: atanh of the stored actions
        buffer.pre_tanh[:] = data["pre_tanh"] if "pre_tanh" in data.files else _atanh(data["actions"])
        buffer.total, buffer._open_episode_start = total, open_start
        buffer.members_current = bool(members_current)
        buffer.episode_starts = data["episode_starts"].tolist()
        buffer.episode_lengths = data["episode_lengths"].tolist()
        return buffer


def _atanh(action) -> np.ndarray:
    return np.arctanh(np.clip(np.asarray(action, np.float32), -1 + 1e-6, 1 - 1e-6))
