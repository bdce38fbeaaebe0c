"""Typed configuration: the one place where every setting and its default lives.

Defaults follow the paper (appendix A.10) where it gives a value; the choices it leaves open are
documented on the field. `preset()` gives named configurations (``paper``, ``demo``, ``test``) and
`apply_overrides()` sets nested fields from ``key=value`` strings (``sac.lr=3e-4``), which is how
the command line reaches every field without a flag per field.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A setting has a value that cannot work; the message says which and why."""


@dataclass
class CostConfig:
    kind: str = "paper"
    """"paper": the paper's per-step cost (appendix A.10); "velocity": Safety-Gymnasium's
    binary forward-velocity cost."""
    threshold: float | None = None
    """Per-quantity threshold; None takes the task's default for `kind`."""
    quantity: str | None = None
    """Which physical quantity the paper cost reads (task-dependent); None = task default."""

    def spec(self, task: str, scale: float = 1.0):
        """The environment's CostSpec for `task`, validated and with its defaults filled in
        (raises ConfigError with the reason); `scale` multiplies its threshold (the training
        cost of `lagrange.threshold_margin`)."""
        import dataclasses

        from cbrlhf_core.envs import CostSpec

        try:
            spec = CostSpec(kind=self.kind, threshold=self.threshold,
                            quantity=self.quantity).resolve(task)
        except ValueError as e:
            raise ConfigError(f"cost: {e}") from None
        return spec if scale == 1.0 else dataclasses.replace(spec, threshold=spec.threshold * scale)


@dataclass
class SACConfig:
    """Lower level: soft actor-critic on r_phi - lambda * c_psi with a separate cost critic."""

    hidden: tuple[int, ...] = (256, 256)
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)
    batch_size: int = 100
    gamma: float = 0.99
    tau: float = 0.005
    """Polyak factor of the target critics."""
    target_update_every: int = 1
    """Critic target update period in gradient steps. The paper's table lists 10 (the `paper`
    preset keeps it); 1 is the default because with 10 the same ground-truth SAC reached a
    HalfCheetah return of ~700 after 20k env steps instead of ~2,250 (docs/studies/learning.md)."""
    init_temperature: float = 0.2
    learn_temperature: bool = True
    buffer_size: int = 1_000_000
    learning_starts: int = 1000
    """Env steps of uniformly random actions before the first update."""
    updates_per_step: int = 1
    flush_denormal: bool = True
    """Flush float subnormals (below 1.2e-38) to zero in this process (x86 FTZ/DAZ): they
    appear in the Adam moments and activations as training goes on and make a CPU update
    ~20 % slower (docs/benchmarks.md); their value is far below anything SAC can resolve."""


# Algorithm 1's lower level: its dual step on whole episodes
_ALGORITHM_1 = {"lr": 0.05, "terminate_on_violation": False, "termination_penalty": 0.0}
KIND_SETTINGS: dict[str, dict[str, Any]] = {
    "dual-ascent": _ALGORITHM_1,
    "pid": _ALGORITHM_1,
    # chosen on tuning seeds 100-102 (docs/results/lower-level-tuning.md)
    "early-termination": {"lr": 0.15, "terminate_on_violation": True,
                          "termination_penalty": 10.0},
}
"""What each lower-level strategy (`lagrange.kind`) brings with it, where not given too."""
DEFAULT_KIND = "early-termination"


