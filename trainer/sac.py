"""Soft actor-critic as PEBBLE uses it (BPref's settings).

Tanh-squashed Gaussian actor with log-std squashed into [-5, 2]; twin Q critics (one
`EnsembleMLP` of 2) with a min target; learnable temperature (initial 0.1, target entropy
-|A|); critic target soft update every `target_update_every` updates.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .networks import EnsembleMLP, mlp, orthogonal_init


@dataclass(frozen=True)
class SACConfig:
    hidden_dim: int = 1024
    hidden_depth: int = 2
    batch_size: int = 1024
    actor_lr: float = 5e-4
    critic_lr: float = 5e-4
    alpha_lr: float = 1e-4
    init_temperature: float = 0.1
    discount: float = 0.99
    tau: float = 0.005
    target_update_every: int = 2
    actor_update_every: int = 1
    log_std_bounds: tuple[float, float] = (-5.0, 2.0)
    # The networks' forward and backward passes under bfloat16 autocast (weights, optimiser state,
    # losses and log-densities stay float32): about 1.5x on the update on a CPU with AMX.
    # None: where the hardware has fast bf16 matmuls (fast_bf16).
    bf16: bool | None = False
    fused_adam: bool = False  # torch's fused Adam kernel (one call per optimiser step)


class Batch(NamedTuple):
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor  # [B, 1]
    next_obs: torch.Tensor
    not_done: torch.Tensor  # [B, 1]; 0 only where the episode truly terminated
    # [B, 1] added to the reward in the critic's target only, never seen by the actor (RUNE's
    # exploration bonus, trainer/rune.py); None: no bonus
    critic_bonus: torch.Tensor | None = None


def squashed_gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log pi(a|s) of actions a = tanh(u), u ~ N(mean, std), summed over action dims.

    Uses the change of variables log p(a) = log N(u) - sum log(1 - tanh(u)^2), with the
    stable form log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).
    """
    eps = 1e-6
    return _log_prob_of_pre_tanh(mean, log_std, torch.atanh(actions.clamp(-1 + eps, 1 - eps)))


