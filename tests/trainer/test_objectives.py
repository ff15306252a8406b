"""Hidden objectives (issue 40): each computed on hand-built states, the teacher's labels following
it, and a run that learns it only through labels."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from trainer import objectives, teachers
from trainer.config import preset
from trainer.envs import make_env
from trainer.loop import Trainer


def _state(env, **set_named) -> np.ndarray:
    """The env's reset state with named qpos/qvel entries set, e.g. qvel={'rootx': -1.5}."""
    env.reset()
    physics = env.physics
    for kind, values in set_named.items():
        for name, value in values.items():
            getattr(physics.named.data, kind)[name] = value
    return physics.get_state().copy()


def test_walker_backward_rewards_moving_backwards_upright_and_not_forwards():
    env, objective = make_env("walker_walk", 0), objectives.OBJECTIVES["walker-backward"]
    backwards = _state(env, qpos={"rootz": 0.0}, qvel={"rootx": -1.5})
    forwards = _state(env, qpos={"rootz": 0.0}, qvel={"rootx": 1.5})
    fallen = _state(env, qpos={"rootz": -0.9}, qvel={"rootx": -1.5})
    r = objectives.rewards_at(env, objective, np.stack([backwards, forwards, fallen]))
    assert r[0] > 0.9 and r[1] < 0.25 and r[2] < r[0]
    assert all(0.0 <= x <= 1.0 for x in r)
    env.set_sim_state(backwards)
    assert objective.achieved(env.physics)
    env.set_sim_state(forwards)
    assert not objective.achieved(env.physics)


def test_cheetah_backward_rewards_speed_towards_its_tail():
    env, objective = make_env("cheetah_run", 0), objectives.OBJECTIVES["cheetah-backward"]
    states = np.stack([_state(env, qvel={"rootx": v}) for v in (-4.0, -1.5, 0.0, 4.0)])
    r = objectives.rewards_at(env, objective, states)
    assert r[0] == 1.0 and 0.0 < r[1] < 1.0 and r[2] < 0.01 and r[3] == 0.0  # (a reset has a little motion)


def _quadruped(height: float, upright: float, toe: float):
    xpos = {("torso", "z"): height, ("toe_back_right", "z"): toe}
    return SimpleNamespace(named=SimpleNamespace(data=SimpleNamespace(xpos=xpos)), torso_upright=lambda: upright)


def test_quadruped_raise_leg_wants_it_standing_level_with_the_right_hind_toe_up():
    objective = objectives.OBJECTIVES["quadruped-raise-leg"]
    raised, resting = _quadruped(0.48, 1.0, 0.3), _quadruped(0.48, 1.0, 0.08)
    lying, tilted = _quadruped(0.15, 1.0, 0.3), _quadruped(0.48, 0.2, 0.3)
    assert objective.reward(raised) == 1.0 and objective.achieved(raised)
    assert objective.reward(resting) == pytest.approx(0.2) and not objective.achieved(resting)
    assert objective.reward(lying) == 0.0 and objective.reward(tilted) < 0.3
    assert not objective.achieved(lying) and not objective.achieved(tilted)
    # the real body at rest: standing on four feet, the toe on the ground
    env = make_env("quadruped_walk", 0)
    env.reset()
    for _ in range(100):
        env.step(np.zeros(env.action_dim))
    assert objective.reward(env.physics) == pytest.approx(0.2, abs=0.02) and not objective.achieved(env.physics)


def test_the_teachers_labels_follow_the_objective_with_their_noise():
    env, objective = make_env("walker_walk", 0), objectives.OBJECTIVES["walker-backward"]
    back = objectives.rewards_at(
        env,
        objective,
        np.stack([_state(env, qpos={"rootz": 0.0}, qvel={"rootx": -v}) for v in np.linspace(0.6, 1.4, 10)]),
    )
    fore = objectives.rewards_at(
        env,
        objective,
        np.stack([_state(env, qpos={"rootz": 0.0}, qvel={"rootx": v}) for v in np.linspace(0.6, 1.4, 10)]),
    )
    first, second = np.stack([fore] * 500), np.stack([back] * 500)
    limits = teachers.Thresholds()
    oracle = teachers.label_pairs(first, second, teachers.TEACHERS["oracle"], limits, np.random.default_rng(0))
    assert (oracle == teachers.SECOND).all()  # the backward segment, whichever side
    swapped = teachers.label_pairs(second, first, teachers.TEACHERS["oracle"], limits, np.random.default_rng(0))
    assert (swapped == teachers.FIRST).all()
    mistaken = teachers.label_pairs(first, second, teachers.TEACHERS["mistake"], limits, np.random.default_rng(0))
    assert 0.05 < (mistaken == teachers.FIRST).mean() < 0.15  # B-Pref's 10% of mistakes on top


def test_an_episode_succeeds_by_its_share_of_achieved_steps_decided_at_its_end():
    env = objectives.make_task_env("cheetah_run", 0, "cheetah-backward")
    env.reset()
    successes = []
    done = False
    while not done:
        result = env.step(np.zeros(env.action_dim))
        successes.append(result.success)
        done = result.terminated or result.truncated
        assert 0.0 <= result.reward <= 1.0
    assert successes[:-1] == [0.0] * (len(successes) - 1) and successes[-1] == 0.0  # standing still: not backwards


def test_a_run_on_an_objective_keeps_it_as_its_true_reward_and_its_learned_reward_sees_only_labels(tmp_path):
    config = replace(preset("tiny", "cheetah_run", "duo"), objective="cheetah-backward", steps=1300)
    trainer = Trainer(config, tmp_path)
    trainer.run(progress=False)
    buffer, objective = trainer.buffer, objectives.OBJECTIVES["cheetah-backward"]
    env = make_env("cheetah_run", 0)
    # the stored true reward of step t is the objective's in the state step t ended in
    steps = np.arange(10, 900, 97)
    expected = objectives.rewards_at(env, objective, buffer.sim_states[buffer.rows(steps + 1)])
    assert np.allclose(buffer.true_rewards[buffer.rows(steps)], expected, atol=1e-6)
    assert trainer.eval_rows[-1]["eval_success"] in (0.0, 1.0)  # the objective's success rate
    with pytest.raises(ValueError, match="cheetah domain"):
        replace(preset("tiny", "walker_walk"), objective="cheetah-backward").validate()
