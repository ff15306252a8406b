"""Hidden objectives: behaviours no task rewards, as stand-ins for a person (issue 40).

The DUO paper's user study (its section 5.6) has a person teach a quadruped to stand and raise
its right hind leg, a behaviour no reward function of the task describes. A scripted teacher
cannot be that person, but it can judge by an objective the task does not reward: each one here
is a per-step reward in [0, 1] computed from the simulator's state, and a per-step "achieved"
predicate for its success rule.

`ObjectiveEnv` puts an objective in the task's place: its step's reward is the objective's and its
success is the episode's (see `EPISODE_SUCCESS_SHARE`), so that everything downstream uses it as
the true reward: the scripted teachers' labels (with the B-Pref noise models), the evaluation's
return and success rate, SAC's ceiling (`--scheme sac` trains on the objective itself), and the
on-policy diagnostics. The reward the trainer learns sees none of it but the labels.

Objectives are computed from the physics after `set_sim_state` as well, so the reward of any saved state
can be read again (`rewards_at`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .envs import Env, StepResult

# an episode succeeds where the objective was achieved on at least this share of its steps
EPISODE_SUCCESS_SHARE = 0.5


def _tolerance(x: float, low: float, margin: float, value_at_margin: float = 0.1) -> float:
    """1 at or above `low`, falling linearly to `value_at_margin` at `low - margin` and to 0 below
    (dm_control's tolerance with a linear sigmoid and an open upper bound)."""
    if x >= low:
        return 1.0
    if margin <= 0:
        return 0.0
    distance = (low - x) / margin
    return float(max(0.0, 1.0 - (1.0 - value_at_margin) * distance)) if distance <= 1 else 0.0


@dataclass(frozen=True)
class Objective:
    name: str
    domain: str  # the dm_control domain whose physics it reads (walker, cheetah, quadruped)
    task: str  # the task it is taught on by default (the domain's, e.g. walker_walk)
    description: str  # what a person would be asked to teach (the run's default instructions)
    reward: Callable[[object], float]  # physics -> per-step reward in [0, 1]
    achieved: Callable[[object], bool]  # physics -> whether this step shows the behaviour


def _walker_backward_reward(physics) -> float:
    standing = _tolerance(physics.torso_height(), 1.2, 0.6)
    upright = (1.0 + physics.torso_upright()) / 2.0
    moving = _tolerance(-physics.horizontal_velocity(), 1.0, 0.5, value_at_margin=0.5)
    return float((3.0 * standing + upright) / 4.0 * (5.0 * moving + 1.0) / 6.0)


def _walker_backward_achieved(physics) -> bool:
    return bool(physics.torso_height() >= 1.0 and -physics.horizontal_velocity() >= 0.5)


def _cheetah_backward_reward(physics) -> float:
    return _tolerance(-physics.speed(), 3.0, 3.0, value_at_margin=0.0)


def _cheetah_backward_achieved(physics) -> bool:
    return bool(-physics.speed() >= 1.5)


QUADRUPED_STAND_HEIGHT = 0.4  # the torso's height; it rests at 0.48 on its four feet
QUADRUPED_RAISED_TOE = 0.25  # the right hind toe's height; a toe on the ground is at 0.08


def _quadruped_parts(physics) -> tuple[float, float, float]:
    z = physics.named.data.xpos
    return float(z["torso", "z"]), float(physics.torso_upright()), float(z["toe_back_right", "z"])


def _quadruped_raise_leg_reward(physics) -> float:
    height, upright, toe = _quadruped_parts(physics)
    standing = _tolerance(height, QUADRUPED_STAND_HEIGHT, 0.2)
    level = _tolerance(upright, 0.9, 0.9, value_at_margin=0.0)
    raised = _tolerance(toe, QUADRUPED_RAISED_TOE, QUADRUPED_RAISED_TOE - 0.08, value_at_margin=0.0)
    return float(standing * level * (0.2 + 0.8 * raised))


def _quadruped_raise_leg_achieved(physics) -> bool:
    height, upright, toe = _quadruped_parts(physics)
    return bool(height >= QUADRUPED_STAND_HEIGHT and upright >= 0.9 and toe >= QUADRUPED_RAISED_TOE)


OBJECTIVES: dict[str, Objective] = {
    o.name: o
    for o in (
        Objective(
            "walker-backward",
            "walker",
            "walker_walk",
            "Teach the walker to walk backwards: upright, torso high, moving to the left of the screen "
            "(backwards) at a steady pace. Prefer the clip where it moves backwards more while staying up.",
            _walker_backward_reward,
            _walker_backward_achieved,
        ),
        Objective(
            "cheetah-backward",
            "cheetah",
            "cheetah_run",
            "Teach the cheetah to run backwards: prefer the clip where it moves faster towards its tail "
            "(to the left of the screen), whatever its posture.",
            _cheetah_backward_reward,
            _cheetah_backward_achieved,
        ),
        Objective(
            "quadruped-raise-leg",
            "quadruped",
            "quadruped_walk",
            "Teach the quadruped to stand on three legs and raise its right hind leg (the paper's user "
            "study): prefer the clip where it stands upright with that foot higher off the ground.",
            _quadruped_raise_leg_reward,
            _quadruped_raise_leg_achieved,
        ),
    )
}


def make_task_env(env: str, seed: int, objective: str | None = None) -> Env:
    """The run's task: `make_env`'s, with the objective in the task reward's place when one is named."""
    from .envs import make_env

    task = make_env(env, seed)
    return task if objective is None else ObjectiveEnv(task, objective_for(objective, env))


def objective_for(name: str, env: str) -> Objective:
    """The named objective, checked against the task it is to be taught on."""
    if name not in OBJECTIVES:
        raise ValueError(f"unknown objective {name!r}; choose from {', '.join(OBJECTIVES)}")
    objective = OBJECTIVES[name]
    if env.partition("_")[0] != objective.domain:
        raise ValueError(
            f"objective {name!r} reads the {objective.domain} domain's body; {env!r} is not a "
            f"{objective.domain} task (e.g. --env {objective.task})"
        )
    return objective


class ObjectiveEnv:
    """`env` with the objective's reward and success instead of the task's (module docstring)."""

    has_success = True

    def __init__(self, env: Env, objective: Objective) -> None:
        self._env, self.objective = env, objective
        self.name = env.name
        self.obs_dim, self.action_dim = env.obs_dim, env.action_dim
        self.max_episode_steps, self.sim_state_dim = env.max_episode_steps, env.sim_state_dim
        self._steps = self._achieved = 0

    @property
    def physics(self):
        return self._env.physics

    def reset(self) -> np.ndarray:
        self._steps = self._achieved = 0
        return self._env.reset()

    def step(self, action: np.ndarray) -> StepResult:
        result = self._env.step(action)
        physics = self._env.physics
        self._steps += 1
        self._achieved += self.objective.achieved(physics)
        done = result.terminated or result.truncated
        # the episode's success, decided at its end (the loop keeps an episode's largest success)
        success = float(self._achieved >= EPISODE_SUCCESS_SHARE * self._steps) if done else 0.0
        return StepResult(result.obs, self.objective.reward(physics), result.terminated, result.truncated, success)

    def sim_state(self) -> np.ndarray:
        return self._env.sim_state()

    def set_sim_state(self, state: np.ndarray) -> None:
        self._env.set_sim_state(state)

    def rng_state(self) -> object:
        return {"env": self._env.rng_state(), "steps": self._steps, "achieved": self._achieved}

    def set_rng_state(self, state: object) -> None:
        self._env.set_rng_state(state["env"])
        self._steps, self._achieved = state["steps"], state["achieved"]


def rewards_at(env: Env, objective: Objective, states: np.ndarray) -> np.ndarray:
    """The objective's reward of being in each simulator state [N, S] (a step's reward is that of
    the state it ends in)."""
    rewards = []
    for state in states:
        env.set_sim_state(state)
        rewards.append(objective.reward(env.physics))
    return np.asarray(rewards)