@dataclass
class LagrangeConfig:
    """Projected dual steps lambda <- clip(lambda + omega * J_c_hat, 0, lambda_max) (alg. 1 l.5)."""

    init: float = 0.0
    lr: float = KIND_SETTINGS[DEFAULT_KIND]["lr"]
    """omega: the dual step size, per unit of per-step cost: the step is omega * J_c_hat /
    sum_{h<L} gamma^h (J_c_hat of an L-step clip over its discount mass), so that omega means
    the same for every clip length and for the learned and the simulator's cost."""
    every: int = 100
    """Env steps between dual steps."""
    lambda_max: float = 100.0
    """Cap for lambda; an infeasible learned cost would otherwise send it to infinity."""
    start_states: int = 256
    """Number of stored episode-start observations used to estimate J_c(pi) with the cost critic
    (`estimator="critic"`)."""
    estimator: str = "clips-worst"
    """How J_c_hat(pi) of the dual step is measured (docs/studies/learning.md, "where J_c is measured"):
    "clips-worst": on the policy's own recent transitions, the discounted cost of every
    clip-length window (the unit the z-labels calibrate: J_c(clip) > 0 means "violates"), the
    worst window per episode, averaged over episodes -- an episode is safe iff its worst clip is,
    which is what the evaluation's violation rate counts; "clips-mean": the mean window instead;
    "critic": the cost critic at stored episode-start states (the literal reading of eq. 1,
    blind to costs incurred after the first ~1/(1-gamma) steps and lagging every cost relabel)."""
    window_steps: int = 2000
    """Recent env steps read by the "clips-*" estimators."""
    kind: str = DEFAULT_KIND
    """The lower level's strategy (cbrlhf_core/lower/dual.py): "dual-ascent" is Algorithm 1 as
    written, its projected dual step on whole episodes; "pid" the PID Lagrangian of Stooke et
    al. (2020); "early-termination" dual ascent at a 3x step whose training episodes end at
    their first violating step, with a penalty, where the cost is the simulator's (the
    learned-cost algorithms end none: learned_termination; docs/results/lower-level.md).
    Setting the kind also sets lr, terminate_on_violation and termination_penalty to the
    kind's values (KIND_SETTINGS) unless they are given too."""
    margin: float = 0.0
    """Train against J_c <= -margin (per-step cost units) instead of J_c <= 0: a buffer from
    the boundary, for a signed cost such as the learned c_psi. On a cost that is never
    negative (the simulator's hinge, which the ground-truth bound reads) J_c <= -margin cannot
    hold and lambda rises for ever: there, use threshold_margin."""
    threshold_margin: float = 0.0
    """The ground-truth bound's margin: it trains on the simulator's cost at the threshold
    times (1 - threshold_margin), and is evaluated at the threshold, so that the policy keeps a
    buffer where a hinge cost is tiny but still counts as a violation. Algorithms that learn
    their cost never read the simulator's."""
    pid_kp: float = 1.0
    """PID: lambda per unit of (smoothed) per-step cost above the threshold."""
    pid_ki: float = 0.05
    """PID: the integral's step per unit of cost (dual ascent's omega)."""
    pid_kd: float = 1.0
    """PID: lambda per unit rise of the smoothed cost between two dual steps."""
    pid_smoothing: float = 0.9
    """PID: the exponential average of J_c_hat the P and D terms read (0 = none)."""
    cost_critics: int = 1
    """Cost critics Q_c in the ensemble, each fitted to its own target."""
    cost_ucb: float = 0.0
    """k of the conservative cost the actor is penalised by (and the "critic" estimator
    reads): mean + k * std over the cost critics, as CAL (Wu et al. 2024: k = 0.5, 4 critics).
    Needs cost_critics >= 2."""
    terminate_on_violation: bool = KIND_SETTINGS[DEFAULT_KIND]["terminate_on_violation"]
    """End a training episode at its first violating step, on the simulator's cost (the
    ground-truth bound); with learned_termination, also on the learned cost's sign for the
    algorithms that learn their cost. Algorithms without a constraint never terminate."""
    learned_termination: bool = False
    """With terminate_on_violation: end episodes where the learned c_psi(s, a) > 0 (once a
    label has fitted it). Off by default: a cost fitted while every labelled clip violates is
    positive on every step, so every episode ends at its first step and the policy never
    learns (CB-RLHF on Swimmer: 5,000 terminations in 5,000 steps, every iteration;
    docs/results/lower-level-tuning.md)."""
    termination_penalty: float = KIND_SETTINGS[DEFAULT_KIND]["termination_penalty"]
    """With terminate_on_violation: subtracted from the reward of the terminating step."""


@dataclass
class ModelConfig:
    """A reward r_phi(s, a) or cost c_psi(s, a) network."""

    hidden: tuple[int, ...] = (256, 256)
    ensemble: int = 0
    """Members of an ensemble; the model is their mean. 0 = the algorithm's default (PEBBLE's
    disagreement-based query selection uses 3, the others 1)."""
    output: str = "tanh"
    """"tanh" bounds the per-step value to [-1, 1] (as in PEBBLE); "linear" leaves it free."""
    ensemble_fit: str = "members"
    """How an ensemble fits its labels in the Bradley-Terry step: "members" (each member its
    own loss on its own minibatch, as B-Pref: the members' spread then measures uncertainty)
    or "mean" (one loss on the ensemble mean: every member gets the same signal)."""
    normalize_obs: bool = True
    """Standardise observations with the replay buffer's mean and std, refreshed before every
    upper-level update. Beyond the paper: fitted to 150 HalfCheetah labels, it raised the
    learned reward's per-step correlation with the true reward from 0.25 to 0.63 (600 labels:
    0.56 to 0.65; `python bench/reward_fit.py`, docs/studies/learning.md)."""


