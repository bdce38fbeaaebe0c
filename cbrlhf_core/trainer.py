"""Algorithm 1's outer loop over a rollout function and a feedback source.

Each outer iteration k:
  1. inner loop: `steps_per_iter` env steps of Lagrangian SAC on r_phi - lambda c_psi, with
     projected dual steps on lambda (lines 4-6);
  2. feedback: the pairs the algorithm's query selector picks (cbrlhf_core.queries: fresh
     clips of the current policy, or replay clips), labelled by the feedback source; with
     `feedback.mode=async` the iteration does not wait, and uses the labels that arrived;
  3. upper level: steps of the algorithm's upper-level gradient (cbrlhf_core.upper.steps: the
     hypergradient of eq. 7-10 with Proposition 1, or plain Bradley-Terry fits) with
     alpha_k, beta_k ~ 1/sqrt(k) and eps_k = 1/k^2;
  4. relabel the replay buffer, evaluate, log, checkpoint.
The trainer knows neither Ray nor HTTP: services/ passes in a distributed rollout function and an
HTTP feedback source with the same signatures as the in-process ones.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import random
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from cbrlhf_core.algorithms import ALGORITHMS
from cbrlhf_core.checkpoint import load_checkpoint, save_checkpoint
from cbrlhf_core.config import ConfigError, ExperimentConfig, config_text, from_dict, to_dict
from cbrlhf_core.data.replay import ReplayBuffer
from cbrlhf_core.data.trajectory import TrajectoryPair
from cbrlhf_core.device import pick_device
from cbrlhf_core.diagnostics import cost_agreement, label_accuracy, worst_clip_cost
from cbrlhf_core.evaluation import evaluate_policy
from cbrlhf_core.feedback.base import AsyncFeedbackSource, FeedbackSource
from cbrlhf_core.losses import PairBatch
from cbrlhf_core.lower.sac import Actor, LagrangianSAC
from cbrlhf_core.models.networks import StateActionModel
from cbrlhf_core.queries import QueryContext, RolloutFn, make_query_strategy, pairs_to_batch
from cbrlhf_core.rollout import LocalRollout, make_experiment_env
from cbrlhf_core.upper.rollout_scores import clip_score_sums, select_points
from cbrlhf_core.upper.steps import make_upper_step
from cbrlhf_core.upper.successor import SuccessorCritic, last_layer_params, successor_score_sums

log = logging.getLogger("cbrlhf.trainer")


def unanswered_warning(metrics: dict) -> str | None:
    """What to say about an iteration's metrics whose queries got no label (none: they got
    some, or none was asked yet); the trainer logs it, and `cbrlhf run` shows it."""
    waited_on = int(metrics.get("labels/none_arrived", 0))
    if not waited_on:
        return None
    return (f"iteration {metrics['iteration']}: no label arrived for the {waited_on} queries "
            f"waiting ({int(metrics['labels/used'])} labels so far)")


def knn_entropy_reward(obs: torch.Tensor, reference: torch.Tensor, k: int = 5) -> torch.Tensor:
    """PEBBLE's unsupervised reward: log distance to the k-th nearest stored state (a particle
    estimate of state entropy), which pushes the policy to visit new states."""
    dist = torch.cdist(obs, reference)
    kth = dist.topk(min(k + 1, reference.shape[0]), largest=False).values[:, -1]
    return torch.log(kth + 1.0)


class Trainer:
    """One experiment: Algorithm 1 for the algorithm `cfg.algorithm` names.

    Args:
        cfg: the whole configuration (validated here).
        feedback: labels pairs: the in-process synthetic oracle, or the HTTP source of the
            labeling service (services/trainer/feedback.py).
        rollout: clips of the current actor from (actor weights, policy version, seeds); the
            default rolls them out in this process, services/ passes Ray workers.
        out_dir: where metrics.jsonl, tensorboard/ and checkpoint.pt go after every outer
            iteration, and config.yaml (the settings in force) when a run starts (none:
            nothing is written).
        on_iteration: called with each iteration's metrics (progress bars, the API).
        tensorboard: also log every metric to TensorBoard in out_dir/tensorboard.

    `run()` runs the remaining iterations; `Trainer.resume(checkpoint, ...)` continues a run
    exactly where its last checkpoint left it.
    """

    def __init__(self, cfg: ExperimentConfig, feedback: FeedbackSource,
                 rollout: RolloutFn | None = None, out_dir: str | Path | None = None,
                 on_iteration: Callable[[dict], None] | None = None, tensorboard: bool = True):
        self.cfg = cfg.validate()
        self.spec = ALGORITHMS[cfg.algorithm]
        self.feedback = feedback
        self.out_dir = Path(out_dir) if out_dir else None
        self.on_iteration = on_iteration
        self.tensorboard = tensorboard and self.out_dir is not None
        self._tb = None  # the SummaryWriter, opened with the first iteration's metrics
        self.device = pick_device(cfg.device)
        if cfg.torch_threads > 0:
            torch.set_num_threads(cfg.torch_threads)
        random.seed(cfg.seed)
        np.random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)

        margin = cfg.lagrange.threshold_margin
        # the ground-truth bound trains on the simulator's cost at a tighter threshold
        self.env = make_experiment_env(cfg, training_cost=cfg.cost.spec(cfg.env, 1 - margin)
                                       if margin > 0 and self.spec.ground_truth else None)
        self.eval_envs: list = []  # evaluation never touches the training episode; lockstep
        obs_dim = self.env.observation_space.shape[0]
        act_dim = self.env.action_space.shape[0]
        nq, nv = (len(x) for x in self.env.get_state())
        self.nq = nq
        low, high = self.env.action_space.low, self.env.action_space.high
        # without a constraint lambda stays 0 and nothing reads Q_c: no cost critic to learn
        self.sac = LagrangianSAC(obs_dim, act_dim, cfg.sac, cfg.lagrange, low, high, self.device,
                                 cost_critic=self.spec.lagrangian)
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
        """The iteration whose query each label answers: its clips' policy version, for
        clips of the current policy."""
        self.pending: dict[str, TrajectoryPair] = {}
        """Async feedback: the pairs asked whose labels may still come, by key."""
        if cfg.feedback.mode == "async" and not isinstance(feedback, AsyncFeedbackSource):
            raise ConfigError(f"feedback.mode 'async' needs a source that takes queries without "
                              f"waiting (the labeling service: `cbrlhf run`); "
                              f"{type(feedback).__name__} answers synchronously")
        if (cfg.feedback.wait_first_label and cfg.feedback.mode == "async"
                and not hasattr(feedback, "wait_for_labels")):
            raise ConfigError(f"feedback.wait_first_label in async mode needs a source that can "
                              f"wait for a label (the labeling service: `cbrlhf run`); "
                              f"{type(feedback).__name__} cannot")
        self.rollout = rollout or LocalRollout(
            cfg, lambda: Actor(obs_dim, act_dim, cfg.sac.hidden, low, high))
        self.iteration = 0
        self.env_steps = 0
        self.episodes = 0
        self.labels_used = 0
        self.history: list[dict] = []
        self.unsupervised_steps = (cfg.unsupervised_steps if cfg.unsupervised_steps >= 0 else
                                   (cfg.steps_per_iter if self.spec.unsupervised_pretrain
                                    else 0))
        # the algorithm's two strategies: which pairs are labelled, and the upper-level step
        strategy = (self.spec.queries if cfg.feedback.queries == "auto"
                    else cfg.feedback.queries)
        self.queries = None if strategy == "none" else make_query_strategy(
            strategy, QueryContext(cfg, self.rollout, self.sac.actor, self.buffer, self.rng,
                                   self.reward_model, self.cost_model, self.device,
                                   fitted=lambda: self.labels is not None))
        self.upper_step = None
        self.successors: dict[str, SuccessorCritic] = {}
        # upper.bilevel=off: a hypergradient step becomes the Bradley-Terry fit (the ablation)
        step_kind = self.spec.upper_step
        if step_kind == "hypergradient" and not cfg.upper.bilevel:
            step_kind = "bradley-terry"
        if step_kind != "none":
            est = cfg.upper.score_estimator
            est = self.spec.score_estimator if est == "auto" else est
            score_sums = None
            if est == "successor" and step_kind == "hypergradient":
                # M of each learned model's last layer, fitted beside SAC's critics
                for name, m in (("reward", self.reward_model), ("cost", self.cost_model)):
                    if m is not None:
                        self.successors[name] = SuccessorCritic(
                            m, self.sac.actor, cfg.sac.gamma, cfg.upper.successor_hidden,
                            cfg.upper.successor_lr, cfg.sac.tau, self.device,
                            cfg.upper.successor_head)
                score_sums = lambda fresh, k: successor_score_sums(  # noqa: E731
                    self.successors, fresh, cfg.upper.action_samples)
            if est == "rollout" and step_kind == "hypergradient":
                if not hasattr(self.rollout, "score_differences"):
                    raise ConfigError(
                        f"upper.score_estimator 'rollout' needs a rollout backend that "
                        f"simulates from stored states; {type(self.rollout).__name__} does not")
                score_sums = self._rollout_score_sums
            self.upper_step = make_upper_step(
                step_kind, reward_model=self.reward_model,
                cost_model=self.cost_model, sac=self.sac, cfg=cfg.upper, gamma=cfg.sac.gamma,
                score_estimator=est, j_c_hat=self._j_c_hat,
                reward_fit=cfg.reward_model.ensemble_fit, cost_fit=cfg.cost_model.ensemble_fit,
                score_sums=score_sums,
                # lambda* differentiated for the constraint the dual step drives (D1)
                constraint_windows=(
                    (lambda: self.buffer.worst_windows(
                        cfg.lagrange.window_steps, cfg.feedback.clip_length, cfg.sac.gamma))
                    if cfg.lagrange.estimator == "clips-worst" else None))

    # ------------------------------------------------------------------ helpers
    def _upper_optimizer(self, model: torch.nn.Module, lr: float) -> torch.optim.Optimizer:
        if self.cfg.upper.optimizer == "sgd":
            return torch.optim.SGD(model.parameters(), lr=lr)
        return torch.optim.Adam(model.parameters(), lr=lr)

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

    def _rollout_score_sums(self, fresh: PairBatch, k: int) -> dict[str, torch.Tensor]:
        """The fresh clips' last-layer score sums by counterfactual rollouts from their stored
        MuJoCo states (upper/rollout_scores.py), simulated by the rollout backend: in this
        process, or on the Ray rollout workers."""
        up = self.cfg.upper
        models = [(p, m) for p, m in (("r", self.reward_model), ("c", self.cost_model))
                  if m is not None]
        seed = int(np.random.SeedSequence([self.cfg.seed, k, 1]).generate_state(1)[0])
        chosen = select_points(fresh, self.nq, up.rollout_points, seed)
        actor = {n: t.detach().cpu() for n, t in self.sac.actor.state_dict().items()}
        values = self.rollout.score_differences(
            actor, [copy.deepcopy(m).cpu() for _, m in models], chosen.points,
            gamma=self.cfg.sac.gamma, horizon=up.rollout_horizon, rollouts=up.rollout_count)
        sums = torch.as_tensor(clip_score_sums(chosen, values), dtype=torch.float32,
                               device=self.device)
        n, out, start = len(fresh), {}, 0
        for part, m in models:
            dim = sum(p.numel() for p in last_layer_params(m))
            out[f"score_{part}0"] = sums[:n, start:start + dim]
            out[f"score_{part}1"] = sums[n:, start:start + dim]
            start += dim
        return out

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
        return sum(self.cfg.sac.gamma**h for h in range(self.cfg.feedback.clip_length))

    def _ends_for_violation(self, cost: float) -> bool:
        """`lagrange.terminate_on_violation`: whether this step ends its episode, on the
        algorithm's own cost signal (`cost`: the simulator's for the ground-truth bound; the
        learned model's, once a label has fitted it, for the others, with
        `lagrange.learned_termination` only)."""
        lc = self.cfg.lagrange
        if not (lc.terminate_on_violation and self.spec.lagrangian):
            return False
        if self.spec.ground_truth:
            return cost > 0
        return lc.learned_termination and self.labels is not None and cost > 0

    @property
    def _reward_unfitted(self) -> bool:
        """`feedback.wait_first_label` and no label yet: the policy must not train on the
        learned reward, which nothing has fitted."""
        return self.cfg.feedback.wait_first_label and self.spec.uses_labels and self.labels is None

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
        ep_step, dual_jc, capped, pretraining, terminations = 0, [], 0, 0, 0
        for _ in range(cfg.steps_per_iter):
            if self.env_steps < cfg.sac.learning_starts:
                action = self.env.action_space.sample()
            else:
                action = self.sac.act(obs)
            q, v = self.env.get_state()
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            r_hat, c_hat = self._step_values(obs, action, reward,
                                             info.get("training_cost", info["cost"]))
            ended = self._ends_for_violation(c_hat)
            terminated = terminated or ended
            terminations += ended
            self.buffer.add(obs=obs, act=action, next_obs=next_obs, done=float(terminated),
                            r_gt=reward, c_gt=info["cost"], r_hat=r_hat, c_hat=c_hat,
                            penalty=cfg.lagrange.termination_penalty if ended else 0.0,
                            qpos=q, qvel=v, episode=self.episodes, step=ep_step,
                            policy_version=k - 1)  # the actor of version k - 1, learning
            self.env_steps += 1
            ep_step += 1
            obs = next_obs
            if terminated or truncated:
                self.episodes += 1
                ep_step = 0
                obs, _ = self.env.reset()
                self.start_obs.append(obs)
                self.start_obs = self.start_obs[-cfg.lagrange.start_states:]
            pretraining_step = self.env_steps <= self.unsupervised_steps and self.labels is None
            if self.env_steps >= cfg.sac.learning_starts and (
                    pretraining_step or not self._reward_unfitted):
                for _ in range(cfg.sac.updates_per_step):
                    batch = self.buffer.sample(cfg.sac.batch_size)
                    if pretraining_step:
                        batch = batch._replace(rew=knn_entropy_reward(
                            batch.next_obs, self.buffer.sample_obs(512)))
                        pretraining += 1
                    self.sac.update(batch)
                    if self.labels is not None:  # M of a fitted model (none before labels)
                        for critic in self.successors.values():
                            critic.update(batch)
            if (self._dual_active and self.env_steps >= cfg.sac.learning_starts
                    and self.env_steps % cfg.lagrange.every == 0):
                j_c = self._j_c_hat()
                self.sac.dual_update(j_c / self._clip_discount_mass)
                dual_jc.append(j_c)
                capped += int(self.sac.lambda_capped)
        out = {f"{k}": float(v) for k, v in self.sac.metrics.items()}
        out.update({f"upper/successor_td_{name}": c.last_loss for name, c in self.successors.items()})
        if cfg.lagrange.terminate_on_violation:
            out["lagrange/violation_terminations"] = float(terminations)
        out.update({"lagrange/lambda": self.sac.lam, "lagrange/cap_binds": float(capped),
                    "train/alpha": self.sac.alpha, "train/unsupervised_updates": float(pretraining)})
        if dual_jc:
            out["lagrange/j_c_hat"] = float(np.mean(dual_jc))
        return out

    # ------------------------------------------------------------------ 2. feedback
    def _feedback(self, k: int, metrics: dict) -> tuple[int, PairBatch, torch.Tensor]:
        """(pairs asked, the labels that arrived as rows, the iteration each one's query was
        asked in). Sync: the iteration's pairs and their labels. Async: the labels that
        arrived since the last iteration, for any pending pair; then stale unstarted queries
        of the current policy are withdrawn and the queue is topped up to its bound (the
        last iteration asks nothing: no update would use the answers); with
        `feedback.wait_first_label`, an iteration before any label then waits for one."""
        fb = self.cfg.feedback
        if self.queries is None:
            return 0, pairs_to_batch([], [], fb.clip_length, self.device), self.label_iteration[:0]
        if fb.mode == "sync":
            started = time.perf_counter()
            pairs = self.queries(k)
            metrics["time/feedback_queries_s"] = time.perf_counter() - started
            metrics.update(self.queries.last_metrics)  # what the selector measured
            labels = self.feedback.label(pairs, k) if pairs else []
            arrived = pairs_to_batch(pairs, labels, fb.clip_length, self.device)
            self._note_unanswered(len(pairs), len(arrived), metrics)
            return len(pairs), arrived, torch.full((len(arrived),), k, dtype=torch.int64)
        waited_on = len(self.pending)
        labels = self.feedback.collect()
        waiting = self.feedback.pending()
        last = k == self.cfg.iterations
        stale = [key for key in waiting if last or (
            self.spec.queries == "current-policy"
            and k - self.pending[key].iteration >= fb.max_staleness)]
        withdrawn = set(self.feedback.withdraw(stale, keep_started=not last)) if stale else set()
        if last and stale:  # what was answered before the cancel is stored: it counts
            labels += self.feedback.collect()
        asked = dict(self.pending)  # the pairs an answer may be for
        self._keep_pending()
        room = 0 if last else fb.pending_bound - len(self.pending)
        started = time.perf_counter()
        pairs = self.queries(k, min(fb.pairs_per_iter, room)) if room > 0 else []
        metrics["time/feedback_queries_s"] = time.perf_counter() - started
        if pairs:
            metrics.update(self.queries.last_metrics)
            self.feedback.submit(pairs, k)
            self.pending.update({p.pair_key: p for p in pairs})
            asked.update(self.pending)
        labels = [lab for lab in labels if lab.pair_key in asked and not lab.empty]
        if fb.wait_first_label and self.labels is None and not labels and self.pending:
            labels = self._wait_first_label(k, asked)
            self._keep_pending()
        arrived = pairs_to_batch(list(asked.values()), labels, fb.clip_length, self.device)
        asked_at = torch.tensor([asked[lab.pair_key].iteration for lab in labels],
                                dtype=torch.int64)
        metrics.update({"labels/pending": float(len(self.pending)),
                        "labels/withdrawn": float(len(withdrawn))})
        if len(labels):
            metrics["labels/staleness_mean"] = float((k - asked_at).double().mean())
        self._note_unanswered(waited_on, len(labels), metrics)
        return len(pairs), arrived, asked_at

    def _keep_pending(self) -> None:
        """Keep the pairs the source still waits on."""
        waiting = set(self.feedback.pending())
        self.pending = {key: p for key, p in self.pending.items() if key in waiting}

    def _wait_first_label(self, k: int, asked: dict[str, TrajectoryPair]) -> list:
        """`feedback.wait_first_label`: block until an answer to one of the asked pairs has
        arrived, however long that takes (the source reports its progress meanwhile), or until
        nothing is left to answer."""
        log.warning("iteration %d: waiting for the first label before the policy trains on "
                    "the learned reward (%d queries asked)", k, len(self.pending))
        labels: list = []
        while not labels and self.feedback.pending():
            labels = [lab for lab in self.feedback.wait_for_labels()
                      if lab.pair_key in asked and not lab.empty]
        return labels

    def _note_unanswered(self, waited_on: int, received: int, metrics: dict) -> None:
        """`labels/none_arrived`: the queries the iteration waited on when no label came (0
        when one did, or when nothing had been asked yet), with a warning, since a run
        nobody labels trains on a reward no label has fitted."""
        metrics["labels/none_arrived"] = float(waited_on if received == 0 else 0)
        warning = unanswered_warning({**metrics, "labels/used": self.labels_used})
        if warning:
            log.warning(warning)

    def _score_window_labels(self, k: int) -> PairBatch:
        """The labels the hypergradient's score terms may use, which assume clips of the
        current policy: those asked at most `feedback.max_staleness` policy versions ago in
        async, and this iteration's own in sync. Their clips are the current policy's only
        for the algorithms that query it (parl, cb-rlhf); the others have no score terms."""
        fb = self.cfg.feedback
        limit = fb.max_staleness if fb.mode == "async" else 0
        recent = self.label_iteration >= k - limit
        return self.labels.index(recent.nonzero().squeeze(-1))

    # ------------------------------------------------------------------ 3. upper level
    def _upper_update(self, k: int, fresh: PairBatch) -> dict:
        """`upper.updates_per_iter` steps of the algorithm's upper-level gradient
        (self.upper_step) on minibatches of the labels, with alpha_k, beta_k = alpha_0/sqrt(k),
        beta_0/sqrt(k) and eps_k = 1/k^2 (Theorem 1)."""
        cfg = self.cfg.upper
        for opt, lr0 in ((self.reward_opt, cfg.reward_lr), (self.cost_opt, cfg.cost_lr)):
            if opt is not None:
                for group in opt.param_groups:
                    group["lr"] = lr0 / math.sqrt(k)
        window = self.labels
        if cfg.label_window > 0:
            keep = (self.label_iteration > k - cfg.label_window).nonzero().squeeze(-1)
            if len(keep):  # no label arrived in the window (e.g. timeouts): use them all
                window = self.labels.index(keep)
        self.upper_step.prepare(fresh, eps=1.0 / k**2, iteration=k)
        mean, std = self.buffer.obs_stats()
        for model, mc in ((self.reward_model, self.cfg.reward_model),
                          (self.cost_model, self.cfg.cost_model)):
            if model is not None and mc.normalize_obs:
                model.set_normalization(mean, std)
        optimizers = [opt for opt in (self.reward_opt, self.cost_opt) if opt is not None]
        sums: dict[str, float] = {}
        per_step = min(cfg.batch_pairs, len(window))
        shape = ((per_step,) if self.upper_step.minibatches == 1
                 else (self.upper_step.minibatches, per_step))  # one per member (steps.py)
        for _ in range(cfg.updates_per_iter):
            idx = torch.randint(0, len(window), shape)
            for opt in optimizers:
                opt.zero_grad(set_to_none=True)
            stats = self.upper_step.gradients(window.index(idx))
            for opt in optimizers:
                opt.step()
            for name, v in stats.items():
                sums[name] = sums.get(name, 0.0) + v
        # losses averaged over the iteration's steps; norms and branch data from the last step
        out = {f"upper/{name}": v / cfg.updates_per_iter for name, v in sums.items()}
        out.update(self.upper_step.summary(cfg.updates_per_iter))
        out["upper/eps_k"] = 1.0 / k**2
        return out

    # ------------------------------------------------------------------ the outer loop
    def outer_iteration(self, k: int) -> dict:
        t0 = time.perf_counter()
        metrics: dict = {"iteration": k}
        metrics.update(self._inner_loop(k))
        t_inner = time.perf_counter()
        asked, arrived, asked_at = self._feedback(k, metrics)
        if hasattr(self.feedback, "round_metrics"):  # e.g. the HTTP source's timings
            metrics.update(self.feedback.round_metrics())
        self.labels_used += len(arrived)
        first_labels = len(arrived) > 0 and self.labels is None
        if len(arrived):
            # held-out accuracy: the models have not been fitted to these answers yet
            metrics.update(label_accuracy(arrived, self.reward_model, self.cost_model,
                                          self.cfg.sac.gamma))
            self.labels = arrived if self.labels is None else self.labels.concat(arrived)
            self.label_iteration = torch.cat([self.label_iteration, asked_at])
        t_feedback = time.perf_counter()
        if (first_labels and self.unsupervised_steps > 0
                and self.cfg.reset_critic_after_unsupervised):
            # the first labels end state-entropy pre-training: the critics valued the entropy
            # reward; B-Pref starts them afresh for r_phi (the replay is relabelled below)
            self.sac.reset_critics()
            metrics["train/critic_reset"] = 1.0
        if self.labels is not None:
            in_window = self._score_window_labels(k)
            metrics["labels/score_window"] = float(len(in_window))
            metrics.update(self._upper_update(k, in_window))
            self._relabel()
        t_upper = time.perf_counter()
        metrics.update({"env_steps": self.env_steps, "labels/used": self.labels_used,
                        "labels/received": len(arrived), "labels/asked": asked})
        if self.spec.lagrangian:
            metrics["diag/train_j_c_hat"] = self._j_c_hat()
            metrics["diag/train_j_c_gt"] = self._j_c_hat("c_gt")  # the same measure, true cost
        if k % self.cfg.eval.every == 0 or k == self.cfg.iterations:
            metrics.update(self._evaluate(k))
        metrics.update({"time/inner_s": t_inner - t0, "time/feedback_s": t_feedback - t_inner,
                        "time/upper_s": t_upper - t_feedback,
                        "time/iteration_s": time.perf_counter() - t0})
        self.iteration = k
        self.history.append(metrics)
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            # the file is the history: a run's first iteration starts it afresh, so the lines
            # of an interrupted start that never checkpointed are not kept before it
            first = len(self.history) == 1
            with open(self.out_dir / "metrics.jsonl", "w" if first else "a") as f:
                f.write(json.dumps(metrics) + "\n")
            self._log_tensorboard(metrics)
            self.save(self.out_dir / "checkpoint.pt")
        if self.on_iteration is not None:
            self.on_iteration(metrics)
        return metrics

    def _evaluate(self, k: int) -> dict:
        """The policy's evaluation (evaluation.evaluate_policy), and how well the learned cost
        tells the evaluation episodes' violations apart."""
        ev = self.cfg.eval
        count = (ev.final_episodes if k == self.cfg.iterations and ev.final_episodes > 0
                 else ev.episodes)
        out, episodes = evaluate_policy(self.eval_envs, self.sac.actor, self.cfg, count, k,
                                        sampled=ev.sampled)
        if self.cost_model is not None:
            learned = [worst_clip_cost(self.cost_model, e.obs, e.actions,
                                       self.cfg.feedback.clip_length, self.cfg.sac.gamma,
                                       self.device) for e in episodes]
            out.update(cost_agreement(np.asarray(learned), np.asarray([e.cost for e in episodes])))
        return out

    def _log_tensorboard(self, metrics: dict) -> None:
        if not self.tensorboard:
            return
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.out_dir / "tensorboard"))
        k = metrics["iteration"]
        for name, value in metrics.items():
            if isinstance(value, int | float) and not isinstance(value, bool):
                self._tb.add_scalar(name, value, k)
        self._tb.flush()

    def run(self) -> list[dict]:
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "config.yaml").write_text(config_text(self.cfg))
        for k in range(self.iteration + 1, self.cfg.iterations + 1):
            self.outer_iteration(k)
        return self.history

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        self.env.close()
        for env in self.eval_envs:
            env.close()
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
            "label_iteration": self.label_iteration, "pending": self.pending,
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state(),
                    "python": random.getstate(), "np_global": np.random.get_state()},
            # e.g. the HTTP source's label cursor: saved with the models it produced, so a
            # resumed iteration reads exactly the labels the interrupted one did
            "feedback": (self.feedback.state_dict() if hasattr(self.feedback, "state_dict")
                         else None),
            "successors": {name: c.state_dict() for name, c in self.successors.items()},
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
        self.pending = dict(state.get("pending", {}))
        self.rng.bit_generator.state = state["rng"]["numpy"]
        torch.set_rng_state(state["rng"]["torch"])
        random.setstate(state["rng"]["python"])
        np.random.set_state(state["rng"]["np_global"])
        for name, critic in self.successors.items():
            critic.load_state_dict(state["successors"][name])
        if state.get("feedback") is not None and hasattr(self.feedback, "load_state_dict"):
            self.feedback.load_state_dict(state["feedback"])

    @classmethod
    def resume(cls, path: str | Path, feedback: FeedbackSource, rollout: RolloutFn | None = None,
               out_dir: str | Path | None = None, config: ExperimentConfig | None = None,
               **kwargs) -> Trainer:
        """The run of checkpoint `path`, where it left off; `config` replaces the checkpoint's
        settings, as `checkpoint.open_run_dir` resolved them (e.g. more steps)."""
        state = load_checkpoint(path)
        trainer = cls(config or from_dict(state["config"]), feedback, rollout, out_dir, **kwargs)
        trainer.load_state_dict(state)
        if trainer.out_dir is not None:  # drop lines of an iteration that did not checkpoint
            with open(trainer.out_dir / "metrics.jsonl", "w") as f:
                f.writelines(json.dumps(m) + "\n" for m in trainer.history)
        return trainer
