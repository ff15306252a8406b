"""Environments by name: dm_control suite tasks and Meta-World v3 tasks, one small interface.

Observations are flattened to float32 and actions live in [-1, 1]. Every step also returns
the simulator state (`sim_state()`), which the replay buffer keeps so that a segment chosen
later can be re-rendered without rendering during training.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # off-screen rendering; must precede MuJoCo's import

from dataclasses import dataclass
from typing import Protocol

import numpy as np

METAWORLD_TASKS = ("sweep-into", "drawer-open", "door-open", "window-open")


@dataclass(frozen=True)
class StepResult:
    obs: np.ndarray
    reward: float
    terminated: bool  # a true end of the episode (none of these tasks has one; kept for SAC's target)
    truncated: bool  # the time limit
    success: float  # Meta-World's success flag; NaN for dm_control


class Env(Protocol):
    name: str
    obs_dim: int
    action_dim: int
    max_episode_steps: int
    sim_state_dim: int
    has_success: bool

    def reset(self) -> np.ndarray: ...
    def step(self, action: np.ndarray) -> StepResult: ...
    def sim_state(self) -> np.ndarray: ...
    def set_sim_state(self, state: np.ndarray) -> None: ...
    def rng_state(self) -> object: ...
    def set_rng_state(self, state: object) -> None: ...


def _flatten(observation: dict) -> np.ndarray:
    return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in observation.values()])


class DMControlEnv:
    """A dm_control suite task, e.g. `walker_walk` (domain `walker`, task `walk`)."""

    has_success = False

    def __init__(self, name: str, seed: int) -> None:
        from dm_control import suite

        domain, _, task = name.partition("_")
        if (domain, task) not in suite.ALL_TASKS:
            # domains with underscores (e.g. ball_in_cup_catch, point_mass_easy)
            matches = [(d, t) for d, t in suite.ALL_TASKS if f"{d}_{t}" == name]
            if not matches:
                raise ValueError(f"unknown dm_control task {name!r}: a domain_task of dm_control's suite, e.g. "
                                 "walker_walk, cheetah_run, quadruped_walk, hopper_hop (a Meta-World task has "
                                 "dashes: drawer-open)")
            domain, task = matches[0]
        self.name = name
        self._env = suite.load(domain, task, task_kwargs={"random": seed})
        spec = self._env.action_spec()
        # the agent acts in [-1, 1]; map that onto the task's own bounds (quadruped's are wider)
        self._action_low = np.asarray(spec.minimum, dtype=np.float64)
        self._action_high = np.asarray(spec.maximum, dtype=np.float64)
        self.action_dim = int(spec.shape[0])
        self.obs_dim = int(sum(np.prod(s.shape) for s in self._env.observation_spec().values()))
        self.max_episode_steps = int(round(self._env._step_limit))
        self.sim_state_dim = int(self._env.physics.get_state().shape[0])

    @property
    def physics(self):
        return self._env.physics

    def reset(self) -> np.ndarray:
        return _flatten(self._env.reset().observation)

    def step(self, action: np.ndarray) -> StepResult:
        unit = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        step = self._env.step(self._action_low + (unit + 1.0) * 0.5 * (self._action_high - self._action_low))
        return StepResult(_flatten(step.observation), float(step.reward or 0.0), False, step.last(), float("nan"))

    def sim_state(self) -> np.ndarray:
        return self._env.physics.get_state().copy()

    def set_sim_state(self, state: np.ndarray) -> None:
        with self._env.physics.reset_context():
            self._env.physics.set_state(state)

    def rng_state(self) -> object:
        return self._env.task.random.get_state()

    def set_rng_state(self, state: object) -> None:
        self._env.task.random.set_state(state)


class MetaWorldEnv:
    """A Meta-World v3 task, e.g. `drawer-open`, with the goal in the observation.

    Every reset draws a new layout (object and goal positions, Meta-World's `rand_vec`) from
    the env's own seeded generator, as BPref trains them; Meta-World's goal-observable
    constructor freezes the first layout, which would train on one layout and evaluate on
    others. The layout is not in qpos (it moves bodies of the model), so the simulator state
    carries it: a renderer given a state from another episode moves the bodies back first.
    """

    has_success = True

    def __init__(self, name: str, seed: int) -> None:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        task = name.removesuffix("-v3")
        key = f"{task}-v3-goal-observable"
        if key not in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
            examples = ", ".join(sorted(k.removesuffix("-v3-goal-observable") for k in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE)[:6])
            raise ValueError(f"unknown Meta-World task {name!r}: a Meta-World v3 task, e.g. {examples}")
        self.name = task
        self._env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key](seed=seed)
        self._env._freeze_rand_vec = False  # a new layout at every reset ...
        self._env.seeded_rand_vec = True  # ... drawn from env.np_random (seeded, checkpointed)
        self._seed = seed
        self._first_reset = True
        self.action_dim = int(self._env.action_space.shape[0])
        self.obs_dim = int(self._env.observation_space.shape[0])
        self.max_episode_steps = int(self._env.max_path_length)
        self._steps = 0
        self.sim_state_dim = int(self.sim_state().shape[0])

    @property
    def model(self):
        return self._env.model

    @property
    def data(self):
        return self._env.data

    def reset(self) -> np.ndarray:
        obs, _ = self._env.reset(seed=self._seed if self._first_reset else None)
        self._first_reset = False
        self._steps = 0
        return obs.astype(np.float32)

    def step(self, action: np.ndarray) -> StepResult:
        obs, reward, _terminated, _truncated, info = self._env.step(np.clip(action, -1, 1).astype(np.float32))
        self._steps += 1
        return StepResult(
            obs.astype(np.float32), float(reward), False, self._steps >= self.max_episode_steps, float(info["success"])
        )

    def sim_state(self) -> np.ndarray:
        """qpos, qvel, the mocap poses and the episode's layout (`rand_vec`), end to end."""
        data = self._env.data
        return np.concatenate([data.qpos, data.qvel, data.mocap_pos.ravel(), data.mocap_quat.ravel(),
                               self._env._last_rand_vec]).astype(np.float64)

    def set_sim_state(self, state: np.ndarray) -> None:
        """Puts the simulator in `state` (for rendering): the layout first, when it differs."""
        import mujoco

        env = self._env
        model, data = env.model, env.data
        nq, nv, nm = model.nq, model.nv, model.nmocap
        layout = state[nq + nv + 7 * nm :]
        if not np.array_equal(layout, env._last_rand_vec):
            env._last_rand_vec, env._freeze_rand_vec = layout.copy(), True
            try:  # the task's reset moves the bodies to this layout; the state then overrides the rest
                env.reset()
            finally:
                env._freeze_rand_vec = False
        data.qpos[:] = state[:nq]
        data.qvel[:] = state[nq : nq + nv]
        data.mocap_pos[:] = state[nq + nv : nq + nv + 3 * nm].reshape(nm, 3)
        data.mocap_quat[:] = state[nq + nv + 3 * nm : nq + nv + 7 * nm].reshape(nm, 4)
        mujoco.mj_forward(model, data)

    def rng_state(self) -> object:
        return self._env.np_random.bit_generator.state

    def set_rng_state(self, state: object) -> None:
        self._env.np_random.bit_generator.state = state


def make_env(name: str, seed: int) -> Env:
    """`walker_walk`, `cheetah_run`, ... (dm_control) or `drawer-open`, ... (Meta-World v3)."""
    if "-" in name:
        return MetaWorldEnv(name, seed)
    return DMControlEnv(name, seed)


def random_rollout_states(name: str, steps: int, seed: int = 0) -> np.ndarray:
    """The simulator states of `steps` uniformly random actions (new episodes as needed):
    material for rendering checks and benchmarks."""
    env = make_env(name, seed)
    env.reset()
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(steps):
        states.append(env.sim_state())
        result = env.step(rng.uniform(-1, 1, env.action_dim))
        if result.terminated or result.truncated:
            env.reset()
    return np.array(states)
