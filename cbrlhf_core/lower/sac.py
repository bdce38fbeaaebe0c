"""Lower level: Lagrangian soft actor-critic (algorithm.md section 3).

SAC on the learned reward r_phi - lambda * c_psi, kept as two critics: soft reward critics
Q_r1, Q_r2 (clipped double Q) and a cost critic Q_c (no entropy term), so that the actor
maximises min(Q_r1, Q_r2) - lambda * Q_c and lambda can move without relearning a critic. The
three critics are one fused ensemble network (one batched matmul per layer).

lambda takes projected dual steps lambda <- clip(lambda + omega * J_c_hat, 0, lambda_max)
(Algorithm 1 line 5, with dG/dlambda = -J_c by Danskin); the trainer measures J_c_hat
(`LagrangeConfig.estimator`). Defaults are the paper's (appendix A.10) except where config.py
says otherwise.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch import Tensor, nn

from cbrlhf_core.config import LagrangeConfig, SACConfig
from cbrlhf_core.data.replay import SACBatch
from cbrlhf_core.lower.dual import make_dual
from cbrlhf_core.models.networks import EnsembleMLP, mlp

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
REWARD_1, REWARD_2, COST = 0, 1, 2


class Adam:
    """torch.optim.Adam's update (no weight decay, no amsgrad) as one fused kernel call.

    torch.optim's step spends more time in Python than in arithmetic for a few small tensors
    (460 us against 206 us per critic step on one core); SAC steps three optimizers per env
    step. The moments and the step count are plain tensors, saved by state_dict()."""

    def __init__(self, params, lr: float, betas: tuple[float, float], eps: float = 1e-8):
        self.params = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        device = self.params[0].device
        # one step counter shared by all tensors (the fused kernel takes one per tensor)
        self.step_count = torch.zeros((), dtype=torch.float32, device=device)
        self._fused = hasattr(torch, "_fused_adam_")
        if not self._fused:  # builds without the fused kernel: the same math through torch.optim
            self._fallback = torch.optim.Adam(self.params, lr=lr, betas=betas, eps=eps)

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step from the parameters' .grad."""
        if not self._fused:
            self._fallback.step()
            return
        self.step_count += 1
        torch._fused_adam_(self.params, [p.grad for p in self.params], self.exp_avg,
                           self.exp_avg_sq, [], [self.step_count] * len(self.params),
                           lr=self.lr, beta1=self.betas[0], beta2=self.betas[1],
                           weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False)

    @torch.no_grad()
    def reset(self) -> None:
        """Forget the moments and the step count (as a new optimizer would)."""
        if not self._fused:
            self._fallback = torch.optim.Adam(self.params, lr=self.lr, betas=self.betas,
                                              eps=self.eps)
            return
        self.step_count.zero_()
        for t in self.exp_avg + self.exp_avg_sq:
            t.zero_()

    def state_dict(self) -> dict:
        if not self._fused:
            return {"torch_optim": self._fallback.state_dict()}
        return {"step": int(self.step_count), "exp_avg": [t.clone() for t in self.exp_avg],
                "exp_avg_sq": [t.clone() for t in self.exp_avg_sq]}

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        if not self._fused:
            self._fallback.load_state_dict(state["torch_optim"])
            return
        self.step_count.fill_(state["step"])
        for dst, src in zip(self.exp_avg + self.exp_avg_sq, state["exp_avg"] + state["exp_avg_sq"]):
            dst.copy_(src)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...],
                 action_low: np.ndarray, action_high: np.ndarray):
        super().__init__()
        self.net = mlp(obs_dim, hidden, 2 * act_dim)
        low, high = torch.as_tensor(action_low, dtype=torch.float32), torch.as_tensor(
            action_high, dtype=torch.float32)
        self.register_buffer("scale", (high - low) / 2)
        self.register_buffer("offset", (high + low) / 2)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        return self._heads(self.net(obs))

    @staticmethod
    def _heads(out: Tensor) -> tuple[Tensor, Tensor]:
        """(mean, log_std) from the network's output, log_std squashed into its range."""
        mean, log_std = out.chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        return mean, log_std

    def sample(self, obs: Tensor, generator: torch.Generator | None = None
               ) -> tuple[Tensor, Tensor]:
        """A reparameterised action and its log-probability (with the tanh correction)."""
        mean, log_std = self(obs)
        noise = (torch.randn_like(mean) if generator is None else
                 torch.randn(mean.shape, generator=generator, device=mean.device))
        pre = mean + noise * log_std.exp()
        squashed = torch.tanh(pre)
        log_prob = (-0.5 * noise.pow(2) - log_std - _HALF_LOG_2PI
                    - torch.log(self.scale * (1 - squashed.pow(2)) + 1e-6)).sum(-1)
        return squashed * self.scale + self.offset, log_prob

    def deterministic(self, obs: Tensor) -> Tensor:
        mean, _ = self(obs)
        return torch.tanh(mean) * self.scale + self.offset

    @torch.no_grad()
    def act_rows(self, obs: Tensor, noise: Tensor | None = None) -> Tensor:
        """Actions for many states at once, each row computed exactly as it would be alone:
        one matrix-vector product per row, because a batched product may sum in another order
        and a simulator amplifies the last bit, so a clip would depend on its neighbours.
        `noise` (N, act_dim) gives the sampled action mean + noise * std; None the mean."""
        n = obs.shape[0]
        x = obs.unsqueeze(1)
        linears = [m for m in self.net if isinstance(m, nn.Linear)]
        for i, lin in enumerate(linears):
            x = torch.baddbmm(lin.bias.view(1, 1, -1).expand(n, 1, -1), x,
                              lin.weight.t().unsqueeze(0).expand(n, -1, -1))
            if i < len(linears) - 1:
                x = x.relu_()
        mean, log_std = self._heads(x.squeeze(1))
        if noise is not None:
            mean = mean + noise * log_std.exp()
        return torch.tanh(mean) * self.scale + self.offset


