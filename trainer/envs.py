"""Environments by name: dm_control suite tasks, Meta-World v3 tasks and Gymnasium ids, one small interface.

Observations are flattened to float32 and actions live in [-1, 1]. Every step also returns
the simulator state (`sim_state()`), which the replay buffer keeps so that a segment chosen
later can be re-rendered without rendering during training.
"""

from __future__ import annotations

import functools
import os
import re
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # off-screen rendering; must precede MuJoCo's import

from dataclasses import dataclass
from typing import Protocol

import numpy as np

METAWORLD_TASKS = ("sweep-into", "drawer-open", "door-open", "window-open")


@dataclass(frozen=True)
class StepResult:
    obs: np.ndarray
    reward: float
    terminated: bool  # a true end of the episode (Gymnasium's fallen robot; dm_control and Meta-World have none)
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
                raise ValueError(
                    f"unknown dm_control task {name!r}: a domain_task of dm_control's suite, e.g. "
                    "walker_walk, cheetah_run, quadruped_walk, hopper_hop (a Meta-World task has "
                    "dashes: drawer-open)"
                )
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
            examples = ", ".join(
                sorted(k.removesuffix("-v3-goal-observable") for k in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE)[:6]
            )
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
        return np.concatenate(
            [data.qpos, data.qvel, data.mocap_pos.ravel(), data.mocap_quat.ravel(), self._env._last_rand_vec]
        ).astype(np.float64)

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


