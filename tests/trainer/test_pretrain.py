"""The k-NN state-entropy reward against a brute-force computation."""

from __future__ import annotations

import numpy as np
import torch

from trainer.pretrain import RunningStd, knn_distance, state_entropy_reward


def brute_force(queries: np.ndarray, points: np.ndarray, k: int) -> np.ndarray:
    distances = np.sqrt(((queries[:, None, :] - points[None, :, :]) ** 2).sum(-1))
    return np.sort(distances, axis=1)[:, k]  # (k+1)-th smallest, the query itself being 0th


def test_knn_matches_brute_force_across_chunks():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(2500, 7)).astype(np.float32)
    queries = points[rng.choice(2500, 64, replace=False)]
    expected = brute_force(queries, points, k=5)
    for chunk in (100, 999, 10_000):
        got = knn_distance(torch.as_tensor(queries), torch.as_tensor(points), k=5, chunk=chunk).numpy()
        assert np.allclose(got, expected, atol=1e-4)
    assert np.allclose(expected, brute_force(queries, points, 5))


def test_running_std_matches_numpy():
    rng = np.random.default_rng(1)
    stats = RunningStd()
    chunks = [rng.normal(3.0, 2.0, size=n) for n in (10, 100, 1000)]
    for chunk in chunks:
        stats.update(torch.as_tensor(chunk))
    everything = np.concatenate(chunks)
    assert abs(stats.mean - everything.mean()) < 1e-3 and abs(stats.std - everything.std()) < 1e-3


def test_reward_is_normalised_distance():
    rng = np.random.default_rng(2)
    points = torch.as_tensor(rng.normal(size=(500, 3)).astype(np.float32))
    stats = RunningStd()
    reward = state_entropy_reward(points[:50], points, 5, stats)
    assert reward.shape == (50, 1)
    assert torch.allclose(reward[:, 0] * stats.std, knn_distance(points[:50], points, 5), atol=1e-5)