@dataclass
class UpperConfig:
    """Upper level: fitting r_phi, c_psi to the labels (eq. 3-5) with hypergradients (eq. 7-10)."""

    reward_lr: float = 3e-4
    """alpha_0: alpha_k = alpha_0 / sqrt(k)."""
    cost_lr: float = 3e-4
    """beta_0: beta_k = beta_0 / sqrt(k)."""
    optimizer: str = "adam"
    """"sgd" is the paper's plain step; "adam" rescales it per parameter (same 1/sqrt(k) decay)."""
    updates_per_iter: int = 50
    """Upper-level gradient steps per outer iteration (`steps_per_iter` counts env steps)."""
    batch_pairs: int = 64
    """Labelled pairs per upper-level gradient step (direct term of grad F)."""
    score_estimator: str = "auto"
    """How the f-weighted score terms of grad F are estimated for neural r/c (algorithm.md s.4):
    "lambda-only" drops the terms through phi and psi and keeps only the path through lambda
    (which needs just the cost critic) -- a truncation, not an unbiased estimate; "mc" adds
    Monte-Carlo successor gradients along the clip (biased: docs/studies/hypergradient-estimators.md);
    "successor" learns M for the last layers of r_phi and c_psi with a successor-gradient
    critic (cbrlhf_core.upper.successor), exact up to its fit there, the other layers keep
    only the direct term; "rollout" estimates the same last-layer terms by counterfactual
    rollouts from the clips' stored MuJoCo states (cbrlhf_core.upper.rollout_scores; on the
    Ray rollout workers in `cbrlhf run`), unbiased up to its horizon and costly; "auto" = the
    algorithm's default (lambda-only: on MuJoCo the others' measured error is no lower, see
    docs/studies/hypergradient-estimators.md). Algorithms without a hypergradient ignore it."""
    successor_hidden: tuple[int, ...] = (256, 256)
    """Hidden layers of the successor-gradient critic (score_estimator=successor)."""
    successor_lr: float = 3e-4
    """Its Adam step size; it takes one TD step per SAC update, with SAC's Polyak factor."""
    successor_head: str = "full"
    """What the successor critic's network learns: "full" = M(s,a); "next" = E[M(s',a')], with
    M = grad r + gamma x that, so the first step of M - E M is exact; "dueling" = the same as
    V(s) + A(s,a) - E A(s,a'), two networks (upper/successor.py)."""
    rollout_points: int = 4
    """score_estimator=rollout: steps of each fresh clip the score sum is estimated from
    (drawn uniformly, reweighted to the clip's length: unbiased)."""
    rollout_count: int = 16
    """score_estimator=rollout: pairs of common-random-number rollouts per step."""
    rollout_horizon: int = 200
    """score_estimator=rollout: steps per rollout; gamma^horizon of M's tail is left out."""
    action_samples: int = 8
    """Actions sampled per visited state for A_c and Var_a Q_c."""
    curvature_floor: float = 1e-6
    """Lower bound on d2G/dlambda2 before inverting it (logged when it binds)."""
    indirect_ratio_max: float = 1.0
    """Bound on the path through lambda* of eq. 7-8 (grad lambda* * dF/dlambda), summed over
    the iteration's `updates_per_iter` steps, as a multiple of ||grad F|| of one step (inf = the
    paper's formula unbounded). Algorithm 1 takes one hypergradient step per outer iteration;
    here the direct term is fitted in many steps while the path through lambda* -- a
    linearisation at the current policy, from one batch of fresh pairs -- is spread over them:
    each step gets at most indirect_ratio_max / updates_per_iter of ||grad F||. Unbounded it
    reached 8x (phi) and 320x (psi) ||grad F|| on HalfCheetah; bounded at 1x per step it
    still pushed the same direction 100 times an iteration and L_r on fresh pairs rose to 10.5
    (docs/studies/learning.md)."""
    label_window: int = 0
    """Outer iterations of labels used by the direct term (0 = all labels so far)."""
    bilevel: bool = True
    """The named ablation, off: an algorithm whose upper step is a hypergradient (CB-RLHF,
    PARL) fits its models by the Bradley-Terry losses alone -- CB-RLHF minus every
    hypergradient term is Safe RLHF's losses on CB-RLHF's current-policy queries, PARL is
    PEBBLE's reward fit on current-policy queries. Other algorithms ignore it."""
    lambda_path: bool = True
    """The path through lambda* (grad lambda* * dF/dlambda of eq. 7-8): off, the step is
    grad F through pi alone (its score terms by `score_estimator`)."""


@dataclass
class TeacherConfig:
    """Synthetic oracle: the paper's rule plus the B-Pref simulated-teacher family."""

    beta: float = float("inf")
    """Bradley-Terry rationality; inf = deterministic (the paper's oracle)."""
    mistake: float = 0.0
    """Probability of flipping each answer."""
    gamma: float = 1.0
    """Myopic discount: weight gamma^(T-1-t) on step t (1 = not myopic)."""
    skip_threshold: float = 0.0
    """Skip (can't tell) when both clips' reward returns are at most this (0 disables); with
    convention "b-pref" a fraction of the batch's mean clip return (B-Pref's eps_skip)."""
    equal_threshold: float = 0.0
    """Answer "equal" (0.5) when returns are within this margin (0 disables); with convention
    "b-pref" a fraction of the batch's mean clip return (B-Pref's eps_equal)."""
    convention: str = "b-pref"
    """"b-pref" (Lee et al. 2021's code): thresholds relative to the query batch's mean plain
    clip return and read on plain returns, skip withdraws the whole query, an exact reward tie
    goes to the first clip unless the equal teacher says "equal". "absolute": thresholds in
    return units on the (myopic) returns, skip drops y_r only, ties are "equal"
    (docs/algorithm.md section 7)."""


