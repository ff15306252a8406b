"""The on-policy reward diagnostic, on hand-built rewards whose answers are known."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from trainer.diagnostics import reward_quality


def episodes(n: int = 4, length: int = 200, seed: int = 0):
    """Inputs [T, 3] whose first column is the true reward."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x = rng.normal(size=(length, 3)).astype(np.float32)
        out.append((x, x[:, 0].astype(np.float64)))
    return out


def measure(predict, eps=None, pairs=2000, seed=1):
    return reward_quality(predict, eps or episodes(), 50, pairs, np.random.default_rng(seed))


def test_the_true_reward_scores_one_and_its_negative_zero():
    right = measure(lambda x: x[:, 0])
    assert right["onpolicy_accuracy"] == 1.0 and right["onpolicy_rank_corr"] == pytest.approx(1.0)
    wrong = measure(lambda x: -x[:, 0])
    assert wrong["onpolicy_accuracy"] == 0.0 and wrong["onpolicy_rank_corr"] == pytest.approx(-1.0)


def test_a_reward_of_other_features_scores_chance():
    other = measure(lambda x: x[:, 1], episodes(40, 1000))  # many segments: sums of x1 and x0 independent
    assert 0.45 < other["onpolicy_accuracy"] < 0.55 and abs(other["onpolicy_rank_corr"]) < 0.05


def test_partial_knowledge_lies_between_and_rank_correlation_ignores_scale():
    rng = np.random.default_rng(2)

    def noisy(x):  # the true reward plus noise of the same size: right more often than not
        return x[:, 0] + rng.normal(size=len(x))

    partial = measure(noisy)
    assert 0.6 < partial["onpolicy_accuracy"] < 0.95 and 0.5 < partial["onpolicy_rank_corr"] < 0.9
    scaled = measure(lambda x: np.exp(3 * x[:, 0]))  # monotone per step: ranks are the same
    assert scaled["onpolicy_rank_corr"] == pytest.approx(1.0)
    assert scaled["onpolicy_accuracy"] < 1.0  # but sums of a convex transform reorder some pairs


def test_draws_are_its_own_and_seeded():
    a, b = (
        measure(lambda x: x[:, 0] + np.sin(7 * x[:, 1]), seed=3),
        measure(lambda x: x[:, 0] + np.sin(7 * x[:, 1]), seed=3),
    )
    assert a == b
    c = measure(lambda x: x[:, 0] + np.sin(7 * x[:, 1]), seed=4)
    assert c["onpolicy_accuracy"] != a["onpolicy_accuracy"]  # other pairs


def test_nothing_to_measure_is_nan():
    short = [(np.zeros((10, 3), np.float32), np.zeros(10))]
    assert all(math.isnan(v) for v in measure(lambda x: x[:, 0], short).values())
    flat = [(np.ones((100, 3), np.float32), np.ones(100))]  # every pair tied, no variation
    assert all(math.isnan(v) for v in measure(lambda x: x[:, 0], flat).values())


def test_the_heldout_pool_shares_no_transition_with_any_labelled_or_candidate_segment(tmp_path):
    """Issue 37's measure: its pairs come from rollouts that never enter the buffer (where every
    candidate and labelled segment is cut from), and measuring changes nothing in the run."""
    from dataclasses import replace

    from trainer.config import preset
    from trainer.loop import Trainer

    config = replace(preset("tiny", "walker_walk", "duo"), steps=1500, eval_every_steps=500)
    for name in ("measured", "unmeasured"):
        (tmp_path / name).mkdir()
    trainer = Trainer(config, tmp_path / "measured")
    pools, original = [], trainer.heldout_pool

    def keep(eval_episodes):
        pools.append(original(eval_episodes))
        return pools[-1]

    trainer.heldout_pool = keep
    trainer.run(progress=False)
    assert len(pools) == len(trainer.eval_rows) >= 3 and all(
        len(p) == config.eval_episodes + config.heldout_episodes for p in pools
    )
    stored = trainer.buffer.size
    buffer_rows = {
        row.tobytes() for row in np.concatenate([trainer.buffer.obs[:stored], trainer.buffer.actions[:stored]], 1)
    }
    labelled_rows = {
        row.tobytes()
        for row in np.concatenate([trainer.labels.first, trainer.labels.second]).reshape(
            -1, trainer.labels.first.shape[-1]
        )
    }
    assert labelled_rows and labelled_rows <= buffer_rows  # the labels are stretches of the buffer
    pool_rows = {row.tobytes() for pool in pools for inputs, _ in pool for row in inputs}
    assert len(pool_rows) > 1000 and not pool_rows & buffer_rows
    rows = list(csv.DictReader(open(tmp_path / "measured" / "eval.csv")))
    assert all(math.isfinite(float(r["heldout_accuracy"])) for r in rows if int(r["labels"]) > 0)
    # the measure draws from streams of its own: without it the run is the same run
    unmeasured = Trainer(replace(config, heldout_episodes=0), tmp_path / "unmeasured")
    unmeasured.heldout_pool = lambda eval_episodes: list(eval_episodes)
    unmeasured.run(progress=False)
    other = list(csv.DictReader(open(tmp_path / "unmeasured" / "eval.csv")))
    assert [r["eval_return"] for r in rows] == [r["eval_return"] for r in other]
    assert [r["onpolicy_accuracy"] for r in rows] == [r["onpolicy_accuracy"] for r in other]