class GymnasiumEnv:
    """A Gymnasium environment by id (`Hopper-v5`), or `module:EnvId`, whose module Gymnasium
    imports first (how a user's package registers its own robot).

    The reward and the episode's end are the environment's: `terminated` (the robot fell, for Gym's
    locomotion tasks) stays apart from `truncated` (the time limit), so SAC bootstraps through the
    one and not the other. Actions live in [-1, 1] and are mapped onto the Box's bounds; observations
    are flattened to float32. The simulator state of a MuJoCo environment is its qpos and qvel (and
    its actuator activations, where it has any), which `set_sim_state` puts back for rendering;
    an environment that is not MuJoCo-based keeps no state (`sim_state_dim` 0) and trains, but
    cannot be rendered (`renderable`). `render_size` makes it with `render_mode="rgb_array"` at
    that size, for the renderer.
    """

    def __init__(self, name: str, seed: int, render_size: tuple[int, int] | None = None) -> None:
        import gymnasium as gym

        self.name = name
        env_id = _gym_id(name)
        kwargs = (
            {}
            if render_size is None
            else {"render_mode": "rgb_array", "width": render_size[0], "height": render_size[1]}
        )
        try:
            self._env = gym.make(env_id, **kwargs)
        except TypeError:  # an environment that takes no size: it renders at its own
            self._env = gym.make(env_id, render_mode="rgb_array") if render_size else gym.make(env_id)
        except gym.error.Error as exc:
            raise ValueError(f"Gymnasium cannot make {name!r}: {exc}") from None
        action_space, observation_space = self._env.action_space, self._env.observation_space
        if not isinstance(action_space, gym.spaces.Box):
            raise ValueError(
                f"{name!r} has a {type(action_space).__name__} action space; the trainer (SAC) needs a "
                "continuous Box action space"
            )
        if not isinstance(observation_space, gym.spaces.Box):
            raise ValueError(
                f"{name!r} has a {type(observation_space).__name__} observation space; the trainer needs "
                "a Box (flatten it with a gymnasium.wrappers.FlattenObservation in the registration)"
            )
        if not (np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
            raise ValueError(f"{name!r}'s action space is unbounded; the trainer's actions live in [-1, 1]")
        self._action_low = action_space.low.astype(np.float64)
        self._action_high = action_space.high.astype(np.float64)
        self.action_dim = int(np.prod(action_space.shape))
        self.obs_dim = int(np.prod(observation_space.shape))
        spec = self._env.spec
        self.max_episode_steps = int(spec.max_episode_steps) if spec and spec.max_episode_steps else 1000
        self.has_success = False
        self._seed, self._first_reset = seed, True
        self.renderable = self.unwrapped_data is not None and hasattr(self._env.unwrapped, "set_state")
        self.sim_state_dim = int(self.sim_state().shape[0])

    @property
    def unwrapped_data(self):
        return getattr(self._env.unwrapped, "data", None)

    @property
    def model(self):
        return self._env.unwrapped.model

    @property
    def data(self):
        return self._env.unwrapped.data

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step."""
        unwrapped = self._env.unwrapped
        return float(getattr(unwrapped, "dt", None) or 1.0 / self._env.metadata.get("render_fps", 30))

    def reset(self) -> np.ndarray:
        obs, _ = self._env.reset(seed=self._seed if self._first_reset else None)
        self._first_reset = False
        return np.asarray(obs, dtype=np.float32).ravel()

    def step(self, action: np.ndarray) -> StepResult:
        unit = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        scaled = self._action_low + (unit + 1.0) * 0.5 * (self._action_high - self._action_low)
        obs, reward, terminated, truncated, info = self._env.step(scaled.astype(self._env.action_space.dtype))
        success = float(info["success"]) if "success" in info else float("nan")
        return StepResult(
            np.asarray(obs, dtype=np.float32).ravel(), float(reward), bool(terminated), bool(truncated), success
        )

    def sim_state(self) -> np.ndarray:
        data = self.unwrapped_data
        if data is None or not hasattr(self._env.unwrapped, "set_state"):  # not MuJoCo-based: no state kept
            return np.zeros(0)
        return np.concatenate([data.qpos, data.qvel, data.act]).astype(np.float64)

    def set_sim_state(self, state: np.ndarray) -> None:
        if not self.renderable:
            raise ValueError(f"{self.name!r} is not MuJoCo-based: it keeps no simulator state to render from")
        import mujoco

        model, data = self.model, self.data
        data.qpos[:] = state[: model.nq]
        data.qvel[:] = state[model.nq : model.nq + model.nv]
        data.act[:] = state[model.nq + model.nv :]
        mujoco.mj_forward(model, data)

    def render(self) -> np.ndarray:
        return self._env.render()

    def rng_state(self) -> object:
        return self._env.unwrapped.np_random.bit_generator.state

    def set_rng_state(self, state: object) -> None:
        self._env.unwrapped.np_random.bit_generator.state = state
        self._first_reset = False

    def close(self) -> None:
        self._env.close()


def _gym_id(name: str) -> str:
    """The Gymnasium id of `name`, after importing `module` of `module:EnvId` (a CLI error names
    what is missing)."""
    import importlib

    import gymnasium as gym

    module, _, env_id = name.rpartition(":")
    if module:
        try:
            try:
                importlib.import_module(module)
            except ModuleNotFoundError:  # a module of the working directory, as `python -m` would find it
                if os.getcwd() in sys.path:
                    raise
                sys.path.append(os.getcwd())
                importlib.import_module(module)
        except ImportError as exc:
            raise ValueError(
                f"cannot import {module!r} for {name!r} ({exc}); install the package that registers "
                f"{env_id!r}, or put it on PYTHONPATH"
            ) from None
    if env_id not in gym.registry:
        import difflib

        close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ValueError(
            f"unknown Gymnasium id {env_id!r}{hint} (MuJoCo tasks need gymnasium[mujoco]: "
            f"pip install 'gymnasium[mujoco]')"
        )
    return env_id


def is_gymnasium(name: str) -> bool:
    """Gymnasium's names: `module:EnvId`, or an id with a version (`Hopper-v5`) in its registry."""
    if ":" in name:
        return True
    if not re.fullmatch(r"[A-Za-z0-9_./-]+-v\d+", name) or name.removesuffix("-v3") in _metaworld_names():
        return False
    import gymnasium as gym

    return name in gym.registry


def is_metaworld(name: str) -> bool:
    """Meta-World's names (`drawer-open`, `drawer-open-v3`): hyphenated, and not a Gymnasium id,
    whose names are hyphenated too (`Hopper-v5`)."""
    return "-" in name and not is_gymnasium(name)


@functools.cache
def _metaworld_names() -> frozenset[str]:
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    except ImportError:  # pragma: no cover - installed with the trainer
        return frozenset()
    return frozenset(k.removesuffix("-v3-goal-observable") for k in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE)


def make_env(name: str, seed: int) -> Env:
    """`walker_walk`, `cheetah_run`, ... (dm_control), `drawer-open`, ... (Meta-World v3), or a
    Gymnasium id (`Hopper-v5`, `module:EnvId`)."""
    if is_gymnasium(name):
        return GymnasiumEnv(name, seed)
    if "-" in name:
        if re.fullmatch(r"[A-Z].*-v\d+", name):  # a Gymnasium-style id that is not registered
            return GymnasiumEnv(name, seed)  # (its error names the id)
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
