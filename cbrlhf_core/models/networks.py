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
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(members, 1, out_dim))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.weight.shape[1])  # nn.Linear's default, per member
        self.weight.uniform_(-bound, bound)
        self.bias.uniform_(-bound, bound)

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

    def hidden(self, x: Tensor) -> Tensor:
        """The last hidden layer's features (E, B, hidden); x as for forward()."""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)
        for layer in self.layers[:-1]:
            x = torch.relu(layer(x))
        return x

    def forward(self, x: Tensor) -> Tensor:
        """x (B, in) is shared by all members; x (E, B, in) gives each member its own input."""
        return self.layers[-1](self.hidden(x))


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

    @property
    def ensemble(self) -> int:
        return self.net.members

    def _output(self, x: Tensor) -> Tensor:
        out = self.net(x).squeeze(-1)
        return torch.tanh(out) if self.output == "tanh" else out

    def inputs(self, obs: Tensor, act: Tensor) -> Tensor:
        """The network's input: standardised observations beside the actions."""
        return torch.cat([(obs - self.obs_mean) / self.obs_std, act], dim=-1)

    def members(self, obs: Tensor, act: Tensor) -> Tensor:
        """Every member on the same inputs: (..., dim) -> (members, ...)."""
        lead = obs.shape[:-1]
        x = self.inputs(obs, act).reshape(-1, self.obs_dim + self.act_dim)
        return self._output(x).reshape(self.ensemble, *lead)

    def each_member(self, obs: Tensor, act: Tensor) -> Tensor:
        """Member j on inputs [j] only: (members, ..., dim) -> (members, ...); how each member
        fits its own minibatch in one batched matmul."""
        if obs.shape[0] != self.ensemble:
            raise ValueError(f"each_member needs a leading dimension of {self.ensemble} "
                             f"(one slice per member), got shape {tuple(obs.shape)}")
        lead = obs.shape[:-1]
        x = self.inputs(obs, act).reshape(self.ensemble, -1, self.obs_dim + self.act_dim)
        return self._output(x).reshape(lead)

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        return self.members(obs, act).mean(0)
