"""trainer/result.py: a run's learned reward and policy, loaded from its folder; the README's
snippet that does so, executed; and `rlhf render-policy`."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from trainer.config import preset
from trainer.loop import Trainer
from trainer.result import load_run

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.xdist_group("result")  # on one xdist worker: `run_dir` is trained once


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> tuple[Path, Trainer]:
    """A finished `tiny` DUO run in <tmp>/runs/latest, and the trainer that wrote it."""
    out = tmp_path_factory.mktemp("result") / "runs" / "latest"
    out.mkdir(parents=True)
    trainer = Trainer(replace(preset("tiny", "walker_walk"), scheme="duo"), out)
    trainer.run(progress=False)
    trainer.save_checkpoint()
    return out, trainer


def test_load_run_gives_the_runs_reward_and_policy(run_dir):
    out, trainer = run_dir
    run = load_run(out)
    counters = trainer.counters
    assert run.config == trainer.config and run.step == counters.step == 2000
    assert (run.queries, run.labels) == (counters.queries, counters.labels) and run.queries > 0
    obs = trainer.buffer.obs[:64]
    actions = trainer.buffer.actions[:64]
    expected = trainer.ensemble.predict(np.concatenate([obs, actions], axis=1))
    assert np.allclose(run.reward(obs, actions), expected, atol=1e-6)
    assert run.reward(obs[0], actions[0]) == pytest.approx(float(expected[0]), abs=1e-6)
    for o in obs[:8]:
        assert np.array_equal(run.act(o), trainer.agent.act(o, deterministic=True))
        assert np.all(np.abs(run.act(o)) <= 1.0)
    with pytest.raises(ValueError, match=r"expected observations \[N, 24\]"):
        run.reward(obs[:, :5], actions)
    with pytest.raises(ValueError, match="one observation"):
        run.act(obs)


def test_load_run_names_a_folder_without_a_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="is .* a run folder with a checkpoint"):
        load_run(tmp_path)


def test_readme_snippet_runs(run_dir):
    """The README's load-the-result snippet, as a user would run it beside `runs/latest`."""
    out, trainer = run_dir
    readme = (ROOT / "README.md").read_text()
    match = re.search(r"<!-- load-the-result snippet.*?-->\n```python\n(.*?)```", readme, re.S)
    assert match, "the README's load-the-result snippet is missing"
    result = subprocess.run(
        [sys.executable, "-c", match.group(1)],
        cwd=out.parent.parent,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert result.returncode == 0, result.stderr
    run = load_run(out)
    obs = run.make_env(seed=0).reset()
    r_hat = float(trainer.ensemble.predict(np.concatenate([obs, run.act(obs)])[None])[0])
    # the query count is DUO's (its elbow), which differs with the CPU's numerics (bf16 where it is fast)
    assert result.stdout.startswith(f"walker_walk: step 2000, {trainer.counters.queries} queries; ")
    assert f"r̂(s, a) = {r_hat:.3f}" in result.stdout


def test_render_policy_writes_the_episodes(run_dir, tmp_path):
    import imageio_ffmpeg

    out, _ = run_dir
    video = tmp_path / "policy.mp4"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "server",
            "render-policy",
            str(out),
            str(video),
            "--episodes",
            "2",
            "--max-steps",
            "30",
            "--size",
            "64",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.count("30 steps, return") == 2 and f"wrote {video}" in result.stdout
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    assert meta["size"] == (64, 64)
    assert sum(1 for _ in reader) == 2 * 31  # each episode: its first state and one frame per step
    missing = subprocess.run(
        [sys.executable, "-m", "server", "render-policy", str(tmp_path / "nothing"), str(tmp_path / "x.mp4")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert missing.returncode == 2 and "run folder with a checkpoint" in missing.stderr
    assert not (tmp_path / "x.mp4").exists()