class LagrangianSAC:
    """SAC on r - lambda * c with twin soft reward critics and a cost critic (one fused
    ensemble), a learned temperature and the dual variable lambda.

    Args:
        obs_dim, act_dim: sizes of the task's observation and action vectors.
        cfg: networks, optimiser and SAC settings (`SACConfig`).
        lagrange: the dual step's settings (`LagrangeConfig`); lambda starts at `init`.
        action_low, action_high: the action box the tanh-squashed policy is scaled to.
        device: where the networks live.
        cost_critic: learn Q_c; without it (algorithms with no constraint, where lambda stays
            0) the ensemble holds the two reward critics only, a third less critic work.

    `update(batch)` is one gradient step of critics, actor and temperature; its gradients are
    written by hand for speed, and `tests/core/sac_reference.py` is the same update in plain
    autograd -- read that one, the test checks they agree. `dual_update(j_c)` is the projected
    dual step.
    """

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig, lagrange: LagrangeConfig,
                 action_low: np.ndarray, action_high: np.ndarray,
                 device: torch.device | str = "cpu", cost_critic: bool = True):
        self.cfg, self.lagrange, self.device = cfg, lagrange, torch.device(device)
        if cfg.flush_denormal:
            torch.set_flush_denormal(True)  # process-wide; a no-op where unsupported
        self.actor = Actor(obs_dim, act_dim, cfg.hidden, action_low, action_high).to(self.device)
        # members: Q_r1, Q_r2 (soft reward critics) and the cost critics Q_c, fused
        self.cost_critics = lagrange.cost_critics if cost_critic else 0
        members = COST + self.cost_critics
        self.critic = EnsembleMLP(members, obs_dim + act_dim, cfg.hidden, 1).to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_temperature), device=self.device,
                                      requires_grad=cfg.learn_temperature)
        self.target_entropy = -float(act_dim)
        self.actor_opt = Adam(self.actor.parameters(), cfg.lr, cfg.betas)
        self.critic_opt = Adam(self.critic.parameters(), cfg.lr, cfg.betas)
        self.alpha_opt = Adam([self.log_alpha], cfg.lr, cfg.betas)
        self.lam = float(lagrange.init)
        self.dual = make_dual(lagrange)
        self.lambda_capped = False
        self.updates = 0
        self.metrics: dict[str, Tensor] = {}
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())

    @torch.no_grad()
    def reset_critics(self) -> None:
        """Fresh critics (reward and cost), targets equal to them, and fresh critic moments;
        in place, so the optimizer and the cached parameter lists stay valid."""
        for layer in self.critic.layers:
            layer.reset_parameters()
        for dst, src in zip(self._target_params, self._critic_params):
            dst.copy_(src)
        self.critic_opt.reset()

    @property
    def has_cost_critic(self) -> bool:
        return self.critic.members > COST

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def q_values(self, net: nn.Module, obs: Tensor, act: Tensor) -> Tensor:
        return net(torch.cat([obs, act], dim=-1)).squeeze(-1)  # (3, B)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """The policy's action for one state (obs_dim,) or a few (N, obs_dim)."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        rows = o.reshape(-1, o.shape[-1])
        noise = None if deterministic else torch.randn(
            rows.shape[0], self.actor.scale.shape[0], device=self.device)
        a = self.actor.act_rows(rows, noise).cpu().numpy()
        return a[0] if o.dim() == 1 else a

    @torch.no_grad()
    def update(self, batch: SACBatch) -> None:
        """One gradient step of the critics, the actor and the temperature.

        The gradients are written out by hand (`_fused` below) rather than taken by autograd:
        the math is that of the textbook update (tests/core/sac_reference.py checks one step
        against it), but on a CPU the graph bookkeeping and the actor loss's unneeded
        gradients of the critic weights cost as much as the matrix products themselves."""
        cfg = self.cfg
        alpha = self.log_alpha.exp()
        n = batch.obs.shape[0]
        # One actor pass for both halves: next states (for the targets) and states (for the
        # actor loss). Noise is drawn in the textbook order, next states first.
        noise = torch.cat([torch.randn_like(batch.act), torch.randn_like(batch.act)])
        pi = _ActorPass(self.actor, torch.cat([batch.next_obs, batch.obs]), noise)
        next_act, next_logp = pi.action[:n], pi.log_prob[:n]

        tq = _ensemble_forward(self.critic_target, torch.cat([batch.next_obs, next_act], -1))[-1]
        tq = tq.squeeze(-1)
        not_done = 1.0 - batch.done
        soft_v = torch.minimum(tq[REWARD_1], tq[REWARD_2]) - alpha * next_logp
        y_r = batch.rew + cfg.gamma * not_done * soft_v
        if self.has_cost_critic:
            # each cost critic on its own target (an ensemble of independent estimates, whose
            # spread the UCB reads); no entropy term
            y_c = batch.cost + cfg.gamma * not_done * tq[COST:]
            target = torch.cat([torch.stack([y_r, y_r]), y_c])
        else:
            target = torch.stack([y_r, y_r])

        # critic: 0.5 * sum_e mean_b (Q_e - y_e)^2
        acts = _ensemble_forward(self.critic, torch.cat([batch.obs, batch.act], -1))
        err = acts[-1].squeeze(-1) - target
        critic_loss = err.pow(2).sum() * (0.5 / n)
        _ensemble_backward(self.critic, acts, err.unsqueeze(-1).mul_(1.0 / n), weights=True)
        self.critic_opt.step()

        # actor: mean(alpha * log pi - (min(Q_r1, Q_r2) - lambda * Q_c)), critics just updated
        act, logp = pi.action[n:], pi.log_prob[n:]
        acts = _ensemble_forward(self.critic, torch.cat([batch.obs, act], -1))
        qa = acts[-1].squeeze(-1)
        q_lagrangian = torch.minimum(qa[REWARD_1], qa[REWARD_2])
        if self.has_cost_critic:
            q_lagrangian = q_lagrangian - self.lam * cost_bound(qa[COST:], self.lagrange.cost_ucb)
        actor_loss = (alpha * logp - q_lagrangian).mean()
        g_q = torch.empty_like(qa)
        # d min(a, b): to the smaller one, half to each on a tie (as torch.minimum's backward)
        tie = 0.5 * (qa[REWARD_1] == qa[REWARD_2])
        g_q[REWARD_1] = -((qa[REWARD_1] < qa[REWARD_2]) + tie) / n
        g_q[REWARD_2] = -((qa[REWARD_2] < qa[REWARD_1]) + tie) / n
        if self.has_cost_critic:
            g_q[COST:] = cost_bound_grad(qa[COST:], self.lagrange.cost_ucb) * (self.lam / n)
        g_in = _ensemble_backward(self.critic, acts, g_q.unsqueeze(-1), weights=False)
        g_act = g_in[:, batch.obs.shape[1]:]
        pi.backward(g_act, alpha / n, rows=slice(n, None))
        self.actor_opt.step()

        if cfg.learn_temperature:
            self.log_alpha.grad = -(logp + self.target_entropy).mean()
            self.alpha_opt.step()

        self.updates += 1
        if self.updates % cfg.target_update_every == 0:
            torch._foreach_lerp_(self._target_params, self._critic_params, cfg.tau)
        self.metrics = {"train/critic_loss": critic_loss, "train/actor_loss": actor_loss,
                        "train/entropy": -logp.mean()}

    @torch.no_grad()
    def cost_value(self, obs: Tensor, samples: int = 4) -> Tensor:
        """V_c(s) = E_{a~pi} Q_c(s, a), by sampling actions, of the bound the actor reads
        (`cost_bound`: with `lagrange.cost_ucb` > 0 the conservative one, as CAL's dual)."""
        self._need_cost_critic()
        o = obs.repeat(samples, 1)
        a, _ = self.actor.sample(o)
        q = cost_bound(self.q_values(self.critic, o, a)[COST:], self.lagrange.cost_ucb)
        return q.view(samples, -1).mean(0)

    def _need_cost_critic(self) -> None:
        if not self.has_cost_critic:
            raise ValueError("this SAC has no cost critic (cost_critic=False): nothing to read "
                             "Q_c from")

    def dual_update(self, j_c: float) -> None:
        """One step of lambda on the per-step cost measure J_c_hat, by the strategy of
        `lagrange.kind` (lower/dual.py), projected onto [0, lambda_max]; the default is
        Algorithm 1's lambda <- clip(lambda + omega * J_c_hat, 0, lambda_max), a projected step
        on the dual, dG/dlambda = -J_c(pi) (Danskin)."""
        lam = self.dual.step(self.lam, j_c)
        self.lambda_capped = lam >= self.lagrange.lambda_max
        self.lam = min(max(0.0, lam), self.lagrange.lambda_max)

    @torch.no_grad()
    def cost_advantage(self, obs: Tensor, act: Tensor, samples: int) -> tuple[Tensor, Tensor]:
        """A_c(s, a) = Q_c(s, a) - E_{a'~pi} Q_c(s, a') and Var_{a'~pi} Q_c(s, a') (per row)."""
        self._need_cost_critic()
        flat_o = obs.reshape(-1, obs.shape[-1])
        flat_a = act.reshape(-1, act.shape[-1])
        # the ensemble's mean: the policy's expected cost, which the hypergradient's terms are of
        q_sa = self.q_values(self.critic, flat_o, flat_a)[COST:].mean(0)
        o = flat_o.repeat(samples, 1)
        a, _ = self.actor.sample(o)
        q = self.q_values(self.critic, o, a)[COST:].mean(0).view(samples, -1)
        adv = q_sa - q.mean(0)
        var = q.var(0, unbiased=True) if samples > 1 else torch.zeros_like(q_sa)
        return adv.view(obs.shape[:-1]), var.view(obs.shape[:-1])

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(), "log_alpha": self.log_alpha.detach(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(), "lam": self.lam,
            "lambda_capped": self.lambda_capped, "updates": self.updates,
            "dual": self.dual.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        self.lam, self.lambda_capped = state["lam"], state["lambda_capped"]
        self.updates = state["updates"]
        self.dual.load_state_dict(state.get("dual", {}))  # none before the strategies


def cost_bound(q_c: Tensor, k: float) -> Tensor:
    """The cost the actor is penalised by: the cost critics' mean plus k times their spread
    (population std over members, dim 0), an upper confidence bound as in CAL (Wu et al.
    2024); one critic, or k = 0, gives its mean."""
    if k == 0.0 or q_c.shape[0] == 1:
        return q_c.mean(0)
    return q_c.mean(0) + k * q_c.std(0, unbiased=False)


def cost_bound_grad(q_c: Tensor, k: float) -> Tensor:
    """d cost_bound / d q_c, per member: 1/K + k (q_i - mean) / (K std); at zero spread the
    std's subgradient 0."""
    members = q_c.shape[0]
    grad = torch.full_like(q_c, 1.0 / members)
    if k == 0.0 or members == 1:
        return grad
    centred = q_c - q_c.mean(0)
    std = q_c.std(0, unbiased=False)
    return grad + k * torch.where(std > 0, centred / (members * std.clamp_min(1e-30)),
                                  torch.zeros_like(centred))


# ---------------------------------------------------------------- hand-written gradients
def _ensemble_forward(net: EnsembleMLP, x: Tensor) -> list[Tensor]:
    """The activations of every layer: [input (E, B, in), hidden..., output (E, B, out)]."""
    out = [x.unsqueeze(0).expand(net.members, -1, -1)]
    for i, layer in enumerate(net.layers):
        z = torch.bmm(out[-1], layer.weight).add_(layer.bias)  # ~10 % faster than baddbmm here
        out.append(z.relu_() if i < len(net.layers) - 1 else z)
    return out


def _ensemble_backward(net: EnsembleMLP, acts: list[Tensor], grad: Tensor,
                       weights: bool) -> Tensor | None:
    """Back-propagate d loss / d output (E, B, out); with `weights`, set the parameters' .grad,
    otherwise return only d loss / d input (B, in), summed over members (the shared input)."""
    for i in range(len(net.layers) - 1, -1, -1):
        layer = net.layers[i]
        if weights:
            layer.weight.grad = torch.bmm(acts[i].transpose(1, 2), grad)
            layer.bias.grad = grad.sum(1, keepdim=True)
        if i == 0 and weights:
            return None
        grad = torch.bmm(grad, layer.weight.transpose(1, 2))
        if i > 0:
            grad = torch.ops.aten.threshold_backward(grad, acts[i], 0)
    return grad.sum(0)


class _ActorPass:
    """Actor.sample() forward with what its hand-written backward needs."""

    def __init__(self, actor: Actor, obs: Tensor, noise: Tensor):
        self.actor = actor
        self.linears = [m for m in actor.net if isinstance(m, nn.Linear)]
        self.acts = [obs]
        for i, lin in enumerate(self.linears):
            z = torch.addmm(lin.bias, self.acts[-1], lin.weight.t())
            self.acts.append(z.relu_() if i < len(self.linears) - 1 else z)
        mean, raw = self.acts[-1].chunk(2, dim=-1)
        self.t_raw = torch.tanh(raw)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (self.t_raw + 1)
        self.noise, self.std = noise, log_std.exp()
        self.squashed = torch.tanh(mean + noise * self.std)
        self.jac = actor.scale * (1 - self.squashed.pow(2)) + 1e-6
        self.log_prob = (-0.5 * noise.pow(2) - log_std - _HALF_LOG_2PI
                         - torch.log(self.jac)).sum(-1)
        self.action = self.squashed * actor.scale + actor.offset

    def backward(self, g_action: Tensor, g_log_prob: Tensor | float, rows: slice) -> None:
        """Set the actor's .grad from d loss / d action and d loss / d log_prob of `rows`."""
        sq, scale = self.squashed[rows], self.actor.scale
        one_minus = 1 - sq.pow(2)
        # through action = tanh(pre) * scale + offset and the -log(scale (1 - tanh^2) + eps) term
        g_pre = (g_action * scale + g_log_prob * 2 * scale * sq / self.jac[rows]) * one_minus
        g_log_std = g_pre * self.noise[rows] * self.std[rows] - g_log_prob
        g_raw = g_log_std * (0.5 * (LOG_STD_MAX - LOG_STD_MIN)) * (1 - self.t_raw[rows].pow(2))
        grad = torch.cat([g_pre, g_raw], dim=-1)
        for i in range(len(self.linears) - 1, -1, -1):
            lin, x = self.linears[i], self.acts[i][rows]
            lin.weight.grad = grad.t().mm(x)
            lin.bias.grad = grad.sum(0)
            if i > 0:
                grad = torch.ops.aten.threshold_backward(grad.mm(lin.weight), x, 0)
