"""Algorithm 1's outer loop over a rollout function and a feedback source.

Each outer iteration k:
  1. inner loop: `steps_per_iter` env steps of Lagrangian SAC on r_phi - lambda c_psi, with
     projected dual steps on lambda (lines 4-6);
  2. feedback: fresh clip pairs from the current policy (or, for PEBBLE and Safe RLHF, from the
     replay buffer), labelled by the feedback source;
  3. upper level: hypergradient steps (eq. 7-10, Proposition 1) with alpha_k, beta_k ~ 1/sqrt(k)
     and eps_k = 1/k^2 -- or plain Bradley-Terry fits for the baselines without one;
  4. relabel the replay buffer, evaluate, log, checkpoint.
The trainer knows neither Ray nor HTTP: services/ passes in a distributed rollout function and an
HTTP feedback source with the same signatures as the in-process ones.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from cbrlhf_core.algorithms import ALGORITHMS
from cbrlhf_core.checkpoint import load_checkpoint, save_checkpoint
from cbrlhf_core.config import ExperimentConfig, from_dict, to_dict
from cbrlhf_core.data.replay import ReplayBuffer
from cbrlhf_core.data.trajectory import Trajectory, TrajectoryPair
from cbrlhf_core.device import pick_device
from cbrlhf_core.diagnostics import cost_agreement, label_accuracy, worst_clip_cost
from cbrlhf_core.evaluation import run_episodes, summarize
from cbrlhf_core.feedback.base import FeedbackSource, Label
from cbrlhf_core.losses import PairBatch, log_likelihood
from cbrlhf_core.lower.sac import Actor, LagrangianSAC
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.rollout import LocalRollout, make_experiment_env
from cbrlhf_core.upper.estimators import assign_flat_grad, estimate_upper_terms
from cbrlhf_core.upper.hypergradient import SUBDIFFERENTIAL, combine

RolloutFn = Callable[[dict, int, Sequence[int]], list[Trajectory]]


def knn_entropy_reward(obs: torch.Tensor, reference: torch.Tensor, k: int = 5) -> torch.Tensor:
    """PEBBLE's unsupervised reward: log distance to the k-th nearest stored state (a particle
    estimate of state entropy), which pushes the policy to visit new states."""
    dist = torch.cdist(obs, reference)
    kth = dist.topk(min(k + 1, reference.shape[0]), largest=False).values[:, -1]
    return torch.log(kth + 1.0)


def pairs_to_batch(pairs: Sequence[TrajectoryPair], labels: Sequence[Label], length: int,
                   device: torch.device) -> PairBatch:
    """Pad clips to `length` (a step mask marks real steps) and encode labels with masks.
    One row per label: a pair answered by several annotators counts once per answer."""
    by_id = {p.pair_id: p for p in pairs}
    kept = [(by_id[lab.pair_id], lab) for lab in labels if lab.pair_id in by_id and not lab.empty]
    n = len(kept)
    obs_dim = kept[0][0].tau0.obs.shape[-1] if kept else 1
    act_dim = kept[0][0].tau0.actions.shape[-1] if kept else 1

    def clips(side: int):
        obs = np.zeros((n, length, obs_dim), np.float32)
        act = np.zeros((n, length, act_dim), np.float32)
        step = np.zeros((n, length), np.float32)
        for i, (pair, _) in enumerate(kept):
            tau = pair.tau1 if side else pair.tau0
            t = min(len(tau), length)
            obs[i, :t], act[i, :t], step[i, :t] = tau.obs[:t], tau.actions[:t], 1.0
        return (torch.as_tensor(obs, device=device), torch.as_tensor(act, device=device),
                torch.as_tensor(step, device=device))

    def answers(name: str):
        vals = [getattr(lab, name) for _, lab in kept]
        y = torch.tensor([0.0 if v is None else float(v) for v in vals], device=device)
        m = torch.tensor([0.0 if v is None else 1.0 for v in vals], device=device)
        return y, m

    obs0, act0, step0 = clips(0)
    obs1, act1, step1 = clips(1)
    (y_r, m_r), (y_c, m_c), (z0, m_z0), (z1, m_z1) = (answers(k) for k in ("y_r", "y_c", "z0", "z1"))
    return PairBatch(obs0, act0, obs1, act1, y_r, m_r, y_c, m_c, z0, m_z0, z1, m_z1, step0, step1)


def _cat_batches(a: PairBatch | None, b: PairBatch) -> PairBatch:
    if a is None:
        return b
    return PairBatch(**{f.name: None if getattr(a, f.name) is None else
                        torch.cat([getattr(a, f.name), getattr(b, f.name)])
                        for f in dataclasses.fields(PairBatch)})


class Trainer:
    def __init__(self, cfg: ExperimentConfig, feedback: FeedbackSource,
                 rollout: RolloutFn | None = None, out_dir: str | Path | None = None,
                 on_iteration: Callable[[dict], None] | None = None):
        self.cfg = cfg.validate()
        self.spec = ALGORITHMS[cfg.algo]
        self.feedback = feedback
        self.out_dir = Path(out_dir) if out_dir else None
        self.on_iteration = on_iteration
        self.device = pick_device(cfg.device)
        if cfg.torch_threads > 0:
            torch.set_num_threads(cfg.torch_threads)
        random.seed(cfg.seed)
        np.random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)

        self.env = make_experiment_env(cfg)
        obs_dim = self.env.observation_space.shape[0]
        act_dim = self.env.action_space.shape[0]
        nq, nv = (len(x) for x in self.env.get_state())
        low, high = self.env.action_space.low, self.env.action_space.high
        self.sac = LagrangianSAC(obs_dim, act_dim, cfg.sac, cfg.lagrange, low, high, self.device)
        if not self.spec.lagrangian:
            self.sac.lam = 0.0

        def model(mc):
            members = mc.ensemble or self.spec.default_ensemble
            return StateActionModel(obs_dim, act_dim, mc.hidden, members, mc.output).to(self.device)

        # the upper bounds (sac, sac-lag) read the simulator's reward and cost: no models
        self.reward_model = model(cfg.reward_model) if self.spec.uses_labels else None
        self.cost_model = model(cfg.cost_model) if self.spec.learns_cost else None
        self.reward_opt = (self._upper_optimizer(self.reward_model, cfg.upper.reward_lr)
                           if self.reward_model is not None else None)
        self.cost_opt = (self._upper_optimizer(self.cost_model, cfg.upper.cost_lr)
                         if self.cost_model is not None else None)
        self.buffer = ReplayBuffer(min(cfg.sac.buffer_size, cfg.total_steps), obs_dim, act_dim,
                                   nq, nv, self.device, seed=cfg.seed)
        self.start_obs: list[np.ndarray] = []
        self.labels: PairBatch | None = None
        self.label_iteration = torch.zeros(0, dtype=torch.int64)
        self.rollout = rollout or LocalRollout(
            cfg, lambda: Actor(obs_dim, act_dim, cfg.sac.hidden, low, high))
        self.iteration = 0
        self.env_steps = 0
        self.episodes = 0
        self.labels_used = 0
        self.history: list[dict] = []
        self.unsupervised_steps = (cfg.unsupervised_steps if cfg.unsupervised_steps >= 0 else
                                   (cfg.steps_per_iter // 2 if self.spec.unsupervised_pretrain
                                    else 0))

    # ------------------------------------------------------------------ helpers
    def _upper_optimizer(self, model: torch.nn.Module, lr: float) -> torch.optim.Optimizer:
        if self.cfg.upper.optimizer == "sgd":
            return torch.optim.SGD(model.parameters(), lr=lr)
        return torch.optim.Adam(model.parameters(), lr=lr)

    @property
    def score_estimator(self) -> str:
        est = self.cfg.upper.score_estimator
        return self.spec.score_estimator if est == "auto" else est

    def _step_values(self, obs: np.ndarray, action: np.ndarray, reward: float,
                     cost: float) -> tuple[float, float]:
        """(r, c) the lower level optimises for this step: the learned models' values, or the
        simulator's for the upper bounds (and 0 cost where nothing learns one)."""
        if self.reward_model is None:
            return float(reward), float(cost) if self.spec.lagrangian else 0.0
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        a = torch.as_tensor(action, dtype=torch.float32, device=self.device).unsqueeze(0)
        with torch.no_grad():
            r = float(self.reward_model(o, a)[0])
            c = float(self.cost_model(o, a)[0]) if self.cost_model is not None else 0.0
        return r, c

    def _relabel(self) -> None:
        if self.reward_model is not None:
            self.buffer.relabel(self.reward_model, "r_hat")
        if self.cost_model is not None:
            self.buffer.relabel(self.cost_model, "c_hat")

    def _j_c_hat(self, column: str = "c_hat") -> float:
        """The dual step's estimate of J_c(pi) (config: LagrangeConfig.estimator)."""
        lc = self.cfg.lagrange
        if lc.estimator == "critic":
            start = torch.as_tensor(np.asarray(self.start_obs), dtype=torch.float32,
                                    device=self.device)
            return float(self.sac.cost_value(start).mean())
        worst, mean, steps = self.buffer.recent_clip_costs(
            lc.window_steps, self.cfg.feedback.clip_length, self.cfg.sac.gamma, column)
        per_run = worst if lc.estimator == "clips-worst" else mean
        return float((per_run * steps).sum() / steps.sum()) if len(steps) else 0.0

    @property
    def _clip_discount_mass(self) -> float:
        """sum_{h<L} gamma^h: J_c of an L-step clip over it is a per-step cost."""
        if self.cfg.lagrange.estimator == "critic":
            return 1.0  # the critic's J_c is not a clip's: the dual step takes it as it is
        g, length = self.cfg.sac.gamma, self.cfg.feedback.clip_length
        return float(length) if g == 1.0 else (1 - g**length) / (1 - g)

    @property
    def _dual_active(self) -> bool:
        """Dual steps need a cost to measure: from the first labels on, or from the start for
        the ground-truth cost."""
        return self.spec.lagrangian and (self.spec.ground_truth or self.labels is not None)

    # ------------------------------------------------------------------ 1. inner loop
    def _inner_loop(self, k: int) -> dict:
        cfg = self.cfg
        # Every outer iteration starts fresh episodes seeded by (seed, k): the iteration is then
        # a function of the checkpointed state alone, which makes resuming exact.
        obs, _ = self.env.reset(seed=int(np.random.SeedSequence([cfg.seed, k]).generate_state(1)[0]))
        self.env.action_space.seed(cfg.seed * 1000 + k)
        self.start_obs = [*self.start_obs, obs][-cfg.lagrange.start_states:]
        ep_step, dual_jc, capped, pretraining = 0, [], 0, 0
        for _ in range(cfg.steps_per_iter):
            if self.env_steps < cfg.sac.learning_starts:
                action = self.env.action_space.sample()
            else:
                action = self.sac.act(obs)
            q, v = self.env.get_state()
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            r_hat, c_hat = self._step_values(obs, action, reward, info["cost"])
            self.buffer.add(obs=obs, act=action, next_obs=next_obs, done=float(terminated),
                            r_gt=reward, c_gt=info["cost"], r_hat=r_hat, c_hat=c_hat,
                            qpos=q, qvel=v, episode=self.episodes, step=ep_step)
            self.env_steps += 1
            ep_step += 1
            obs = next_obs
            if terminated or truncated:
                self.episodes += 1
                ep_step = 0
                obs, _ = self.env.reset()
                self.start_obs.append(obs)
                self.start_obs = self.start_obs[-cfg.lagrange.start_states:]
            if self.env_steps >= cfg.sac.learning_starts:
                for _ in range(cfg.sac.updates_per_step):
                    batch = self.buffer.sample(cfg.sac.batch_size)
                    if self.env_steps <= self.unsupervised_steps and self.labels is None:
                        batch = batch._replace(rew=knn_entropy_reward(
                            batch.next_obs, self.buffer.sample_obs(512)))
                        pretraining += 1
                    self.sac.update(batch)
            if (self._dual_active and self.env_steps >= cfg.sac.learning_starts
                    and self.env_steps % cfg.lagrange.every == 0):
                j_c = self._j_c_hat()
                self.sac.dual_update(j_c / self._clip_discount_mass)
                dual_jc.append(j_c)
                capped += int(self.sac.lambda_capped)
        out = {f"{k}": float(v) for k, v in self.sac.metrics.items()}
        out.update({"lagrange/lambda": self.sac.lam, "lagrange/cap_binds": float(capped),
                    "train/alpha": self.sac.alpha, "train/unsupervised_updates": float(pretraining)})
        if dual_jc:
            out["lagrange/j_c_hat"] = float(np.mean(dual_jc))
        return out

    # ------------------------------------------------------------------ 2. feedback
    def _query_pairs(self, k: int) -> list[TrajectoryPair]:
        cfg, n = self.cfg, self.cfg.feedback.pairs_per_iter
        if self.spec.on_policy_queries:
            base = cfg.seed * 1_000_003 + k * 10_007
            trajs = self.rollout(self.sac.actor.state_dict(), k, [base + i for i in range(2 * n)])
            return [TrajectoryPair(trajs[2 * i], trajs[2 * i + 1], k, f"{k}-{i}") for i in range(n)]
        factor = cfg.feedback.candidates_factor if self.spec.disagreement_queries else 1
        clips = self.buffer.segments(2 * n * factor, cfg.feedback.clip_length, self.rng,
                                     cfg.env, k)
        cands = [TrajectoryPair(clips[2 * i], clips[2 * i + 1], k, f"{k}-{i}")
                 for i in range(n * factor)]
        if factor == 1:
            return cands
        # PEBBLE: keep the pairs on which the reward ensemble disagrees most about P(tau1 > tau0)
        # clips may be shorter than clip_length (early falls): pad, and mask the padding (the
        # labels are placeholders: only the clips are read here)
        batch = pairs_to_batch(cands, [Label(p.pair_id, None, None, None, -1) for p in cands],
                               cfg.feedback.clip_length, self.device)
        with torch.no_grad():
            j0 = (self.reward_model.members(batch.obs0, batch.act0) * batch.step0).sum(-1)
            j1 = (self.reward_model.members(batch.obs1, batch.act1) * batch.step1).sum(-1)
            disagreement = torch.sigmoid(j1 - j0).std(0)
        top = torch.argsort(disagreement, descending=True)[:n].tolist()
        return [TrajectoryPair(cands[i].tau0, cands[i].tau1, k, f"{k}-{j}")
                for j, i in enumerate(top)]

    # ------------------------------------------------------------------ 3. upper level
    def _upper_update(self, k: int, fresh: PairBatch) -> dict:
        cfg = self.cfg.upper
        gamma = self.cfg.sac.gamma
        for opt, lr0 in ((self.reward_opt, cfg.reward_lr), (self.cost_opt, cfg.cost_lr)):
            if opt is not None:
                for group in opt.param_groups:
                    group["lr"] = lr0 / math.sqrt(k)  # alpha_k, beta_k ~ 1/sqrt(k) (Theorem 1)
        eps_k = 1.0 / k**2
        window = self.labels
        if cfg.label_window > 0:
            keep = (self.label_iteration > k - cfg.label_window).nonzero().squeeze(-1)
            if len(keep):  # no label arrived in the window (e.g. timeouts): use them all
                window = self.labels.index(keep)
        use_hyper = self.spec.hypergradient and len(fresh) > 0
        if use_hyper and self.cost_model is not None:
            adv0, var0 = self.sac.cost_advantage(fresh.obs0, fresh.act0, cfg.action_samples)
            adv1, var1 = self.sac.cost_advantage(fresh.obs1, fresh.act1, cfg.action_samples)
            fresh = dataclasses.replace(fresh, adv_c0=adv0 * fresh.step0, adv_c1=adv1 * fresh.step1,
                                        var_qc0=var0 * fresh.step0, var_qc1=var1 * fresh.step1)
            j_c = self._j_c_hat()  # nu = -J_c(pi) on the boundary: the dual step's measure
        else:
            j_c = 0.0
        mean, std = self.buffer.obs_stats()
        for model, mc in ((self.reward_model, self.cfg.reward_model),
                          (self.cost_model, self.cfg.cost_model)):
            if model is not None and mc.normalize_obs:
                model.set_normalization(mean, std)
        params_r = list(self.reward_model.parameters())
        params_c = list(self.cost_model.parameters()) if self.cost_model is not None else []
        n_sub = {"phi": 0, "psi": 0}
        n_clipped = 0
        last: dict = {}
        sums: dict[str, float] = {}
        for _ in range(cfg.steps_per_iter):
            idx = torch.randint(0, len(window), (min(cfg.batch_pairs, len(window)),))
            direct = window.index(idx)
            self.reward_opt.zero_grad(set_to_none=True)
            if self.cost_opt is not None:
                self.cost_opt.zero_grad(set_to_none=True)
            if use_hyper:
                terms, stats = estimate_upper_terms(
                    fresh, self.reward_model, self.cost_model, alpha=self.sac.alpha,
                    lam=self.sac.lam, gamma=gamma, j_c=j_c,
                    score_estimator=self.score_estimator, direct=direct)
                if self.cost_model is not None:
                    hyper = combine(terms, eps=eps_k, curvature_floor=cfg.curvature_floor,
                                    lambda_capped=self.sac.lambda_capped,
                                    # over the iteration's steps, at most one step of
                                    # the path through lambda*, as Algorithm 1 takes
                                    indirect_ratio_max=cfg.indirect_ratio_max / cfg.steps_per_iter)
                    n_clipped += hyper.indirect_clipped
                    assign_flat_grad(params_r, hyper.g_phi)
                    assign_flat_grad(params_c, hyper.g_psi)
                    n_sub["phi"] += hyper.branch_phi == SUBDIFFERENTIAL
                    n_sub["psi"] += hyper.branch_psi == SUBDIFFERENTIAL
                    last = {f"upper/norm_{n}": v for n, v in hyper.norms().items()}
                    last.update({"upper/norm_grad_F_phi": float(terms.grad_F_phi.norm()),
                                 "upper/norm_grad_F_psi": float(terms.grad_F_psi.norm()),
                                 "upper/grad_F_lambda": terms.grad_F_lambda,
                                 "upper/d2G_dlambda2": terms.d2G_dlambda2,
                                 "upper/nu": terms.nu,
                                 "upper/kappa_phi": hyper.kappa_phi,
                                 "upper/kappa_psi": hyper.kappa_psi,
                                 "upper/curvature_floored": float(hyper.curvature_floored)})
                else:  # PARL: reward only, the hypergradient is grad F through pi
                    assign_flat_grad(params_r, terms.grad_F_phi)
                    last = {"upper/norm_grad_F_phi": float(terms.grad_F_phi.norm())}
            else:
                f, parts = log_likelihood(direct, self.reward_model, self.cost_model, gamma)
                (-f.mean()).backward()
                stats = {"F": float(-f.detach().mean()),
                         "L_r": float(-parts["f_r"].detach().mean())}
                if self.cost_model is not None:
                    stats["L_c"] = float(-(parts["f_c"] + parts["f_z"]).detach().mean())
            self.reward_opt.step()
            if self.cost_opt is not None:
                self.cost_opt.step()
            for name, v in stats.items():
                sums[name] = sums.get(name, 0.0) + v
        # losses averaged over the iteration's steps; norms and branch data from the last step
        out = {f"upper/{name}": v / cfg.steps_per_iter for name, v in sums.items()}
        out.update(last)
        out["upper/eps_k"] = eps_k
        if use_hyper and self.cost_model is not None:
            out["upper/subdifferential_phi"] = n_sub["phi"] / cfg.steps_per_iter
            out["upper/subdifferential_psi"] = n_sub["psi"] / cfg.steps_per_iter
            out["upper/indirect_clipped"] = n_clipped / cfg.steps_per_iter
        return out

    # ------------------------------------------------------------------ the outer loop
    def outer_iteration(self, k: int) -> dict:
        t0 = time.perf_counter()
        metrics: dict = {"iteration": k}
        metrics.update(self._inner_loop(k))
        t_inner = time.perf_counter()
        pairs = self._query_pairs(k) if self.spec.uses_labels else []
        labels = self.feedback.label(pairs, k) if pairs else []
        fresh = pairs_to_batch(pairs, labels, self.cfg.feedback.clip_length, self.device)
        self.labels_used += len(fresh)
        if len(fresh):
            # held-out accuracy: the models have not been fitted to these answers yet
            metrics.update(label_accuracy(fresh, self.reward_model, self.cost_model,
                                          self.cfg.sac.gamma))
            self.labels = _cat_batches(self.labels, fresh)
            self.label_iteration = torch.cat([self.label_iteration,
                                              torch.full((len(fresh),), k, dtype=torch.int64)])
        t_feedback = time.perf_counter()
        if self.labels is not None:
            metrics.update(self._upper_update(k, fresh))
            self._relabel()
        t_upper = time.perf_counter()
        metrics.update({"env_steps": self.env_steps, "labels/used": self.labels_used,
                        "labels/received": len(fresh), "labels/asked": len(pairs)})
        if self.spec.lagrangian:
            metrics["diag/train_j_c_hat"] = self._j_c_hat()
            metrics["diag/train_j_c_gt"] = self._j_c_hat("c_gt")  # the same measure, true cost
        if k % self.cfg.eval.every == 0 or k == self.cfg.iterations:
            metrics.update(self._evaluate())
        metrics.update({"time/inner_s": t_inner - t0, "time/feedback_s": t_feedback - t_inner,
                        "time/upper_s": t_upper - t_feedback,
                        "time/iteration_s": time.perf_counter() - t0})
        self.iteration = k
        self.history.append(metrics)
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            with open(self.out_dir / "metrics.jsonl", "a") as f:
                f.write(json.dumps(metrics) + "\n")
            self.save(self.out_dir / "checkpoint.pt")
        if self.on_iteration is not None:
            self.on_iteration(metrics)
        return metrics

    def _evaluate(self) -> dict:
        episodes = run_episodes(
            self.env, lambda o: self.sac.act(o, deterministic=True), self.cfg.eval.episodes,
            self.cfg.eval.max_steps, seed=10_000_019 + self.cfg.seed)
        out = summarize(episodes)
        if self.cost_model is not None:
            learned = [worst_clip_cost(self.cost_model, e.obs, e.actions,
                                       self.cfg.feedback.clip_length, self.cfg.sac.gamma,
                                       self.device) for e in episodes]
            out.update(cost_agreement(np.asarray(learned), np.asarray([e.cost for e in episodes])))
        return out

    def run(self) -> list[dict]:
        for k in range(self.iteration + 1, self.cfg.iterations + 1):
            self.outer_iteration(k)
        return self.history

    def close(self) -> None:
        self.env.close()
        closer = getattr(self.rollout, "close", None)
        if closer is not None:
            closer()

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {
            "config": to_dict(self.cfg), "iteration": self.iteration,
            "env_steps": self.env_steps, "episodes": self.episodes,
            "labels_used": self.labels_used, "history": self.history,
            "sac": self.sac.state_dict(),
            "reward_model": None if self.reward_model is None else self.reward_model.state_dict(),
            "cost_model": None if self.cost_model is None else self.cost_model.state_dict(),
            "reward_opt": None if self.reward_opt is None else self.reward_opt.state_dict(),
            "cost_opt": None if self.cost_opt is None else self.cost_opt.state_dict(),
            "buffer": self.buffer.state_dict(), "start_obs": self.start_obs,
            "labels": None if self.labels is None else dataclasses.asdict(self.labels),
            "label_iteration": self.label_iteration,
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state(),
                    "python": random.getstate(), "np_global": np.random.get_state()},
            # e.g. the HTTP source's label cursor: saved with the models it produced, so a
            # resumed iteration reads exactly the labels the interrupted one did
            "feedback": (self.feedback.state_dict() if hasattr(self.feedback, "state_dict")
                         else None),
        }

    def save(self, path: str | Path) -> Path:
        return save_checkpoint(self.state_dict(), path)

    def load_state_dict(self, state: dict) -> None:
        self.iteration, self.env_steps = state["iteration"], state["env_steps"]
        self.episodes, self.labels_used = state["episodes"], state["labels_used"]
        self.history = list(state["history"])
        self.sac.load_state_dict(state["sac"])
        if self.reward_model is not None:
            self.reward_model.load_state_dict(state["reward_model"])
            self.reward_opt.load_state_dict(state["reward_opt"])
        if self.cost_model is not None:
            self.cost_model.load_state_dict(state["cost_model"])
            self.cost_opt.load_state_dict(state["cost_opt"])
        self.buffer.load_state_dict(state["buffer"])
        self.start_obs = list(state["start_obs"])
        self.labels = None if state["labels"] is None else PairBatch(**state["labels"])
        self.label_iteration = state["label_iteration"]
        self.rng.bit_generator.state = state["rng"]["numpy"]
        torch.set_rng_state(state["rng"]["torch"])
        random.setstate(state["rng"]["python"])
        np.random.set_state(state["rng"]["np_global"])
        if state.get("feedback") is not None and hasattr(self.feedback, "load_state_dict"):
            self.feedback.load_state_dict(state["feedback"])

    @classmethod
    def resume(cls, path: str | Path, feedback: FeedbackSource, rollout: RolloutFn | None = None,
               out_dir: str | Path | None = None, **kwargs) -> Trainer:
        state = load_checkpoint(path)
        trainer = cls(from_dict(state["config"]), feedback, rollout, out_dir, **kwargs)
        trainer.load_state_dict(state)
        if trainer.out_dir is not None:  # drop lines of an iteration that did not checkpoint
            with open(trainer.out_dir / "metrics.jsonl", "w") as f:
                f.writelines(json.dumps(m) + "\n" for m in trainer.history)
        return trainer
