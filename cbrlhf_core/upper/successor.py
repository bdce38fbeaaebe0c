"""A learned successor-gradient critic: the score terms of grad F for a model's last layer.

For a soft-optimal policy, grad_theta log pi(a|s) = (1/alpha)(M(s,a) - E_{a'~pi} M(s,a')) with
M(s,a) = dQ(s,a)/dtheta, which satisfies a Bellman equation whose "reward" is
grad_theta r_theta(s,a) (algorithm.md section 4):

    M(s,a) = g(s,a) + gamma (1 - done) E_{s', a'~pi}[M(s', a')],   g = grad_theta r_theta.

`SuccessorCritic` learns M like a critic, off-policy from the replay buffer alongside SAC's
critics (next actions from the current actor, a Polyak-averaged target network), for theta =
the parameters of the model's *last layer* (its output weights and bias, every ensemble
member). There g(s,a) is the last hidden layer's features times the output's derivative, so M
is the successor features of those features: the last layer's score terms are exact up to the
critic's fit. The other layers get only the direct term of grad F (and the path through
lambda*). `score_sums` gives, per clip, sum_h (M(s_h,a_h) - E_{a'} M(s_h,a')) with E_{a'} from
sampled actions, as `LagrangianSAC.cost_advantage` does for A_c.

Heads (upper.successor_head): "full" learns M; "next" learns U(s,a) = (1 - done) E[M(s',a')]
with M = g + gamma U, so the first step of M - E M is exact; "dueling" learns the same U as
V(s) + A(s,a) - E_{a'~pi} A(s,a'), two networks, so that the action's effect, the only part
the score terms read, is not a small difference between two large outputs of one network.

M lags the model it describes: it is fitted during the inner loop to the model of the previous
upper update, and the iteration's upper steps use it while they move the model.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from cbrlhf_core.data.replay import SACBatch
from cbrlhf_core.models.networks import StateActionModel, mlp


def last_layer_gradient(model: StateActionModel, obs: Tensor, act: Tensor) -> Tensor:
    """d model(s,a) / d (last layer's weight, bias), per row: (..., members * (hidden + 1)),
    laid out as the parameters are flattened (weight (members, hidden, 1), then bias
    (members, 1, 1)). The model's value is the members' mean, so each member's part carries
    1/members."""
    lead = obs.shape[:-1]
    x = model.net.hidden(model.inputs(obs, act).reshape(-1, model.obs_dim + model.act_dim))
    out = model.net.layers[-1](x).squeeze(-1)  # (members, B)
    slope = (1 - torch.tanh(out) ** 2) if model.output == "tanh" else torch.ones_like(out)
    slope = slope / model.ensemble
    weight = (x * slope.unsqueeze(-1)).permute(1, 0, 2).reshape(x.shape[1], -1)  # (B, E*hidden)
    bias = slope.t()  # (B, E)
    return torch.cat([weight, bias], dim=-1).reshape(*lead, -1)


def last_layer_params(model: StateActionModel) -> list[nn.Parameter]:
    layer = model.net.layers[-1]
    return [layer.weight, layer.bias]


CENTRING_ACTIONS = 4
"""Actions sampled from the policy for the dueling head's E_{a'} A(s, a') in each TD step."""


class DuelingNet(nn.Module):
    """V(s) + A(s, a) on the model's standardised inputs; the centring is the critic's."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], dim: int):
        super().__init__()
        self.obs_dim = obs_dim
        self.state = mlp(obs_dim, hidden, dim)
        self.action = mlp(obs_dim + act_dim, hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.state(x[..., :self.obs_dim]) + self.action(x)


class SuccessorCritic:
    """M(s, a) for the last layer of `model`, TD-learned from replay minibatches.

    `head="next"` learns only what the model cannot give in closed form: U(s, a) =
    (1 - done) E[M(s', a')], with M = g + gamma U. The fixed point is the same; the centred
    part M(s,a) - E M(s,a') then has its first step, g(s,a) - E g(s,a'), exact. `head="dueling"`
    learns that U as V(s) + A(s,a) - E_{a'} A(s,a'), whose TD target needs no next action for
    U: E_{a'} U(s',a') is V(s'). `head="full"` learns M itself (ExperimentConfig.validate checks
    the name)."""

    def __init__(self, model: StateActionModel, actor: nn.Module, gamma: float,
                 hidden: tuple[int, ...], lr: float, tau: float, device: torch.device,
                 head: str = "full", next_actions: int = 1):
        self.model, self.actor, self.gamma, self.tau, self.head = model, actor, gamma, tau, head
        self.next_actions = next_actions  # E_{a'~pi} of the TD target over this many samples
        self.dim = sum(p.numel() for p in last_layer_params(model))
        self.net = (DuelingNet(model.obs_dim, model.act_dim, hidden, self.dim) if head == "dueling"
                    else mlp(model.obs_dim + model.act_dim, hidden, self.dim)).to(device)
        self.target = copy.deepcopy(self.net).requires_grad_(False)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.last_loss = float("nan")

    def _net(self, net: nn.Module, obs: Tensor, act: Tensor) -> Tensor:
        # the model's own standardisation, so the critic sees the inputs r_theta sees
        return net(self.model.inputs(obs, act))

    def _m(self, net: nn.Module, obs: Tensor, act: Tensor) -> Tensor:
        """M(s, a) from a network of this critic's head; for "dueling", M + gamma E_{a'} A(s,a'),
        off by a function of s alone, which every centred difference cancels."""
        out = self._net(net, obs, act)
        if self.head in ("next", "dueling"):
            out = last_layer_gradient(self.model, obs, act) + self.gamma * out
        return out

    def _policy_actions(self, obs: Tensor, k: int) -> Tensor:
        """k actions of the policy per row: (k, B, act_dim)."""
        a, _ = self.actor.sample(obs.repeat(k, 1))
        return a.view(k, obs.shape[0], -1)

    def _mean_advantage(self, net: DuelingNet, obs: Tensor, actions: Tensor) -> Tensor:
        """mean_k A(s, actions[k]) per row."""
        k, n = actions.shape[:2]
        x = self.model.inputs(obs.repeat(k, 1), actions.reshape(k * n, -1))
        return net.action(x).view(k, n, -1).mean(0)

    def _state_value(self, net: DuelingNet, obs: Tensor) -> Tensor:
        """V(s) of the dueling head, on the model's standardised observations."""
        x = self.model.inputs(obs, obs.new_zeros(obs.shape[0], self.model.act_dim))
        return net.state(x[..., :self.model.obs_dim])

    @torch.no_grad()
    def value(self, obs: Tensor, act: Tensor) -> Tensor:
        """The learned M(s, a), (B, dim) (for "dueling", centred with sampled actions)."""
        m = self._m(self.net, obs, act)
        if self.head == "dueling":
            m = m - self.gamma * self._mean_advantage(
                self.net, obs, self._policy_actions(obs, CENTRING_ACTIONS))
        return m

    @torch.no_grad()
    def centred(self, obs: Tensor, act: Tensor, pi_actions: Tensor) -> Tensor:
        """M(s, a) - mean_k M(s, pi_actions[k]) per row: obs, act (B, .), pi_actions (K, B, .)."""
        k, n = pi_actions.shape[:2]
        m_pi = self._m(self.net, obs.repeat(k, 1), pi_actions.reshape(k * n, -1))
        return self._m(self.net, obs, act) - m_pi.view(k, n, -1).mean(0)

    def update(self, batch: SACBatch) -> None:
        """One TD step on a replay minibatch."""
        with torch.no_grad():
            n, k = batch.next_obs.shape[0], self.next_actions
            next_obs = batch.next_obs if k == 1 else batch.next_obs.repeat(k, 1)
            next_act, _ = self.actor.sample(next_obs)
            if self.head == "dueling":  # E_{a'} U(s', a') = V(s'): only g needs next actions
                next_g = last_layer_gradient(self.model, next_obs, next_act).view(k, n, -1).mean(0)
                next_m = next_g + self.gamma * self._state_value(self.target, batch.next_obs)
            else:
                next_m = self._m(self.target, next_obs, next_act)
                if k > 1:  # the mean over the sampled next actions
                    next_m = next_m.view(k, n, -1).mean(0)
            next_m = (1 - batch.done).unsqueeze(-1) * next_m
            target = (next_m if self.head in ("next", "dueling") else
                      last_layer_gradient(self.model, batch.obs, batch.act) + self.gamma * next_m)
            if self.head == "dueling":
                centring = self._policy_actions(batch.obs, CENTRING_ACTIONS)
        prediction = self._net(self.net, batch.obs, batch.act)
        if self.head == "dueling":
            prediction = prediction - self._mean_advantage(self.net, batch.obs, centring)
        loss = (prediction - target).pow(2).sum(-1).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            for p, tp in zip(self.net.parameters(), self.target.parameters()):
                tp.lerp_(p, self.tau)
        self.last_loss = float(loss.detach())

    @torch.no_grad()
    def score_sums(self, obs: Tensor, act: Tensor, step: Tensor | None, samples: int) -> Tensor:
        """sum_h (M(s_h, a_h) - E_{a'~pi} M(s_h, a')) per clip: obs (N, T, .) -> (N, dim);
        padded steps (step mask 0) add nothing."""
        n, t = obs.shape[:2]
        flat_o = obs.reshape(n * t, -1)
        centred = self.centred(flat_o, act.reshape(n * t, -1),
                               self._policy_actions(flat_o, samples)).view(n, t, -1)
        if step is not None:
            centred = centred * step.unsqueeze(-1)
        return centred.sum(1)

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "target": self.target.state_dict(),
                "opt": self.opt.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.target.load_state_dict(state["target"])
        self.opt.load_state_dict(state["opt"])


def successor_score_sums(critics: dict[str, SuccessorCritic], fresh, samples: int
                         ) -> dict[str, Tensor]:
    """The fresh pairs' score sums from the critics ("reward" -> score_r*, "cost" -> score_c*)."""
    out = {}
    for name, critic in critics.items():
        part = "r" if name == "reward" else "c"
        out[f"score_{part}0"] = critic.score_sums(fresh.obs0, fresh.act0, fresh.step0, samples)
        out[f"score_{part}1"] = critic.score_sums(fresh.obs1, fresh.act1, fresh.step1, samples)
    return out
