"""End-to-end runs of the PEBBLE loop on real MuJoCo tasks, sized to take seconds."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from trainer.config import preset
from trainer.loop import Trainer, train

ROOT = Path(__file__).resolve().parents[2]


def read_csv(path: Path) -> list[dict]:
    with open(path) as handle:
        return list(csv.DictReader(handle))


def test_smoke_past_pretraining_and_two_feedback_sessions(tmp_path):
    config = replace(preset("tiny", "walker_walk"), scheme="entropy")
    trainer = Trainer(config, tmp_path)
    counters = trainer.run(progress=False)
    assert (counters.step, counters.episode) == (2000, 2)
    assert counters.sessions == 3 and counters.queries == 30 and counters.labels == 30  # budget spent
    assert trainer.agent.num_updates > 1000  # past warm-up: pre-training and reward-driven updates
    assert trainer.entropy_stats.count > 100  # the state-entropy bonus was used
    assert len(trainer.labels) == 30 and 0.0 <= counters.reward_accuracy <= 1.0
    # the last relabel and every later step use the final reward model: all rows agree with it
    inputs = np.concatenate([trainer.buffer.obs, trainer.buffer.actions], axis=1)
    assert np.allclose(trainer.buffer.rewards, trainer.ensemble.predict(inputs), atol=1e-5)
    assert trainer.buffer.members_current  # and so do the member rewards that selection reads
    assert np.allclose(trainer.buffer.member_rewards, trainer.ensemble.predict_members(inputs), atol=1e-5)
    assert not np.allclose(trainer.buffer.rewards, trainer.buffer.true_rewards)
    evals = read_csv(tmp_path / "eval.csv")
    assert [int(r["step"]) for r in evals] == [0, 1000, 2000]
    assert int(evals[-1]["queries"]) == 30
    # the reward's accuracy where the policy goes, measured at every evaluation on unasked pairs
    assert all(
        0.0 <= float(r["onpolicy_accuracy"]) <= 1.0 and -1.0 <= float(r["onpolicy_rank_corr"]) <= 1.0 for r in evals
    )
    assert counters.queries == 30  # not counted as queries


def test_sac_on_true_reward_asks_nothing(tmp_path):
    config = replace(preset("tiny", "cheetah_run"), scheme="sac", steps=1500)
    trainer = Trainer(config, tmp_path)
    counters = trainer.run(progress=False)
    assert counters.queries == 0 and counters.sessions == 0
    assert trainer.agent.num_updates == 1000
    assert np.array_equal(trainer.buffer.rewards[:1500], trainer.buffer.true_rewards[:1500])
    assert all(r["onpolicy_accuracy"] == "nan" for r in read_csv(tmp_path / "eval.csv"))  # no learned reward


def test_metaworld_task_reports_success(tmp_path):
    config = replace(preset("tiny", "drawer-open"), scheme="uniform", steps=1500, session_every_steps=200)
    counters = train(config, tmp_path, progress=False)
    assert counters.episode == 3 and counters.queries == 30  # 500-step episodes
    evals = read_csv(tmp_path / "eval.csv")
    assert all(r["eval_success"] in ("0.0", "1.0") for r in evals)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["final_eval"]["step"] == 1500
    # the summary says which numerics the run had (the tiny preset's SAC is float32), and on what CPU
    assert summary["machine"]["sac_bf16"] is False and config.sac.bf16 is False
    assert summary["machine"]["cpu"]
    assert summary["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()  # AVX2, AVX512, ...


def test_unknown_task_is_a_clear_cli_error(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "server", "train", "--env", "walker_fly", "--out", str(tmp_path / "r")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert result.returncode != 0 and "walker_fly" in result.stderr
    assert "--env" in result.stderr and "walker_walk" in result.stderr  # names the option and real tasks
    assert not (tmp_path / "r").exists()


def test_resume_without_a_checkpoint_and_a_demo_with_a_bad_task_fail_before_starting(tmp_path):
    def rlhf(*args):
        return subprocess.run(
            [sys.executable, "-m", "server", *args],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=120,
            env={**os.environ, "COLUMNS": "200"},
        )

    resumed = rlhf("train", "--resume", "--out", str(tmp_path / "empty"))
    assert resumed.returncode == 2 and "nothing to resume" in resumed.stderr and "Traceback" not in resumed.stderr
    no_skips = rlhf("train", "--max-skips", "0", "--out", str(tmp_path / "skips"))
    assert no_skips.returncode == 2 and "--max-skips" in no_skips.stderr and not (tmp_path / "skips").exists()
    demo = rlhf("demo", "--env", "walker_fly", "--data-dir", str(tmp_path / "demo"))
    assert demo.returncode == 2 and "unknown dm_control task 'walker_fly'" in demo.stderr
    assert not (tmp_path / "demo").exists()  # no service, no tokens, no folder


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_end(tmp_path):
    args = [
        "--preset",
        "tiny",
        "--env",
        "walker_walk",
        "--scheme",
        "entropy",
        "--steps",
        "2000",
        "--checkpoint-every-steps",
        "1000",
        "--no-progress",
        "--seed",
        "4",
    ]
    reference = train(
        replace(preset("tiny", "walker_walk"), scheme="entropy", steps=2000, checkpoint_every_steps=1000, seed=4),
        tmp_path / "whole",
        progress=False,
    )
    interrupted = tmp_path / "interrupted"
    proc = subprocess.Popen([sys.executable, "-m", "server", "train", *args, "--out", str(interrupted)], cwd=ROOT)
    state = interrupted / "checkpoint" / "state.pt"
    deadline = time.monotonic() + 120
    while not state.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert state.exists(), "no checkpoint was written"
    time.sleep(0.5)
    proc.kill()  # SIGKILL, mid-run
    proc.wait(10)
    assert not (interrupted / "summary.json").exists(), "the run finished before it was killed"
    resumed = subprocess.run(
        [sys.executable, "-m", "server", "train", *args, "--out", str(interrupted), "--resume"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    summary = json.loads((interrupted / "summary.json").read_text())
    for name in ("step", "episode", "queries", "labels", "sessions", "next_query_key"):
        assert summary[name] == getattr(reference, name), name
    whole_eval, resumed_eval = read_csv(tmp_path / "whole" / "eval.csv"), read_csv(interrupted / "eval.csv")
    assert [r["step"] for r in whole_eval] == [r["step"] for r in resumed_eval]
    assert np.allclose([float(r["eval_return"]) for r in whole_eval], [float(r["eval_return"]) for r in resumed_eval])
    # the trainer's seconds go on from the checkpoint's across the restart, and reach the summary
    walls = [float(r["wall_s"]) for r in read_csv(interrupted / "train.csv")]
    assert len(walls) == 2 and all(0 < a < b for a, b in zip(walls, walls[1:]))
    assert summary["wall_s"] == pytest.approx(walls[-1], abs=0.1)


def test_first_session_waits_for_a_finished_episode(tmp_path):
    """Pre-training outlasts its nominal end until an episode exists to cut segments from."""
    config = replace(
        preset("tiny", "walker_walk"),
        random_steps=100,
        pretrain_steps=100,
        steps=1100,
        budget=10,
        eval_every_steps=5000,
        session_every_steps=5000,
    )
    trainer = Trainer(config, tmp_path)
    counters = trainer.run(progress=False)
    assert counters.sessions == 1 and counters.queries == 10
    # every update from step 100 to 1000 used the state-entropy bonus (batch 64 each)
    assert trainer.entropy_stats.count >= 900 * 64


class Unanswered:
    """A label source whose answers have not come yet (people, `--no-wait`)."""

    asynchronous = True

    def __init__(self) -> None:
        self.submitted = 0

    def submit(self, queries, context) -> None:
        self.submitted += len(queries)

    def collect(self, wait: bool = False) -> list:
        return []


def test_a_first_session_without_answers_hides_the_true_reward_from_sac(tmp_path):
    config = replace(
        preset("tiny", "walker_walk"),
        random_steps=100,
        pretrain_steps=100,
        steps=1100,
        budget=10,
        eval_every_steps=5000,
        session_every_steps=5000,
    )
    source = Unanswered()
    trainer = Trainer(config, tmp_path, label_source=source)
    counters = trainer.run(progress=False)
    assert counters.sessions == 1 and source.submitted == 10 and counters.labels == 0
    buffer = trainer.buffer
    stored = np.concatenate([buffer.obs[: buffer.size], buffer.actions[: buffer.size]], axis=1)
    predicted = trainer.ensemble.predict_members(stored).mean(axis=1)
    assert np.allclose(buffer.rewards[: buffer.size], predicted, atol=1e-5)  # every row: the ensemble's reward
    assert not np.allclose(buffer.rewards[: buffer.size], buffer.true_rewards[: buffer.size], atol=1e-3)


class Trickle(Unanswered):
    """Answers one earlier query at each collect, whenever the loop asks: people with
    `--no-wait` (asynchronous), or a waiting source whose first wait timed out."""

    def __init__(self, trainer_steps, asynchronous: bool) -> None:
        super().__init__()
        self.asynchronous = asynchronous
        self.keys: list[int] = []
        self.asked_at: list[int] = []
        self.trainer_steps = trainer_steps

    def submit(self, queries, context) -> None:
        super().submit(queries, context)
        self.keys += [q.key for q in queries]
        self.asked_at.append(self.trainer_steps())

    def collect(self, wait: bool = False) -> list:
        return [(self.keys.pop(0), 0.0)] if self.keys else []


@pytest.mark.parametrize("asynchronous", [True, False])
def test_with_answers_that_come_late_sessions_fall_between_episodes_and_are_checkpointed(tmp_path, asynchronous):
    """A resume replays from the last checkpoint, and answers that came at other moments make the
    replay differ: a session after that checkpoint would be asked again differently (the service
    refuses a different batch under the same key). So while answers can come late, each session
    waits for the episode's end and a checkpoint follows it; what it overran counts towards the next."""
    config = replace(
        preset("tiny", "walker_walk"),
        steps=5000,
        session_every_steps=1500,
        checkpoint_every_steps=10_000,
        eval_every_steps=5000,  # evaluated at the start and the end only: what is checked here is when sessions fall
    )
    trainer = Trainer(config, tmp_path, label_source=None)
    source = Trickle(lambda: trainer.counters.step, asynchronous)
    trainer.label_source = source
    saved = []
    save = trainer.save_checkpoint
    trainer.save_checkpoint = lambda: (saved.append((trainer.counters.step, trainer.counters.sessions)), save())[1]
    counters = trainer.run(progress=False)
    # due at 1000 (pre-training ends), 2500 and 4000 (the one at 3000 ran 500 over): asked at episode
    # ends. Waiting, the first is asked at its step (no answer has come late yet: a replay asks it
    # the same way), and its wait got 1 answer of 10: the later ones wait for episode ends too.
    assert source.asked_at == [1000, 3000, 4000]
    assert counters.sessions == 3 and counters.queries == 30 and counters.labels > 0  # the budget spent
    for session, step in enumerate(source.asked_at, start=1):
        if asynchronous or session > 1:
            assert (step, session) in saved  # on disk before another step is taken or another answer read


