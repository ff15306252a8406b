"""Any Gymnasium environment by id (issue 41): its reward and episode end, terminated apart from
truncated in SAC's target, segments that never span two episodes, rendering from saved states, a
robot of the user's own by `module:EnvId`, and clear errors for what cannot work."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from tests.conftest import ROOT
from trainer.buffer import ReplayBuffer
from trainer.config import preset
from trainer.envs import GymnasiumEnv, is_gymnasium, make_env
from trainer.loop import Trainer
from trainer.render import SegmentRenderer, VideoSpec, check_renderable

SLIDER = "tests.trainer.gym_robot:Slider-v0"


def test_a_gymnasium_id_is_told_from_dm_control_and_meta_world_names():
    assert is_gymnasium("Hopper-v5") and is_gymnasium("HalfCheetah-v5") and is_gymnasium(SLIDER)
    assert not is_gymnasium("walker_walk") and not is_gymnasium("drawer-open") and not is_gymnasium("drawer-open-v3")
    assert type(make_env("drawer-open-v3", 0)).__name__ == "MetaWorldEnv"


def test_a_gymnasium_task_gets_dm_controls_settings_not_meta_worlds_though_its_name_has_a_hyphen():
    from trainer.envs import is_metaworld

    assert is_metaworld("drawer-open") and is_metaworld("drawer-open-v3")
    assert not is_metaworld("Hopper-v5") and not is_metaworld(SLIDER) and not is_metaworld("walker_walk")
    for env in ("Hopper-v5", SLIDER):  # QPA's dm_control settings (crops x20, 0.98), the gpu preset's 2x1024
        qpa, walker = preset("cpu", env, "qpa").reward, preset("cpu", "walker_walk", "qpa").reward
        assert (qpa.crop_repeats, qpa.accuracy_stop) == (walker.crop_repeats, walker.accuracy_stop) == (20, 0.98)
        assert (preset("gpu", env).sac.hidden_dim, preset("gpu", env).sac.hidden_depth) == (1024, 2)
    assert preset("cpu", "drawer-open", "qpa").reward.crop_repeats == 0


def test_hopper_ends_an_episode_when_it_falls_and_keeps_that_apart_from_the_time_limit():
    env = make_env("Hopper-v5", 0)
    assert isinstance(env, GymnasiumEnv) and (env.obs_dim, env.action_dim, env.max_episode_steps) == (11, 3, 1000)
    obs, steps, result = env.reset(), 0, None
    assert obs.dtype == np.float32 and obs.shape == (11,)
    rng = np.random.default_rng(0)
    while True:
        result = env.step(rng.uniform(-1, 1, 3))
        steps += 1
        if result.terminated or result.truncated:
            break
    assert result.terminated and not result.truncated and steps < 1000  # random actions: it falls
    assert np.isnan(result.success) and not env.has_success
    # the buffer keeps the difference: SAC bootstraps through a time limit, not through a fall
    buffer = ReplayBuffer(10, 11, 3, env.sim_state_dim)
    buffer.add(obs, np.zeros(3), 1.0, 1.0, obs, True, env.sim_state())
    buffer.add(obs, np.zeros(3), 1.0, 1.0, obs, False, env.sim_state())
    assert buffer.not_done[:2].tolist() == [0.0, 1.0]


def test_the_same_seed_gives_the_same_episode_and_actions_map_onto_the_boxs_bounds():
    def rollout(seed):
        env = make_env("HalfCheetah-v5", seed)
        first = env.reset()
        return first, [env.step(np.full(env.action_dim, 0.3)).reward for _ in range(5)]

    (a, ra), (b, rb) = rollout(3), rollout(3)
    assert np.array_equal(a, b) and ra == rb
    assert not np.array_equal(a, rollout(4)[0])


def test_segments_come_only_from_episodes_long_enough_and_never_span_two():
    buffer = ReplayBuffer(100, 1, 1, 1)
    for length in (10, 30, 5, 40):  # episodes cut short by falls, of these lengths
        for _ in range(length):
            buffer.add(np.zeros(1), np.zeros(1), 0.0, 0.0, np.zeros(1), False, np.zeros(1))
        buffer.end_episode()
    starts, lengths = buffer.stored_episodes(min_length=25)
    assert starts.tolist() == [10, 45] and lengths.tolist() == [30, 40]
    from trainer.queries.candidates import uniform_pairs

    pairs = uniform_pairs(starts, lengths, 500, 25, np.random.default_rng(0))
    for start in np.concatenate([pairs.first, pairs.second]):
        episode = np.searchsorted(starts, start, side="right") - 1
        assert starts[episode] <= start and start + 25 <= starts[episode] + lengths[episode]


def test_a_run_of_falls_leaves_the_recent_window_its_last_long_episodes():
    # QPA's window is the last ten episodes; on Hopper the last ten can all be falls shorter than a
    # segment. The window counts only the episodes a segment can come from (a Hopper qpa run of
    # the gym part once stopped at 6k steps: "no finished episode to draw segments from")
    from trainer.queries.schemes import select

    buffer = ReplayBuffer(1000, 1, 1, 1)
    for length in (60, 70, 80, *[8] * 12):  # three long episodes, then twelve falls
        for _ in range(length):
            buffer.add(np.zeros(1), np.zeros(1), 0.0, 0.0, np.zeros(1), False, np.zeros(1))
        buffer.end_episode()
    starts, lengths = buffer.stored_episodes(last=2, min_length=50)
    assert starts.tolist() == [60, 130] and lengths.tolist() == [70, 80]
    assert buffer.stored_episodes(last=10)[1].tolist() == [8] * 10  # no min_length: the last ten
    for scheme in ("qpa", "uniform"):
        chosen = select(scheme, buffer, None, 6, 50, np.random.default_rng(0), recent_episodes=10)
        assert chosen.records[0]["window_episodes"] == 3
        for start in np.concatenate([chosen.first, chosen.second]):
            assert any(s <= start and start + 50 <= s + n for s, n in ((0, 60), (60, 70), (130, 80)))


def test_pairs_render_from_saved_states_at_the_video_size():
    env = make_env("Hopper-v5", 0)
    env.reset()
    states = [env.sim_state()]
    for _ in range(15):
        env.step(np.full(3, 0.8))
        states.append(env.sim_state())
    with SegmentRenderer("Hopper-v5", VideoSpec(64, 48)) as renderer:
        frames = renderer.frames(np.stack(states))
        again = renderer.frames(np.stack(states[:1]))
        viewer = renderer.env._env.unwrapped.mujoco_renderer.viewer
        samples = viewer.con.offSamples  # the context was made with the model's settings as they were then
    assert frames.shape == (16, 48, 64, 3) and frames.std() > 5
    assert np.abs(frames[0].astype(int) - frames[-1]).mean() > 0.5  # the body moved
    assert np.array_equal(frames[0], again[0])  # the same state, the same frame
    assert renderer.fps == 30  # Hopper's 125 steps a second, capped
    assert samples == 0  # no multisampling, as the dm_control tasks draw (4x made a frame 2x dearer)


def test_a_robot_of_ones_own_trains_by_module_and_id(tmp_path):
    config = replace(
        preset("tiny", SLIDER, "duo"),
        steps=900,
        random_steps=200,
        pretrain_steps=200,
        session_every_steps=200,
        budget=20,
    )
    trainer = Trainer(config, tmp_path)
    trainer.run(progress=False)
    assert trainer.counters.queries > 0 and trainer.counters.labels == trainer.counters.queries
    assert trainer.eval_rows[-1]["step"] == 900
    # its episodes can end early (off the table): no labelled segment crosses an episode's end
    starts, lengths = trainer.buffer.stored_episodes()
    ends = set((starts + lengths).tolist())
    length = config.reward.segment_length
    for segment in trainer.labels.first:
        rows = [
            t
            for t in range(trainer.buffer.total - length + 1)
            if np.array_equal(trainer.buffer.segment_inputs(np.array([t]), length)[0], segment)
        ]
        assert rows and not any(rows[0] < end < rows[0] + length for end in ends)
    with SegmentRenderer(SLIDER, VideoSpec(32, 32)) as renderer:
        assert renderer.frames(trainer.buffer.sim_states[:3]).shape == (3, 32, 32, 3)


def test_qpa_with_surf_spends_its_budget_on_hopper_through_runs_of_falls(tmp_path, monkeypatch):
    # the schemes that draw from the last episodes (qpa's ten, and SURF's unlabelled pairs) on a
    # robot that falls within a segment most episodes: a session whose last ten episodes are all
    # falls still finds its segments (the ten long enough before them)
    config = replace(
        preset("tiny", "Hopper-v5", "qpa"),
        steps=1300,
        random_steps=600,
        pretrain_steps=100,
        session_every_steps=150,
        budget=100,
        queries_per_session=5,
    )
    # segments of 35 steps (45 stored with SURF's crop room): most random Hopper episodes are shorter
    config = replace(config, surf=replace(config.surf, enabled=True), reward=replace(config.reward, segment_length=35))
    trainer = Trainer(config, tmp_path)
    windows, session = [], Trainer.feedback_session

    def recording(self, scheme):  # the last ten episodes' lengths as each session begins
        windows.append(self.buffer.stored_episodes(last=config.recent_episodes)[1])
        return session(self, scheme)

    monkeypatch.setattr(Trainer, "feedback_session", recording)
    trainer.run(progress=False)
    c = trainer.counters
    # every session asked its 5, less a pair drawn twice or a segment drawn against itself, which is left out
    assert c.sessions == len(windows) == 4 and c.queries == c.labels and 16 <= c.queries <= 20
    first, second = (trainer.labels.state()[k] for k in ("first", "second"))
    asked = [tuple(sorted((a.tobytes(), b.tobytes()))) for a, b in zip(first, second)]
    assert len(asked) == c.labels and len(set(asked)) == len(asked) and all(a != b for a, b in asked)
    assert len(trainer.unlabelled) > 0
    assert any((w < config.query_length).all() for w in windows), windows  # it happened: ten falls in a row


class _NotMuJoCo:
    pass


def test_what_cannot_work_is_a_clear_cli_error_naming_the_problem(tmp_path):
    def train(env, *extra):
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "server",
                "train",
                "--preset",
                "tiny",
                "--env",
                env,
                *extra,
                "--out",
                str(tmp_path / "run"),
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=120,
        )

    unknown = train("Hoper-v5")
    assert (
        unknown.returncode == 2
        and "unknown Gymnasium id 'Hoper-v5'" in unknown.stderr
        and "Hopper-v5" in unknown.stderr
    )
    discrete = train("CartPole-v1")
    assert discrete.returncode == 2 and "Discrete action space" in discrete.stderr
    missing = train("no_such_package:Robot-v0")
    assert missing.returncode == 2 and "cannot import 'no_such_package'" in missing.stderr
    assert not (tmp_path / "run").exists()  # nothing written
    # a Gymnasium environment not built on MuJoCo keeps no state to render its pairs from: an error
    # at the start of a run that would show them to people (Pendulum is classic control)
    no_render = train("Pendulum-v1", "--server", "http://127.0.0.1:9", "--token", "x")
    assert no_render.returncode == 2 and "not MuJoCo-based" in no_render.stderr
    with pytest.raises(ValueError, match="not MuJoCo-based"):
        check_renderable(make_env("Pendulum-v1", 0))
