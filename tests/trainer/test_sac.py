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
    batch = Batch(
        torch.randn(16, 4), torch.rand(16, 2) * 2 - 1, torch.randn(16, 1), torch.randn(16, 4), torch.ones(16, 1)
    )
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


def _batch(n: int, obs_dim: int = 4, action_dim: int = 2) -> Batch:
    return Batch(
        torch.randn(n, obs_dim),
        torch.rand(n, action_dim) * 2 - 1,
        torch.randn(n, 1),
        torch.randn(n, obs_dim),
        torch.ones(n, 1),
    )


def test_update_metrics_are_detached_tensors_read_only_when_logged():
    torch.manual_seed(3)
    agent = SAC(4, 2, SACConfig(hidden_dim=32, batch_size=16), torch.device("cpu"))
    metrics = agent.update(_batch(16))
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 and not v.requires_grad for v in metrics.values())
    assert np.isclose(float(metrics["alpha"]), agent.alpha.item())


def test_bf16_path_keeps_float32_weights_and_follows_the_float32_path():
    """bf16 autocast and the fused Adam kernel change rounding, not the update: from the same
    start, a few steps on the same batches move the weights the way the float32 path does, and
    everything the update keeps (weights, optimiser moments, alpha) stays float32."""
    torch.manual_seed(4)
    batches = [_batch(64, 24, 6) for _ in range(5)]
    torch.manual_seed(5)
    start = torch.cat(
        [p.detach().flatten() for p in SAC(24, 6, SACConfig(hidden_dim=64), torch.device("cpu")).critic.parameters()]
    )
    agents = {}
    for name, config in (
        ("fp32", SACConfig(hidden_dim=64, batch_size=64)),
        ("fast", SACConfig(hidden_dim=64, batch_size=64, bf16=True, fused_adam=True)),
    ):
        torch.manual_seed(5)
        agent = SAC(24, 6, config, torch.device("cpu"))
        for batch in batches:
            torch.manual_seed(6)  # the same reparameterisation noise on both paths
            metrics = agent.update(batch)
        agents[name] = (agent, metrics)
    fast, fp32 = agents["fast"][0], agents["fp32"][0]
    assert fast.bf16 and not fp32.bf16
    assert all(p.dtype == torch.float32 for p in [*fast.actor.parameters(), *fast.critic.parameters(), fast.log_alpha])
    assert all(
        v.dtype == torch.float32
        for state in fast.critic_optimizer.state.values()
        for v in state.values()
        if isinstance(v, torch.Tensor) and v.dim() > 0
    )
    assert all(torch.isfinite(v) for v in agents["fast"][1].values())
    moved = {
        name: torch.cat([p.detach().flatten() for p in agent.critic.parameters()]) - start
        for name, (agent, _) in agents.items()
    }
    assert moved["fp32"].abs().max() > 1e-3  # the critics did learn something
    # Adam's steps are near sign(gradient): rounding flips a few small gradients, not the direction
    assert torch.nn.functional.cosine_similarity(moved["fast"], moved["fp32"], dim=0) > 0.9
    changed = [not torch.equal(a, b) for a, b in zip(fast.actor.parameters(), fp32.actor.parameters())]
    assert any(changed)  # and bf16 did change the rounding: this is not the float32 path


def test_bf16_none_follows_the_hardware():
    from trainer.sac import fast_bf16

    agent = SAC(4, 2, SACConfig(hidden_dim=16, bf16=None), torch.device("cpu"))
    assert agent.bf16 == fast_bf16(torch.device("cpu"))
    assert not SAC(4, 2, SACConfig(hidden_dim=16), torch.device("cpu")).bf16
