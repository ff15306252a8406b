"""SAC's pieces: the squashed-Gaussian log-density, Polyak averaging, an update step."""

from __future__ import annotations

import numpy as np
import torch
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from trainer.sac import SAC, Batch, SACConfig, soft_update, squashed_gaussian_log_prob


def test_log_density_agrees_with_torch_distributions():
    torch.manual_seed(0)
    mean, log_std = torch.randn(256, 6), torch.rand(256, 6) * 2 - 1.5
    reference = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform(cache_size=0)])
    actions = torch.tanh(Normal(mean, log_std.exp()).sample()).clamp(-0.999, 0.999)
    expected = reference.log_prob(actions).sum(-1)
    assert torch.allclose(squashed_gaussian_log_prob(mean, log_std, actions), expected, atol=1e-3, rtol=1e-4)


def test_actor_sample_log_prob_matches_log_prob_of_its_action():
    torch.manual_seed(1)
    agent = SAC(5, 3, SACConfig(hidden_dim=32, batch_size=8), torch.device("cpu"))
    obs = torch.randn(64, 5)
    action, log_prob, _ = agent.actor.sample(obs)
    assert torch.allclose(agent.actor.log_prob(obs, action), log_prob[:, 0], atol=1e-2)


def test_soft_update():
    source, target = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = target.weight.detach().clone()
    soft_update(target, source, 0.25)
    assert torch.allclose(target.weight, 0.75 * before + 0.25 * source.weight)


def test_update_changes_networks_and_reports_metrics():
    torch.manual_seed(2)
    agent = SAC(4, 2, SACConfig(hidden_dim=32, batch_size=16), torch.device("cpu"))
    batch = Batch(torch.randn(16, 4), torch.rand(16, 2) * 2 - 1, torch.randn(16, 1), torch.randn(16, 4), torch.ones(16, 1))
    actor_before = [p.detach().clone() for p in agent.actor.parameters()]
    target_before = [p.detach().clone() for p in agent.critic_target.parameters()]
    metrics = agent.update(batch)
    assert {"critic_loss", "actor_loss", "alpha", "entropy"} <= set(metrics)
    assert any(not torch.equal(a, b) for a, b in zip(actor_before, agent.actor.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(target_before, agent.critic_target.parameters()))
    agent.update(batch)  # the target moves every second update only
    moved = [p.detach().clone() for p in agent.critic_target.parameters()]
    agent.update(batch)
    assert any(not torch.equal(a, b) for a, b in zip(moved, agent.critic_target.parameters()))


def test_twin_critics_are_independent():
    agent = SAC(4, 2, SACConfig(hidden_dim=16), torch.device("cpu"))
    q = agent.q_values(torch.randn(10, 4), torch.zeros(10, 2))
    assert q.shape == (2, 10, 1) and not torch.allclose(q[0], q[1])
    assert np.isclose(agent.alpha.item(), 0.1)
