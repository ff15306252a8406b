"""MRN's bi-level reward update (Liu et al. 2022, as RyanLiu112/MRN's code does it).

The reward is judged by the critic it trains. One SAC batch is relabelled by the ensemble-mean
reward with its gradient kept; a copy theta of the critic takes one unrolled SGD step on the
critic's loss under that reward (the twins' squared errors to r_psi + gamma V', V' from the target
critic and the current actor, held fixed):

    theta'(psi) = theta - lr * grad_theta L_critic(theta, psi)

and the outer loss is the Bradley-Terry cross-entropy of the latest session's labelled pairs with
Q_theta'(s_0, a_0), the first state-action of each segment, as the logits (each twin's, summed),
times `outer_weight`. Its gradient reaches psi only through theta'(psi): a second-order gradient
(`torch.autograd.grad(create_graph=True)`). The reward ensemble's own Adam takes the step. The
paper's title says implicit differentiation; the code unrolls one plain SGD step, as here.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call

from .reward_model import RewardEnsemble
from .sac import SAC, Batch


def unrolled_critic(
    critic: nn.Module, rewards: torch.Tensor, batch: Batch, target_v: torch.Tensor, discount: float, lr: float
) -> dict[str, torch.Tensor]:
    """theta' after one SGD step of the critic's loss on `batch` with `rewards` [B, 1] (kept in the
    graph: theta' is a function of whatever `rewards` depends on)."""
    params = {name: p.detach().clone().requires_grad_(True) for name, p in critic.named_parameters()}
    q = functional_call(critic, params, (torch.cat([batch.obs, batch.actions], dim=-1),))  # [2, B, 1]
    target = rewards + batch.not_done * discount * target_v
    loss = F.mse_loss(q, target.unsqueeze(0).expand_as(q)) * q.shape[0]  # the twins' MSEs summed, as SAC's
    grads = torch.autograd.grad(loss, list(params.values()), create_graph=True)
    return {name: p - lr * g for (name, p), g in zip(params.items(), grads)}


def outer_loss(
    critic: nn.Module,
    params: dict[str, torch.Tensor],
    first_inputs: torch.Tensor,
    second_inputs: torch.Tensor,
    targets: torch.Tensor,
) -> torch.Tensor:
    """Bradley-Terry cross-entropy of labelled pairs with the critic's Q at `params` of each
    segment's first [s, a] ([N, D] each) as the logits; targets P[second better]; each twin's loss
    summed."""
    q_first = functional_call(critic, params, (first_inputs,)).squeeze(-1)  # [2, N]
    q_second = functional_call(critic, params, (second_inputs,)).squeeze(-1)
    return (
        F.binary_cross_entropy_with_logits(q_second - q_first, targets.expand_as(q_first), reduction="none")
        .mean(1)
        .sum()
    )


def bilevel_update(
    agent: SAC,
    ensemble: RewardEnsemble,
    batch: Batch,
    first_inputs: torch.Tensor,
    second_inputs: torch.Tensor,
    targets: torch.Tensor,
    outer_weight: float,
) -> float:
    """One MRN step on the reward ensemble (module docstring); returns the outer loss. The agent is
    not changed: the caller's SAC update follows, with the moved reward."""
    config = agent.config
    with torch.no_grad():
        next_action, next_log_prob, _ = agent.actor.sample(batch.next_obs)
        next_inputs = torch.cat([batch.next_obs, next_action], dim=-1)
        target_v = agent.critic_target(next_inputs).float().min(0).values - agent.alpha * next_log_prob
    rewards = ensemble.member_rewards(torch.cat([batch.obs, batch.actions], dim=-1)).mean(0).unsqueeze(-1)
    params = unrolled_critic(agent.critic, rewards, batch, target_v, config.discount, config.critic_lr)
    loss = outer_weight * outer_loss(agent.critic, params, first_inputs, second_inputs, targets)
    ensemble.optimizer.zero_grad(set_to_none=True)
    loss.backward(inputs=list(ensemble.net.parameters()))
    ensemble.optimizer.step()
    return float(loss.detach())