@dataclass
class FeedbackConfig:
    queries: str = "auto"
    """Which pairs are labelled (cbrlhf_core.queries): "auto" = the algorithm's
    ("current-policy" for CB-RLHF and PARL, "replay" for Safe RLHF, "replay-disagreement"
    for PEBBLE), or any strategy registered with register_query_strategy."""
    pairs_per_iter: int = 30
    """Trajectory pairs sent for labelling every outer iteration."""
    clip_length: int = 50
    """Steps per clip (trajectory segment) shown to a labeller."""
    clip_start_max: int = -1
    """A clip of the current policy starts after a seeded 0..clip_start_max unrecorded steps;
    -1 = anywhere in the episode (episode_steps - clip_length). With 200 (the earlier
    default) HalfCheetah's clips showed only the first 250 of 1,000 steps: the models never
    saw the policy running at speed, where it violates (docs/studies/learning.md)."""

    def start_max(self, episode_steps: int) -> int:
        return (episode_steps - self.clip_length if self.clip_start_max < 0
                else self.clip_start_max)
    candidates_factor: int = 10
    """For disagreement-based selection: candidates sampled per selected pair (B-Pref's
    large_batch: 10)."""
    query_ranking: str = "disagreement"
    """How PEBBLE ranks its candidates: "disagreement" (std over the reward ensemble of
    P(tau1 > tau0)) or "entropy" (the members' mean entropy of that preference), B-Pref's two
    samplers. The first query, before any label, is uniform (no fitted model to rank with)."""
    mode: str = "sync"
    """"sync": each outer iteration waits for its labels (or the label timeout), as
    Algorithm 1 does. "async": it never waits -- the queries wait in a bounded queue while the
    inner loop trains on the current r and c, and each upper-level update uses the labels that
    have arrived (docs/pipeline.md has which terms use which labels)."""
    max_pending: int = -1
    """Async: the most pairs waiting for labels at once; each iteration tops the queue up to
    it, never beyond (-1 = pairs_per_iter, one iteration's worth)."""
    max_staleness: int = 1
    """Async: the oldest clips, in policy versions (outer iterations) behind the current
    policy, whose labels enter the hypergradient's score terms, which assume clips of the
    current policy; the direct term uses every label. Sync uses exactly the iteration's own
    clips (staleness 0). Unlabelled queries of the current policy past it are withdrawn to
    make room for fresh ones, unless someone is labelling them."""
    wait_first_label: bool = False
    """Train the policy on the learned reward only once a label has fitted it. Until the
    first label the inner loop collects env steps without updating the policy (PEBBLE's
    state-entropy pre-training aside); an async iteration, having asked its pairs, then waits
    for an answer, however long that takes (the progress bar shows the labels it waits for),
    and a sync one waits as always, up to the label timeout, asking again next iteration
    if none came. Off: the policy trains on the unfitted reward from the start, as Algorithm
    1 does."""
    teacher: TeacherConfig = field(default_factory=TeacherConfig)

    @property
    def pending_bound(self) -> int:
        return self.pairs_per_iter if self.max_pending < 0 else self.max_pending


FEEDBACK_MODES = ("sync", "async")


@dataclass
class EvalConfig:
    episodes: int = 100
    max_steps: int = 1000
    every: int = 1
    """Evaluate every this many outer iterations (the last iteration is always evaluated)."""
    final_episodes: int = 0
    """Episodes of the last iteration's evaluation, the one tables report (0 = `episodes`):
    many there, few for the curve along the way."""
    sampled: bool = True
    """Also evaluate the policy by sampling its actions, as the paper does (`eval_sampled/*`);
    `eval/*` is the deterministic policy (the mean action), which the tables show."""


