"""The textbook Lagrangian SAC update by autograd: the reference for the hand-written gradients
of cbrlhf_core.lower.sac (algorithm.md section 3)."""

from __future__ import annotations

import torch

from cbrlhf_core.data.replay import SACBatch
from cbrlhf_core.lower.sac import COST, REWARD_1, REWARD_2, LagrangianSAC


def reference_update(sac: LagrangianSAC, batch: SACBatch) -> None:
    cfg = sac.cfg
    alpha = sac.log_alpha.exp().detach()
    with torch.no_grad():
        next_act, next_logp = sac.actor.sample(batch.next_obs)
        tq = sac.q_values(sac.critic_target, batch.next_obs, next_act)
        not_done = 1.0 - batch.done
        soft_v = torch.minimum(tq[REWARD_1], tq[REWARD_2]) - alpha * next_logp
        y_r = batch.rew + cfg.gamma * not_done * soft_v
        target = torch.stack([y_r, y_r])
        if sac.has_cost_critic:  # each cost critic on its own target
            target = torch.cat([target, batch.cost + cfg.gamma * not_done * tq[COST:]])
    q = sac.q_values(sac.critic, batch.obs, batch.act)
    critic_loss = 0.5 * (q - target).pow(2).mean(-1).sum()
    sac.critic_opt.zero_grad(set_to_none=True)
    critic_loss.backward()
    sac.critic_opt.step()

    act, logp = sac.actor.sample(batch.obs)
    qa = sac.q_values(sac.critic, batch.obs, act)
    q_lagrangian = torch.minimum(qa[REWARD_1], qa[REWARD_2])
    if sac.has_cost_critic:
        q_c, k = qa[COST:], sac.lagrange.cost_ucb  # CAL's bound: mean + k * std over members
        bound = q_c.mean(0) + (k * q_c.std(0, unbiased=False) if len(q_c) > 1 else 0.0)
        q_lagrangian = q_lagrangian - sac.lam * bound
    actor_loss = (alpha * logp - q_lagrangian).mean()
    sac.actor_opt.zero_grad(set_to_none=True)
    actor_loss.backward()
    sac.actor_opt.step()

    if cfg.learn_temperature:
        alpha_loss = -(sac.log_alpha * (logp.detach() + sac.target_entropy)).mean()
        sac.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        sac.alpha_opt.step()

    sac.updates += 1
    if sac.updates % cfg.target_update_every == 0:
        with torch.no_grad():
            for t, p in zip(sac.critic_target.parameters(), sac.critic.parameters()):
                t.lerp_(p, cfg.tau)
    sac.metrics = {"train/critic_loss": critic_loss.detach(),
                   "train/actor_loss": actor_loss.detach(), "train/entropy": -logp.detach().mean()}
