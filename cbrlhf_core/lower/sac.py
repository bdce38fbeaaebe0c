"""Lower level: Lagrangian soft actor-critic (algorithm.md section 3).

SAC on the learned reward r_phi - lambda * c_psi, kept as two critics: soft reward critics
Q_r1, Q_r2 (clipped double Q) and a cost critic Q_c (no entropy term), so that the actor
maximises min(Q_r1, Q_r2) - lambda * Q_c and lambda can move without relearning a critic. The
three critics are one fused ensemble network (one batched matmul per layer).

lambda takes projected dual steps lambda <- clip(lambda + omega * J_c_hat, 0, lambda_max)
(Algorithm 1 line 5, with dG/dlambda = -J_c by Danskin), J_c_hat from the cost critic at
stored episode-start states. Defaults are the paper's (appendix A.10).
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch import Tensor, nn

from cbrlhf_core.config import LagrangeConfig, SACConfig
from cbrlhf_core.data.replay import SACBatch
from cbrlhf_core.models.networks import EnsembleMLP, mlp

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
REWARD_1, REWARD_2, COST = 0, 1, 2


def _adam(params, cfg: SACConfig) -> torch.optim.Optimizer:
    try:  # one fused kernel for all parameter tensors where this torch build has it
        return torch.optim.Adam(params, lr=cfg.lr, betas=cfg.betas, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=cfg.lr, betas=cfg.betas, foreach=True)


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
        mean, log_std = self.net(obs).chunk(2, dim=-1)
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


class LagrangianSAC:
    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig, lagrange: LagrangeConfig,
                 action_low: np.ndarray, action_high: np.ndarray,
                 device: torch.device | str = "cpu"):
        self.cfg, self.lagrange, self.device = cfg, lagrange, torch.device(device)
        self.actor = Actor(obs_dim, act_dim, cfg.hidden, action_low, action_high).to(self.device)
        # members: Q_r1, Q_r2 (soft reward critics) and Q_c (cost critic), fused
        self.critic = EnsembleMLP(3, obs_dim + act_dim, cfg.hidden, 1).to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_temperature), device=self.device,
                                      requires_grad=cfg.learn_temperature)
        self.target_entropy = -float(act_dim)
        self.actor_opt = _adam(self.actor.parameters(), cfg)
        self.critic_opt = _adam(self.critic.parameters(), cfg)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr, betas=cfg.betas)
        self.lam = float(lagrange.init)
        self.lambda_capped = False
        self.updates = 0
        self.metrics: dict[str, Tensor] = {}

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def q_values(self, net: nn.Module, obs: Tensor, act: Tensor) -> Tensor:
        return net(torch.cat([obs, act], dim=-1)).squeeze(-1)  # (3, B)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        squeeze = o.dim() == 1
        if squeeze:
            o = o.unsqueeze(0)
        a = self.actor.deterministic(o) if deterministic else self.actor.sample(o)[0]
        a = a.cpu().numpy()
        return a[0] if squeeze else a

    def update(self, batch: SACBatch) -> None:
        """One gradient step of the critics, the actor and the temperature."""
        cfg = self.cfg
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_act, next_logp = self.actor.sample(batch.next_obs)
            tq = self.q_values(self.critic_target, batch.next_obs, next_act)
            not_done = 1.0 - batch.done
            soft_v = torch.minimum(tq[REWARD_1], tq[REWARD_2]) - alpha * next_logp
            y_r = batch.rew + cfg.gamma * not_done * soft_v
            y_c = batch.cost + cfg.gamma * not_done * tq[COST]  # cost critic: no entropy term
            target = torch.stack([y_r, y_r, y_c])
        q = self.q_values(self.critic, batch.obs, batch.act)
        critic_loss = 0.5 * (q - target).pow(2).mean(-1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        act, logp = self.actor.sample(batch.obs)
        qa = self.q_values(self.critic, batch.obs, act)
        q_lagrangian = torch.minimum(qa[REWARD_1], qa[REWARD_2]) - self.lam * qa[COST]
        actor_loss = (alpha * logp - q_lagrangian).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()  # also leaves grads on the critic; zeroed before its next step
        self.actor_opt.step()

        if cfg.learn_temperature:
            alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()

        self.updates += 1
        if self.updates % cfg.target_update_every == 0:
            with torch.no_grad():
                torch._foreach_lerp_(list(self.critic_target.parameters()),
                                     list(self.critic.parameters()), cfg.tau)
        self.metrics = {"train/critic_loss": critic_loss.detach(),
                        "train/actor_loss": actor_loss.detach(),
                        "train/entropy": -logp.detach().mean()}

    @torch.no_grad()
    def cost_value(self, obs: Tensor, samples: int = 4) -> Tensor:
        """V_c(s) = E_{a~pi} Q_c(s, a), by sampling actions."""
        o = obs.repeat(samples, 1)
        a, _ = self.actor.sample(o)
        return self.q_values(self.critic, o, a)[COST].view(samples, -1).mean(0)

    @torch.no_grad()
    def dual_step(self, start_obs: Tensor) -> float:
        """lambda <- clip(lambda + omega * J_c_hat, 0, lambda_max); returns J_c_hat."""
        j_c = float(self.cost_value(start_obs).mean())
        lam = self.lam + self.lagrange.lr * j_c
        self.lambda_capped = lam >= self.lagrange.lambda_max
        self.lam = min(max(0.0, lam), self.lagrange.lambda_max)
        return j_c

    @torch.no_grad()
    def cost_advantage(self, obs: Tensor, act: Tensor, samples: int) -> tuple[Tensor, Tensor]:
        """A_c(s, a) = Q_c(s, a) - E_{a'~pi} Q_c(s, a') and Var_{a'~pi} Q_c(s, a') (per row)."""
        flat_o = obs.reshape(-1, obs.shape[-1])
        flat_a = act.reshape(-1, act.shape[-1])
        q_sa = self.q_values(self.critic, flat_o, flat_a)[COST]
        o = flat_o.repeat(samples, 1)
        a, _ = self.actor.sample(o)
        q = self.q_values(self.critic, o, a)[COST].view(samples, -1)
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