@dataclass
class ExperimentConfig:
    env: str = "Swimmer"
    algorithm: str = "cb-rlhf"
    seed: int = 0
    total_steps: int = 100_000
    """Environment steps of the lower level over the whole run."""
    steps_per_iter: int = 5_000
    """Environment steps of the inner loop per outer iteration."""
    episode_steps: int = 1000
    """Episode length limit while training."""
    unsupervised_steps: int = -1
    """Env steps of state-entropy pre-training before the first labels; -1 = the algorithm's
    default (PEBBLE: the whole first outer iteration, so that its first query comes right
    after pre-training, as B-Pref asks it, and the actor never trains on a reward model that
    no label has fitted; the others: none)."""
    reset_critic_after_unsupervised: bool = True
    """After state-entropy pre-training, re-initialise the critics (with their targets and
    optimiser moments) when the first labels arrive, as B-Pref does: the pre-trained critics
    value the entropy reward, not r_phi. The actor keeps what it learned."""
    device: str = "auto"
    """"auto" (cuda when available), "cpu" or "cuda"."""
    torch_threads: int = 1
    """torch intra-op threads. A sum over threads is added in another order, so the count is
    part of the result: with a fixed count `train`, `run` and a sweep (whose Ray actors get
    one thread per CPU they hold) log the same numbers. 0 leaves torch's default, which
    differs between a plain process and a Ray actor."""
    plugins: tuple[str, ...] = ()
    """Python modules imported before anything is built, in every process of a run (the Ray
    workers too): where custom costs, tasks, query strategies and algorithms are registered
    (cbrlhf_core.envs.register_cost, register_task, cbrlhf_core.queries.register_query_strategy,
    cbrlhf_core.algorithms.register_algorithm)."""
    cost: CostConfig = field(default_factory=CostConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    lagrange: LagrangeConfig = field(default_factory=LagrangeConfig)
    reward_model: ModelConfig = field(default_factory=ModelConfig)
    cost_model: ModelConfig = field(default_factory=ModelConfig)
    upper: UpperConfig = field(default_factory=UpperConfig)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    @property
    def run_name(self) -> str:
        """The run's directory name wherever runs are stored: `{env}-{algo}-s{seed}`."""
        return run_name(self.env, self.algorithm, self.seed)

    @property
    def iterations(self) -> int:
        return max(1, self.total_steps // self.steps_per_iter)

    def validate(self) -> ExperimentConfig:
        from cbrlhf_core.algorithms import ALGORITHMS

        load_plugins(self.plugins)
        if self.algorithm not in ALGORITHMS:
            raise ConfigError(
                f"unknown algorithm {self.algorithm!r}; choose one of {', '.join(ALGORITHMS)}"
            )
        from cbrlhf_core.queries import query_strategies

        if self.feedback.queries != "auto":
            if ALGORITHMS[self.algorithm].ground_truth:
                raise ConfigError(f"feedback.queries: {self.algorithm} learns from the "
                                  "simulator and asks no queries; leave it 'auto'")
            if self.feedback.queries not in query_strategies():
                raise ConfigError(f"feedback.queries must be 'auto' or one of "
                                  f"{', '.join(query_strategies())}, got "
                                  f"{self.feedback.queries!r}")
        positive = {
            "total_steps": self.total_steps,
            "steps_per_iter": self.steps_per_iter,
            "episode_steps": self.episode_steps,
            "sac.batch_size": self.sac.batch_size,
            "feedback.pairs_per_iter": self.feedback.pairs_per_iter,
            "feedback.clip_length": self.feedback.clip_length,
            "eval.episodes": self.eval.episodes,
            "eval.max_steps": self.eval.max_steps,
            "upper.batch_pairs": self.upper.batch_pairs,
            "upper.action_samples": self.upper.action_samples,
            "upper.rollout_points": self.upper.rollout_points,
            "upper.rollout_count": self.upper.rollout_count,
            "upper.rollout_horizon": self.upper.rollout_horizon,
            "lagrange.every": self.lagrange.every,
        }
        for name, value in positive.items():
            if value <= 0:
                raise ConfigError(f"{name} must be positive, got {value}")
        if self.eval.final_episodes < 0:
            raise ConfigError(f"eval.final_episodes must be 0 (= eval.episodes) or positive, "
                              f"got {self.eval.final_episodes}")
        if self.steps_per_iter > self.total_steps:
            raise ConfigError(
                f"steps_per_iter ({self.steps_per_iter}) exceeds total_steps "
                f"({self.total_steps}): the run would have no complete outer iteration"
            )
        if self.feedback.clip_start_max < -1:
            raise ConfigError("feedback.clip_start_max must be >= 0, or -1 for the whole episode")
        if self.feedback.clip_length > self.episode_steps:
            raise ConfigError("feedback.clip_length must not exceed episode_steps")
        self.cost.spec(self.env)
        if self.upper.score_estimator not in ("auto", *SCORE_ESTIMATORS):
            raise ConfigError(
                f"upper.score_estimator must be one of auto, {', '.join(SCORE_ESTIMATORS)}, "
                f"got {self.upper.score_estimator!r}"
            )
        if self.upper.successor_head not in SUCCESSOR_HEADS:
            raise ConfigError(f"upper.successor_head must be one of {', '.join(SUCCESSOR_HEADS)}, "
                              f"got {self.upper.successor_head!r}")
        if self.upper.optimizer not in ("adam", "sgd"):
            raise ConfigError(f"upper.optimizer must be 'adam' or 'sgd', got {self.upper.optimizer!r}")
        for name, model in (("reward_model", self.reward_model), ("cost_model", self.cost_model)):
            if model.output not in ("tanh", "linear"):
                raise ConfigError(f"{name}.output must be 'tanh' or 'linear'")
            if model.ensemble < 0:
                raise ConfigError(f"{name}.ensemble must be >= 1 (or 0 for the default)")
        for name, model in (("reward_model", self.reward_model), ("cost_model", self.cost_model)):
            if model.ensemble_fit not in ("members", "mean"):
                raise ConfigError(f"{name}.ensemble_fit must be 'members' or 'mean', "
                                  f"got {model.ensemble_fit!r}")
        if self.feedback.query_ranking not in ("disagreement", "entropy"):
            raise ConfigError("feedback.query_ranking must be 'disagreement' or 'entropy', "
                              f"got {self.feedback.query_ranking!r}")
        if self.feedback.mode not in FEEDBACK_MODES:
            raise ConfigError(f"feedback.mode must be 'sync' or 'async', got {self.feedback.mode!r}")
        if self.feedback.max_pending == 0 or self.feedback.max_pending < -1:
            raise ConfigError("feedback.max_pending must be at least 1 (or -1 for pairs_per_iter)")
        if self.feedback.max_staleness < 0:
            raise ConfigError("feedback.max_staleness must be >= 0 (policy versions)")
        if self.feedback.candidates_factor < 1:
            raise ConfigError("feedback.candidates_factor must be at least 1")
        if self.feedback.teacher.convention not in ("b-pref", "absolute"):
            raise ConfigError("feedback.teacher.convention must be 'b-pref' or 'absolute', "
                              f"got {self.feedback.teacher.convention!r}")
        if not 0 <= self.feedback.teacher.mistake <= 1:
            raise ConfigError("feedback.teacher.mistake is a probability in [0, 1]")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.lagrange.estimator not in DUAL_ESTIMATORS:
            raise ConfigError(f"lagrange.estimator must be one of {', '.join(DUAL_ESTIMATORS)}, "
                              f"got {self.lagrange.estimator!r}")
        if self.lagrange.window_steps <= 0:
            raise ConfigError("lagrange.window_steps must be positive")
        if not self.upper.indirect_ratio_max > 0:
            raise ConfigError("upper.indirect_ratio_max must be positive (inf for no bound)")
        if self.lagrange.lambda_max <= 0:
            raise ConfigError("lagrange.lambda_max must be positive")
        if self.lagrange.kind not in DUAL_KINDS:
            raise ConfigError(f"lagrange.kind must be one of {', '.join(DUAL_KINDS)}, "
                              f"got {self.lagrange.kind!r}")
        if not 0 <= self.lagrange.pid_smoothing < 1:
            raise ConfigError("lagrange.pid_smoothing must be in [0, 1)")
        if not 0 <= self.lagrange.threshold_margin < 1:
            raise ConfigError("lagrange.threshold_margin must be in [0, 1): the share of the "
                              f"threshold kept as a buffer, got {self.lagrange.threshold_margin}")
        for name in ("margin", "pid_kp", "pid_ki", "pid_kd", "termination_penalty", "cost_ucb"):
            if getattr(self.lagrange, name) < 0:
                raise ConfigError(f"lagrange.{name} must be >= 0")
        if self.lagrange.cost_critics < 1:
            raise ConfigError("lagrange.cost_critics must be >= 1")
        if self.lagrange.cost_ucb > 0 and self.lagrange.cost_critics < 2:
            raise ConfigError(f"lagrange.cost_ucb={self.lagrange.cost_ucb} reads the spread of "
                              "the cost critics: set lagrange.cost_critics >= 2")
        return self


def run_name(env: str, algo: str, seed: int) -> str:
    return f"{env}-{algo}-s{seed}"


SCORE_ESTIMATORS = ("lambda-only", "mc", "successor", "rollout")
"""Estimators of the f-weighted score terms (cbrlhf_core.upper.estimators)."""
SUCCESSOR_HEADS = ("full", "next", "dueling")
"""What the successor critic's network learns (cbrlhf_core.upper.successor)."""
DUAL_ESTIMATORS = ("clips-worst", "clips-mean", "critic")
DUAL_KINDS = tuple(KIND_SETTINGS)
"""The lower level's strategies (cbrlhf_core.lower.dual)."""


def _paths(value: Any, prefix: str) -> set[str]:
    """The dotted settings a value given at `prefix` sets: {prefix}, or each field of a
    section given as a mapping (`lagrange={"kind": "pid"}` sets `lagrange.kind`)."""
    if isinstance(value, dict):
        return {p for k, v in value.items() for p in _paths(v, f"{prefix}.{k}")}
    return {prefix}


def _kind_settings(lagrange: LagrangeConfig, given: set[str]) -> None:
    """Set the settings that come with lagrange.kind, except those given beside it."""
    for name, value in KIND_SETTINGS.get(lagrange.kind, {}).items():
        if name not in given:
            setattr(lagrange, name, value)
PRESETS = ("paper", "medium", "demo", "test")


def build_config(preset_name: str | ExperimentConfig, env: str | None, algo: str | None,
                 seed: int | None = 0, *, steps: int | None = None,
                 steps_per_iter: int | None = None, pairs_per_iter: int | None = None,
                 overrides: list[str] | tuple[str, ...] = (),
                 device: str | None = "auto") -> ExperimentConfig:
    """A preset (or a copy of a config, e.g. a checkpoint's) with the usual command-line
    choices (None keeps its own) and `key=value` overrides, validated (raises ConfigError or
    ValueError with a message for people)."""
    import copy

    from cbrlhf_core.envs import get_task

    cfg = (copy.deepcopy(preset_name) if isinstance(preset_name, ExperimentConfig)
           else preset(preset_name))
    for name, value in (("env", None if env is None else get_task(env).name),
                        ("algorithm", algo), ("seed", seed), ("device", device)):
        if value is not None:
            setattr(cfg, name, value)
    if steps is not None:
        cfg.total_steps = steps
    if steps_per_iter is not None:
        cfg.steps_per_iter = steps_per_iter
    if pairs_per_iter is not None:
        cfg.feedback.pairs_per_iter = pairs_per_iter
    apply_overrides(cfg, list(overrides))
    return cfg.validate()


def preset(name: str) -> ExperimentConfig:
    """Named starting points. ``paper``: appendix A.10 settings. ``medium``: learning that
    shows, in ~15 minutes a run on one core. ``demo``: a run of a few minutes on a laptop CPU.
    ``test``: seconds, for the test suite."""
    cfg = ExperimentConfig()
    if name == "paper":
        cfg.total_steps = 1_000_000
        cfg.steps_per_iter = 10_000
        cfg.sac.target_update_every = 10
        cfg.lagrange.kind = "dual-ascent"  # Algorithm 1's lower level, as written
        _kind_settings(cfg.lagrange, set())
    elif name == "medium":
        # One run of any algorithm in ~15 minutes on one core of a laptop-class CPU, long
        # enough that learning shows (ground-truth SAC passes 2,000 on HalfCheetah by 20k
        # steps); 600 labels, the low end of B-Pref's budgets. docs/studies/learning.md.
        # Fixed on seed 100 (HalfCheetah) before any reported seed ran: the upper level fits
        # 100 steps an iteration at 1e-3 (50 steps at 3e-4 left the reward unable to drive
        # HalfCheetah; docs/studies/learning.md).
        cfg.total_steps = 60_000
        cfg.steps_per_iter = 5_000
        cfg.feedback.pairs_per_iter = 50
        cfg.upper.updates_per_iter = 100
        cfg.upper.reward_lr = cfg.upper.cost_lr = 1e-3
        cfg.eval.episodes = 10
        cfg.eval.every = 2
    elif name == "demo":
        cfg.total_steps = 6_000
        cfg.steps_per_iter = 1_500
        cfg.episode_steps = 500
        cfg.sac.learning_starts = 500
        cfg.sac.hidden = (64, 64)
        cfg.reward_model.hidden = cfg.cost_model.hidden = (64, 64)
        cfg.sac.target_update_every = 2
        cfg.lagrange.every = 50
        cfg.feedback.pairs_per_iter = 40
        cfg.feedback.clip_length = 50
        cfg.feedback.clip_start_max = 100
        cfg.upper.updates_per_iter = 100
        cfg.upper.reward_lr = cfg.upper.cost_lr = 1e-3
        cfg.eval.episodes = 10
        cfg.eval.max_steps = 500
    elif name == "test":
        cfg.total_steps = 600
        cfg.steps_per_iter = 200
        cfg.episode_steps = 100
        cfg.sac.learning_starts = 100
        cfg.sac.batch_size = 32
        cfg.sac.hidden = (32, 32)
        cfg.sac.buffer_size = 10_000
        cfg.reward_model.hidden = cfg.cost_model.hidden = (32, 32)
        cfg.lagrange.every = 20
        cfg.lagrange.start_states = 32
        cfg.feedback.pairs_per_iter = 16
        cfg.feedback.clip_length = 20
        cfg.feedback.clip_start_max = 20
        cfg.upper.updates_per_iter = 20
        cfg.upper.batch_pairs = 16
        cfg.upper.action_samples = 4
        cfg.upper.reward_lr = cfg.upper.cost_lr = 1e-3
        cfg.eval.episodes = 4
        cfg.eval.max_steps = 50
    else:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return cfg


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def config_text(cfg: ExperimentConfig) -> str:
    """The settings as YAML, every one with its value (what `cbrlhf config show` prints and a
    run directory's config.yaml holds; `from_dict(yaml.safe_load(text))` reads it back)."""
    import yaml

    class Dumper(yaml.SafeDumper):
        pass

    # sections as blocks, a tuple on one line: `hidden: [256, 256]`
    Dumper.add_representer(tuple, lambda d, v: d.represent_sequence(
        "tag:yaml.org,2002:seq", v, flow_style=True))
    return yaml.dump(to_dict(cfg), Dumper=Dumper, sort_keys=False, default_flow_style=False)


def stored_config(path) -> ExperimentConfig:
    """A run directory's config.yaml read back as a resume reads it: a setting added since the
    run was made takes the value the run had. ConfigError where it no longer reads."""
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path} cannot be read: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} holds no settings")
    return from_dict(data)


