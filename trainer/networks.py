"""Networks shared by SAC and the reward model.

`EnsembleMLP` evaluates E independent MLPs in one batched matmul per layer (weights of shape
[E, in, out]). SAC's twin critics are an ensemble of 2, the reward model an ensemble of 3:
one call instead of E, which matters on a CPU.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class EnsembleLinear(nn.Module):
    def __init__(self, ensemble_size: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Linear's default initialisation, member by member
        bound = 1.0 / math.sqrt(self.weight.shape[1])
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [E, N, in] (or [N, in], shared by every member) -> [E, N, out]
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.weight.shape[0], -1, -1)
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        out_features: int,
        hidden_dim: int,
        hidden_depth: int,
        activation: type[nn.Module] = nn.ReLU,
        output_activation: nn.Module | None = None,
    ) -> None:
        super().__init__()
        dims = [in_features] + [hidden_dim] * hidden_depth
        layers: list[nn.Module] = []
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            layers += [EnsembleLinear(ensemble_size, d_in, d_out), activation(inplace=True)]  # no extra tensor
        layers.append(EnsembleLinear(ensemble_size, dims[-1], out_features))
        if output_activation is not None:
            layers.append(output_activation)
        self.net = nn.Sequential(*layers)
        self.ensemble_size = ensemble_size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def mlp(in_features: int, out_features: int, hidden_dim: int, hidden_depth: int) -> nn.Sequential:
    dims = [in_features] + [hidden_dim] * hidden_depth
    layers: list[nn.Module] = []
    for d_in, d_out in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(d_in, d_out), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(dims[-1], out_features))
    return nn.Sequential(*layers)


def orthogonal_init(module: nn.Module) -> None:
    """BPref's initialisation for SAC: orthogonal weights, zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, EnsembleLinear):
        ensemble_size, in_features, out_features = module.weight.shape
        with torch.no_grad():
            for i in range(ensemble_size):  # each member as an nn.Linear weight [out, in]
                module.weight[i].copy_(nn.init.orthogonal_(torch.empty(out_features, in_features)).T)
            module.bias.zero_()