def _log_prob_of_pre_tanh(mean: torch.Tensor, log_std: torch.Tensor, pre_tanh: torch.Tensor) -> torch.Tensor:
    gaussian = -0.5 * ((pre_tanh - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    correction = 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return (gaussian - correction).sum(-1)


class Actor(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, hidden_dim: int, hidden_depth: int, log_std_bounds) -> None:
        super().__init__()
        self.trunk = mlp(obs_dim, 2 * action_dim, hidden_dim, hidden_depth)
        self.log_std_bounds = log_std_bounds
        self.apply(orthogonal_init)

    def distribution_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.params_of(self.trunk(obs).float())  # float32 heads after a bf16 trunk

    def params_of(self, trunk_out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = trunk_out.chunk(2, dim=-1)
        low, high = self.log_std_bounds
        log_std = low + 0.5 * (high - low) * (torch.tanh(log_std) + 1)
        return mean, log_std

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A reparameterised action, its log-probability [B, 1], and the deterministic action."""
        mean, log_std = self.distribution_params(obs)
        pre_tanh = mean + log_std.exp() * torch.randn_like(mean)
        log_prob = _log_prob_of_pre_tanh(mean, log_std, pre_tanh).unsqueeze(-1)
        return torch.tanh(pre_tanh), log_prob, torch.tanh(mean)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean, log_std = self.distribution_params(obs)
        return squashed_gaussian_log_prob(mean, log_std, actions)


def fast_bf16(device: torch.device) -> bool:
    """Whether bf16 matmuls are native on `device` (AVX-512 BF16 / AMX on a CPU)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return device.type == "cpu" and torch.ops.mkldnn._is_mkldnn_bf16_supported()


class SAC:
    def __init__(self, obs_dim: int, action_dim: int, config: SACConfig, device: torch.device) -> None:
        self.config = config
        self.device = device
        self.bf16 = fast_bf16(device) if config.bf16 is None else config.bf16
        self.action_dim = action_dim
        self.actor = Actor(obs_dim, action_dim, config.hidden_dim, config.hidden_depth, config.log_std_bounds).to(
            device
        )
        self.critic = self._make_critic(obs_dim, action_dim).to(device)
        self.critic_target = copy.deepcopy(self.critic)
        self.log_alpha = torch.tensor(math.log(config.init_temperature), device=device, requires_grad=True)
        self.target_entropy = -float(action_dim)
        self.actor_optimizer = self._adam(self.actor.parameters(), config.actor_lr)
        self.critic_optimizer = self._adam(self.critic.parameters(), config.critic_lr)
        self.alpha_optimizer = self._adam([self.log_alpha], config.alpha_lr)
        self.num_updates = 0
        self._obs_dim = obs_dim

    def _make_critic(self, obs_dim: int, action_dim: int) -> EnsembleMLP:
        critic = EnsembleMLP(2, obs_dim + action_dim, 1, self.config.hidden_dim, self.config.hidden_depth)
        critic.apply(orthogonal_init)
        return critic

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def reset_critic(self) -> None:
        """PEBBLE re-initialises the critics (not the actor) when pre-training ends."""
        self.critic = self._make_critic(self._obs_dim, self.action_dim).to(self.device)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_optimizer = self._adam(self.critic.parameters(), self.config.critic_lr)

    def _adam(self, params, lr: float) -> torch.optim.Adam:
        return torch.optim.Adam(params, lr=lr, fused=True if self.config.fused_adam else None)

    def _autocast(self):
        """bf16 autocast of the networks' passes where configured (a no-op otherwise)."""
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.bf16)

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False, generator: torch.Generator | None = None):
        return self.act_with_pre_tanh(obs, deterministic, generator)[0]

    @torch.no_grad()
    def act_with_pre_tanh(
        self, obs, deterministic: bool = False, generator: torch.Generator | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """An action a = tanh(u) and its pre-tanh sample u (the mean, when deterministic);
        `generator`: draw the noise from it, leaving torch's global stream (the run's) untouched."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        mean, log_std = self.actor.distribution_params(obs_t)
        # drawn either way, as Actor.sample does: one stream of draws
        noise = (
            torch.randn_like(mean)
            if generator is None
            else torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        )
        pre_tanh = mean if deterministic else mean + log_std.exp() * noise
        return torch.tanh(pre_tanh)[0].cpu().numpy(), pre_tanh[0].cpu().numpy()

    @torch.no_grad()
    def policy_log_prob(
        self, obs: np.ndarray, actions: np.ndarray, chunk: int = 65_536, bf16: bool = False, pre_tanh: bool = False
    ) -> np.ndarray:
        """log pi(a|s) of stored (squashed) actions under the current policy, for DUO's O(tau);
        with `pre_tanh`, `actions` are the pre-tanh samples u of a = tanh(u), which is exact also
        where tanh saturates (atanh of a clamped action is not).

        `bf16` runs the actor's MLP under bfloat16 autocast (about twice as fast on a CPU with
        AMX) and the log-density itself in float32; per-trajectory means keep their order
        (checked in the tests)."""
        out = np.empty(len(obs), dtype=np.float64)
        density = _log_prob_of_pre_tanh if pre_tanh else squashed_gaussian_log_prob
        for start in range(0, len(obs), chunk):
            o = torch.as_tensor(obs[start : start + chunk], dtype=torch.float32, device=self.device)
            a = torch.as_tensor(actions[start : start + chunk], dtype=torch.float32, device=self.device)
            with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=bf16):
                trunk_out = self.actor.trunk(o)
            mean, log_std = self.actor.params_of(trunk_out.float())
            out[start : start + chunk] = density(mean, log_std, a).double().cpu().numpy()
        return out

    def q_values(self, obs: torch.Tensor, actions: torch.Tensor, critic: nn.Module | None = None) -> torch.Tensor:
        with self._autocast():
            return (critic or self.critic)(torch.cat([obs, actions], dim=-1)).float()  # [2, B, 1]

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One gradient step of the critics, the actor and the temperature.

        Returns the losses, alpha and the entropy as 0-d tensors, detached: reading them (float())
        is left to whoever logs them, so the step itself converts nothing to Python numbers."""
        config = self.config
        with torch.no_grad():
            with self._autocast():
                next_action, next_log_prob, _ = self.actor.sample(batch.next_obs)
            target_q = self.q_values(batch.next_obs, next_action, self.critic_target).min(0).values
            target_v = target_q - self.alpha * next_log_prob
            rewards = batch.rewards if batch.critic_bonus is None else batch.rewards + batch.critic_bonus
            target = rewards + batch.not_done * config.discount * target_v
        current_q = self.q_values(batch.obs, batch.actions)
        critic_loss = F.mse_loss(current_q, target.unsqueeze(0).expand_as(current_q)) * 2  # sum of the twins' MSEs
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        metrics = {"critic_loss": critic_loss.detach()}

        if self.num_updates % config.actor_update_every == 0:
            with self._autocast():
                action, log_prob, _ = self.actor.sample(batch.obs)
            for p in self.critic.parameters():
                p.requires_grad_(False)
            actor_q = self.q_values(batch.obs, action).min(0).values
            for p in self.critic.parameters():
                p.requires_grad_(True)
            actor_loss = (self.alpha.detach() * log_prob - actor_q).mean()
            alpha_loss = (self.alpha * (-log_prob - self.target_entropy).detach()).mean()
            # one backward pass for both: neither loss reaches the other's parameters (alpha is
            # detached in the actor's, log pi in alpha's), so each gets exactly its own gradient
            self.actor_optimizer.zero_grad(set_to_none=True)
            self.alpha_optimizer.zero_grad(set_to_none=True)
            (actor_loss + alpha_loss).backward()
            self.actor_optimizer.step()
            self.alpha_optimizer.step()
            metrics |= {
                "actor_loss": actor_loss.detach(),
                "alpha": self.alpha.detach(),
                "entropy": -log_prob.detach().mean(),
            }

        if self.num_updates % config.target_update_every == 0:
            soft_update(self.critic_target, self.critic, config.tau)
        self.num_updates += 1
        return metrics

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "alpha_optimizer": self.alpha_optimizer.state_dict(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        self.num_updates = state["num_updates"]


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source (Polyak averaging), one fused call for all tensors."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)