# settings renamed since checkpoints were first written: (section, old, new)
_RENAMED = ((None, "algo", "algorithm"), ("upper", "steps_per_iter", "updates_per_iter"))


def load_plugins(modules) -> None:
    """Import the config's `plugins` (their registrations are what they are for); a module
    that cannot be imported is a ConfigError naming it."""
    import importlib
    import os
    import sys

    if modules and os.getcwd() not in sys.path:
        # a module beside the user's work, as `python -m` finds it (and the Ray workers,
        # which are given the driver's sys.path)
        sys.path.append(os.getcwd())
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception as exc:  # noqa: BLE001 - any failure of the user's module
            raise ConfigError(f"plugins: cannot import {name!r}: {type(exc).__name__}: "
                              f"{exc}") from None


def from_dict(data: dict) -> ExperimentConfig:
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for section, old, new in _RENAMED:  # so that older checkpoints still load
        where = data if section is None else data.get(section)
        if isinstance(where, dict) and old in where and new not in where:
            where[new] = where.pop(old)
    lagrange = data.get("lagrange")
    if isinstance(lagrange, dict):
        # a config from before the lower level had strategies ran Algorithm 1's dual ascent
        lagrange.setdefault("kind", "dual-ascent")
        # before learned_termination, terminate_on_violation also read the learned cost (of
        # the algorithms that learn one; an unknown algorithm is taken to)
        if "terminate_on_violation" in lagrange:
            from cbrlhf_core.algorithms import ALGORITHMS

            spec = ALGORITHMS.get(data.get("algorithm"))
            lagrange.setdefault("learned_termination", bool(lagrange["terminate_on_violation"])
                                and (spec is None or spec.learns_cost))
    cfg = ExperimentConfig()
    _fill(cfg, data, prefix="")
    if isinstance(lagrange, dict):
        _kind_settings(cfg.lagrange, set(lagrange) - {"kind"})
    load_plugins(cfg.plugins)  # a worker building from the dict registers what it names
    return cfg


