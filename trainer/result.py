"""What a run leaves behind, loaded for use elsewhere: the learned reward r̂(s, a) and the policy.

    from trainer.result import load_run

    run = load_run("runs/latest")          # the run folder's last checkpoint
    r_hat = run.reward(obs, action)         # the reward ensemble's mean, one value per row
    action = run.act(obs)                   # the policy's deterministic action

`render_policy` writes a video of the policy's episodes (`rlhf render-policy RUN OUT.mp4`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import checkpoint
from .config import MrnConfig, RuneConfig, SurfConfig, TrainConfig
from .envs import Env, make_env
from .objectives import make_task_env
from .reward_model import RewardConfig, RewardEnsemble
from .sac import SAC, SACConfig


def config_from_dict(values: dict) -> TrainConfig:
    """A TrainConfig from its `asdict` form (config.json, a checkpoint)."""
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ValueError(f"not a run configuration: unknown fields {', '.join(unknown)}")
    nested = {"sac": SACConfig, "reward": RewardConfig, "surf": SurfConfig, "rune": RuneConfig, "mrn": MrnConfig}
    kwargs = {}
    for key, value in values.items():
        if key in nested:
            kind = nested[key]
            value = kind(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
        kwargs[key] = value
    return TrainConfig(**kwargs)


@dataclass
class RunResult:
    """A run's learned reward and policy, as its last checkpoint holds them."""

    config: TrainConfig
    ensemble: RewardEnsemble
    agent: SAC
    step: int  # env steps the run had taken
    queries: int  # queries asked by then
    labels: int

    @property
    def obs_dim(self) -> int:
        return self.ensemble.input_dim - self.agent.action_dim

    def reward(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """r̂(s, a): the ensemble's mean prediction for each row ([N, obs_dim], [N, action_dim]
        -> [N]; a single observation and action give one value). On the scale the reward was
        trained on (tanh outputs, in [-1, 1]), not the task's."""
        obs, action = np.asarray(obs, np.float32), np.asarray(action, np.float32)
        single = obs.ndim == 1
        obs, action = np.atleast_2d(obs), np.atleast_2d(action)
        if obs.shape[1] != self.obs_dim or action.shape[1] != self.agent.action_dim or len(obs) != len(action):
            raise ValueError(
                f"expected observations [N, {self.obs_dim}] and actions [N, {self.agent.action_dim}], "
                f"got {list(obs.shape)} and {list(action.shape)}"
            )
        values = self.ensemble.predict(np.concatenate([obs, action], axis=1))
        return values[0] if single else values

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The policy's action for one observation: its mean squashed by tanh (or a sample)."""
        obs = np.asarray(obs, np.float32)
        if obs.shape != (self.obs_dim,):
            raise ValueError(f"expected one observation of shape ({self.obs_dim},), got {list(obs.shape)}")
        return self.agent.act(obs, deterministic=deterministic)

    def make_env(self, seed: int = 0) -> Env:
        """The run's task, for rolling the policy out."""
        return make_task_env(self.config.env, seed, self.config.objective)


def load_run(run_dir: str | Path, device: str = "cpu") -> RunResult:
    """The learned reward ensemble and policy of a run folder (its `checkpoint/state.pt`).

    Nothing of the service or the replay buffer is needed: the checkpoint's config, agent,
    reward ensemble and counters are enough (docs/training.md, "Loading a result").

    Args:
        run_dir: A run folder written by `rlhf train --out` (it holds `checkpoint/`).
        device: Where the networks are loaded ("cpu", or e.g. "cuda").

    Returns:
        The run's config, reward ensemble and policy as of its last checkpoint, with the env
        steps, queries asked and labels trained on by then. `reward(obs, action)` is r̂(s, a) on
        the scale it was trained on (tanh outputs in [-1, 1]), `act(obs)` the deterministic
        action in [-1, 1], `make_env(seed)` the run's task.

    Raises:
        FileNotFoundError: `run_dir` holds no checkpoint.
    """
    path = checkpoint.state_path(run_dir)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: is {run_dir} a run folder with a checkpoint?")
    state = torch.load(path, map_location=device, weights_only=False)
    config = config_from_dict(state["config"])
    env = make_env(config.env, config.seed)  # only for the task's dimensions
    torch_device = torch.device(device)
    agent = SAC(env.obs_dim, env.action_dim, config.sac, torch_device)
    agent.load_state_dict(state["agent"])
    ensemble = RewardEnsemble(env.obs_dim + env.action_dim, config.reward, torch_device)
    ensemble.load_state_dict(state["ensemble"])
    counters = state["counters"]
    return RunResult(config, ensemble, agent, counters["step"], counters["queries"], counters["labels"])


def policy_episode_states(run: RunResult, seed: int, max_steps: int | None = None) -> tuple[np.ndarray, float, float]:
    """One deterministic episode: the simulator state before each step and after the last, its
    return under the task's reward, and its return under the learned reward."""
    env = run.make_env(seed)
    obs, done, steps = env.reset(), False, 0
    states, true_return, learned_return = [env.sim_state()], 0.0, 0.0
    while not done and (max_steps is None or steps < max_steps):
        action = run.act(obs)
        learned_return += float(run.reward(obs, action))
        result = env.step(action)
        true_return += result.reward
        states.append(env.sim_state())
        obs, done, steps = result.obs, result.terminated or result.truncated, steps + 1
    return np.asarray(states), true_return, learned_return


def render_policy(
    run: RunResult, out: str | Path, *, episodes: int = 1, seed: int = 0, max_steps: int | None = None, size: int = 224
) -> list[dict]:
    """An MP4 of `episodes` deterministic episodes of the run's policy, one after the other;
    returns each episode's steps and returns (true and learned)."""
    from .render import SegmentRenderer, VideoSpec, encode_mp4

    spec = VideoSpec(width=size, height=size)
    clips, summary = [], []
    with SegmentRenderer(run.config.env, spec) as renderer:
        for episode in range(episodes):
            states, true_return, learned_return = policy_episode_states(run, seed + episode, max_steps)
            clips.append(renderer.frames(states))
            summary.append(
                {
                    "episode": episode,
                    "seed": seed + episode,
                    "steps": len(states) - 1,
                    "return": true_return,
                    "learned_return": learned_return,
                }
            )
        fps = renderer.fps
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_bytes(encode_mp4(np.concatenate(clips), fps))
    return summary
