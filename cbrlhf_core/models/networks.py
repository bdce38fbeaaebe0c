"""Networks: plain MLPs, ensembles evaluated as one batched matmul, and r_phi / c_psi models."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), nn.ReLU()]
        in_dim = h
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """E independent linear layers applied with one batched matmul: x (E, B, in) -> (E, B, out).

    Fusing the members (the twin reward critics and the cost critic, or a reward ensemble) into
    one baddbmm replaces E small matmuls and E Python-level calls by one."""

    def __init__(self, members: int, in_dim: int, out_dim: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    def __init__(self, members: int, in_dim: int, hidden: tuple[int, ...], out_dim: int):
        super().__init__()
        self.members = members
        dims = (in_dim, *hidden, out_dim)
        self.layers = nn.ModuleList(
            EnsembleLinear(members, a, b) for a, b in zip(dims[:-1], dims[1:])
        )

    def forward(self, x: Tensor) -> Tensor:
        """x (B, in) is shared by all members; x (E, B, in) gives each member its own input."""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)
        for layer in self.layers[:-1]:
            x = torch.relu(layer(x))
        return self.layers[-1](x)


class StateActionModel(nn.Module):
    """A learned per-step reward r_phi(s, a) or cost c_psi(s, a), optionally an ensemble.

    forward() is the ensemble mean; inputs may have any leading shape (..., obs_dim)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256),
                 ensemble: int = 1, output: str = "tanh"):
        super().__init__()
        if output not in ("tanh", "linear"):
            raise ValueError(f"output must be 'tanh' or 'linear', got {output!r}")
        self.obs_dim, self.act_dim, self.output = obs_dim, act_dim, output
        self.net = EnsembleMLP(ensemble, obs_dim + act_dim, hidden, 1)
        # observations are standardised before the first layer (MuJoCo's mix velocities of
        # +-20 with angles of +-1); the statistics are the trainer's to set, and saved
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    @torch.no_grad()
    def set_normalization(self, mean: Tensor, std: Tensor, floor: float = 1e-2) -> None:
        self.obs_mean.copy_(mean)
        self.obs_std.copy_(std.clamp(min=floor))

    def members(self, obs: Tensor, act: Tensor) -> Tensor:
        lead = obs.shape[:-1]
        obs = (obs - self.obs_mean) / self.obs_std
        x = torch.cat([obs, act], dim=-1).reshape(-1, self.obs_dim + self.act_dim)
        out = self.net(x).squeeze(-1)
        if self.output == "tanh":
            out = torch.tanh(out)
        return out.reshape(self.net.members, *lead)

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        return self.members(obs, act).mean(0)