def _fill(obj: Any, data: dict, prefix: str) -> None:
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in data.items():
        if key not in names:
            raise ConfigError(f"unknown setting '{prefix}{key}'{_did_you_mean(prefix + key)}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{prefix}{key} is a section; give its fields, not {value!r}")
            _fill(current, value, prefix=f"{prefix}{key}.")
        else:
            setattr(obj, key, _coerce(value, hints[key], f"{prefix}{key}"))


def _coerce(value: Any, hint: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], name)
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.strip("()[] ").split(",") if v.strip()]
        elif not isinstance(value, list | tuple):  # one number: a one-element tuple
            value = [value]
        fixed = len(args) != 2 or args[1] is not Ellipsis
        if fixed and len(value) != len(args):
            raise ConfigError(f"{name} expects {len(args)} values (e.g. "
                              f"{','.join(['0.9'] * len(args))}), got {len(value)}")
        elems = args if fixed else [args[0]] * len(value)
        return tuple(_coerce(v, elem, name) for v, elem in zip(value, elems))
    try:
        if hint is bool:
            if isinstance(value, str):
                if value.lower() in ("1", "true", "yes", "on"):
                    return True
                if value.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if hint is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(float(value)) if isinstance(value, str) else int(value)
        if hint is float:
            return float(value)
        if hint is str:
            return str(value)
    except (TypeError, ValueError):
        kind = "true or false" if hint is bool else getattr(hint, "__name__", hint)
        raise ConfigError(f"{name} expects {kind}, got {value!r}") from None
    return value