def test_a_scripted_teacher_keeps_the_sessions_at_their_steps(tmp_path):
    config = replace(preset("tiny", "walker_walk"), steps=2000, session_every_steps=300, checkpoint_every_steps=10_000)
    trainer = Trainer(config, tmp_path)
    asked_at = []
    select = trainer.feedback_session
    trainer.feedback_session = lambda scheme: (asked_at.append(trainer.counters.step), select(scheme))[1]
    trainer.run(progress=False)
    assert asked_at[:3] == [1000, 1300, 1600]


def test_resuming_a_finished_run_adds_no_evaluation(tmp_path):
    config = replace(preset("tiny", "walker_walk"), steps=1200, eval_every_steps=1000)
    train(config, tmp_path, progress=False)
    rows = read_csv(tmp_path / "eval.csv")
    train(config, tmp_path, resume=True, progress=False)
    assert read_csv(tmp_path / "eval.csv") == rows and [int(r["step"]) for r in rows] == [0, 1000, 1200]


def test_sac_precision_options_reach_the_run_and_a_resume_with_others_names_them(tmp_path):
    def rlhf(*args):
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "server",
                "train",
                "--preset",
                "tiny",
                "--steps",
                "600",
                "--no-progress",
                "--scheme",
                "sac",
                "--out",
                str(tmp_path / "run"),
                *args,
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=300,
            env={**os.environ, "COLUMNS": "200"},
        )

    first = rlhf("--bf16", "--fused-adam")
    assert first.returncode == 0, first.stderr
    sac = json.loads((tmp_path / "run" / "config.json").read_text())["sac"]
    assert sac["bf16"] is True and sac["fused_adam"] is True  # the tiny preset's own are off
    other = rlhf("--resume", "--no-bf16", "--fused-adam")
    assert other.returncode == 2 and "Traceback" not in other.stderr  # a CLI error, before anything runs
    assert "sac.bf16: True in the checkpoint, False now" in " ".join(other.stderr.replace("│", " ").split())
    same = rlhf("--resume", "--bf16", "--fused-adam")
    assert same.returncode == 0, same.stderr