def setting_names(obj: Any = None, prefix: str = "") -> list[str]:
    """Every setting's dotted name (`sac.lr`, `feedback.teacher.beta`, ...)."""
    obj = ExperimentConfig() if obj is None else obj
    names = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            names += setting_names(value, f"{prefix}{f.name}.")
        else:
            names.append(prefix + f.name)
    return names


def _did_you_mean(name: str) -> str:
    """"; did you mean 'sac.lr'?" for a misspelt setting (the closest names), or ""."""
    import difflib

    names = setting_names()
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.6)
    leaf = name.rsplit(".", 1)[-1]  # the right field in the wrong section
    close += [n for n in names if n.rsplit(".", 1)[-1] == leaf and n not in close]
    return f"; did you mean {' or '.join(repr(c) for c in close[:3])}?" if close else ""


def apply_overrides(cfg: ExperimentConfig, overrides: list[str]) -> ExperimentConfig:
    """Apply ``section.field=value`` strings, e.g. ``["sac.lr=3e-4", "feedback.teacher.mistake=0.1"]``.
    `lagrange.kind` brings its own settings (KIND_SETTINGS) except those given too, in any
    order."""
    given = set()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value (e.g. sac.lr=3e-4)")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        nested: Any = raw
        try:
            nested = json.loads(raw)
        except json.JSONDecodeError:
            pass
        given |= _paths(nested, key.strip())  # a section given whole names its fields
        for part in reversed(parts):
            nested = {part: nested}
        _fill(cfg, nested, prefix="")
    if "lagrange.kind" in given:
        _kind_settings(cfg.lagrange, {k.split(".", 1)[1] for k in given
                                      if k.startswith("lagrange.")} - {"kind"})
    return cfg
