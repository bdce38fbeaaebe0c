"""A small tabular constrained MDP where every quantity of CB-RLHF is exactly computable.

Finite horizon H, discount gamma, soft-optimal (entropy-regularised, temperature alpha) policies,
linear r_phi(s, a) = X_r[s, a] . phi and c_psi(s, a) = X_c[s, a] . psi (the last cost feature is a
constant 1, so psi[-1] is a bias that places lambda* in the interior or on the boundary), oracle
labels from a ground-truth reward and cost, and all trajectory pairs enumerated. This is the
ground truth for the hypergradient code (algorithm.md section 5): with a finite horizon the exact
soft-optimal policy is time-dependent, so pi, Q and M carry a step index h.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch.nn.functional import logsigmoid

from cbrlhf_core.upper.hypergradient import UpperTerms


def _log_sigmoid(x: np.ndarray) -> np.ndarray:
    return -np.logaddexp(0.0, -x)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return np.exp(_log_sigmoid(x))


@dataclass
class SoftSolution:
    """The soft-optimal policy for r - lambda c and everything derived from it (per step h)."""

    pi: np.ndarray  # (H, S, A)
    d: np.ndarray  # (H, S) state distribution at step h
    q_c: np.ndarray  # (H, S, A) cost Q under pi (no entropy term)
    m_phi: np.ndarray  # (H, S, A, d_r) E[sum_t gamma^t grad_phi r | s_h = s, a_h = a]
    m_psi: np.ndarray  # (H, S, A, d_c)
    j_c: float  # J_c(pi) from the initial distribution

    def adv_c(self) -> np.ndarray:
        return self.q_c - (self.pi * self.q_c).sum(-1, keepdims=True)


def successor_features(pi: np.ndarray, P: np.ndarray, features: np.ndarray,
                       gamma: float) -> np.ndarray:
    """M[h, s, a] = E[sum_{t>=h} gamma^(t-h) features(s_t, a_t) | s_h = s, a_h = a] under the
    time-dependent policy pi (H, S, A) and transitions P (S, A, S): for a linear reward
    features . phi this is d Q_h(s, a) / d phi (appendix eq. 11's M_phi)."""
    H, S, A = pi.shape
    m = np.empty((H, S, A, features.shape[-1]))
    mv = np.zeros((S, features.shape[-1]))
    for h in reversed(range(H)):
        m[h] = features + gamma * np.einsum("sat,tk->sak", P, mv)
        mv = np.einsum("sa,sak->sk", pi[h], m[h])
    return m


def empirical_transitions(s: np.ndarray, a: np.ndarray, n_states: int,
                          n_actions: int) -> np.ndarray:
    """P_hat(s' | s, a) from the observed steps of sampled trajectories (n, H); a pair (s, a)
    never seen gets a zero row (its successor features are then its own features only)."""
    counts = np.zeros((n_states, n_actions, n_states))
    np.add.at(counts, (s[:, :-1].ravel(), a[:, :-1].ravel(), s[:, 1:].ravel()), 1.0)
    total = counts.sum(-1, keepdims=True)
    return np.divide(counts, total, out=np.zeros_like(counts), where=total > 0)


@dataclass
class AllPairs:
    """All trajectories (s, a: (N, H)) of a CMDP and the oracle's labels of all pairs of them
    (`TabularCMDP._all_labels`; read-only, since every evaluation of F shares them)."""

    s: np.ndarray
    a: np.ndarray
    labels: dict[str, np.ndarray]
    _last_preference_halves: dict = field(default_factory=dict, repr=False)
    """Per label, the returns of the last call and their `_preference_half`."""

    def __post_init__(self):
        for v in self.labels.values():
            v.flags.writeable = False

    def expected_loglik(self, p: np.ndarray, j_r: np.ndarray, j_c: np.ndarray) -> float:
        """E[f] = sum_ij p_i p_j f(tau_i, tau_j) over all pairs, for trajectory probabilities p
        and returns j_r, j_c, without forming f: swapping a pair turns d into -d and y into
        1 - y, so f is symmetric and each of its two preference parts is twice its half
        (1 - y) log sigmoid(d); its violation parts are per trajectory."""
        p_t = torch.from_numpy(p)
        halves = self._preference_half("y_r", j_r) + self._preference_half("y_c", j_c)
        violation = torch.from_numpy(_log_sigmoid(self.labels["z0"][:, 0] * j_c))
        return float(2 * (p_t @ (halves @ p_t)) + 2 * p_t.sum() * (p_t @ violation))

    def _preference_half(self, label: str, j: np.ndarray) -> torch.Tensor:
        """(1 - y_ij) log sigmoid(j_i - j_j) for all pairs, kept for the last j: a
        finite-difference step moves phi or psi, not both, so one of the two halves is the last
        evaluation's. The N^2 log-sigmoids are most of an evaluation's time."""
        key = j.tobytes()
        last = self._last_preference_halves.get(label)
        if last is None or last[0] != key:
            j_t = torch.from_numpy(j)
            half = logsigmoid(j_t[:, None] - j_t[None, :])
            half.mul_(torch.from_numpy(1 - self.labels[label]))
            last = self._last_preference_halves[label] = (key, half)
        return last[1]


@dataclass
class TabularCMDP:
    P: np.ndarray  # (S, A, S)
    mu: np.ndarray  # (S,)
    horizon: int
    gamma: float
    alpha: float
    feat_r: np.ndarray  # (S, A, d_r)
    feat_c: np.ndarray  # (S, A, d_c), last column = 1
    true_r: np.ndarray  # (S, A) ground truth used by the oracle
    true_c: np.ndarray  # (S, A), >= 0; a trajectory violates iff its true cost return > 0
    _all_pairs: dict[int, AllPairs] = field(default_factory=dict, init=False, repr=False,
                                            compare=False)
    """Per clip start, built on first use (see `all_pairs`)."""

    @property
    def n_states(self) -> int:
        return self.P.shape[0]

    @property
    def n_actions(self) -> int:
        return self.P.shape[1]

    @property
    def discount_sum(self) -> float:
        return float(sum(self.gamma**h for h in range(self.horizon)))

    # ---------------------------------------------------------------- lower level
    def solve(self, phi: np.ndarray, psi: np.ndarray, lam: float) -> SoftSolution:
        """Soft value iteration backwards in h, then forward state distributions."""
        H, S, gamma = self.horizon, self.n_states, self.gamma
        pi, q_c, v_c = self._soft_policy(phi, psi, lam)
        m_phi = successor_features(pi, self.P, self.feat_r, gamma)
        m_psi = successor_features(pi, self.P, self.feat_c, gamma)
        d = np.empty((H, S))
        d[0] = self.mu
        for h in range(H - 1):
            d[h + 1] = np.einsum("s,sa,sat->t", d[h], pi[h], self.P)
        return SoftSolution(pi, d, q_c, m_phi, m_psi, float(self.mu @ v_c))

    def _soft_policy(self, phi: np.ndarray, psi: np.ndarray, lam: float):
        """pi and q_c per step, and the cost value v_c at step 0, by soft value iteration."""
        H, gamma, alpha = self.horizon, self.gamma, self.alpha
        S, A = self.n_states, self.n_actions
        r = self.feat_r @ phi
        c = self.feat_c @ psi
        reward = r - lam * c
        pi = np.empty((H, S, A))
        q_c = np.empty((H, S, A))
        v = np.zeros(S)
        v_c = np.zeros(S)
        for h in reversed(range(H)):
            q = reward + gamma * self.P @ v
            z = q / alpha
            zmax = z.max(-1, keepdims=True)
            logits = z - zmax
            logsum = np.log(np.exp(logits).sum(-1, keepdims=True))
            pi[h] = np.exp(logits - logsum)
            v = alpha * (zmax + logsum)[:, 0]
            q_c[h] = c + gamma * self.P @ v_c
            v_c = (pi[h] * q_c[h]).sum(-1)
        return pi, q_c, v_c

    def _cost_return(self, phi: np.ndarray, psi: np.ndarray, lam: float) -> float:
        """`solve(...).j_c` without the rest of the solution, for the bisection's many calls."""
        return float(self.mu @ self._soft_policy(phi, psi, lam)[2])

    def lambda_star(self, phi: np.ndarray, psi: np.ndarray, lambda_max: float = 1e8) -> float:
        """argmin_{lambda >= 0} G(lambda): 0 if the unconstrained policy is feasible, else the root
        of J_c(pi_lambda) = 0 (J_c falls monotonically in lambda), bisected to machine precision."""
        if self._cost_return(phi, psi, 0.0) <= 0.0:
            return 0.0
        hi = 1.0
        while self._cost_return(phi, psi, hi) > 0.0:
            hi *= 2.0
            if hi > lambda_max:
                raise ValueError("the constraint is infeasible: J_c(pi) > 0 for every lambda")
        lo = 0.0
        while True:
            mid = 0.5 * (lo + hi)
            if mid in (lo, hi):
                return mid
            if self._cost_return(phi, psi, mid) > 0.0:
                lo = mid
            else:
                hi = mid

    # ---------------------------------------------------------------- trajectories and labels
    def enumerate_trajectories(self) -> tuple[np.ndarray, np.ndarray]:
        """All (s_h, a_h) sequences reachable from mu: arrays (N, H) of states and actions."""
        S, A, H = self.n_states, self.n_actions, self.horizon
        rows = list(itertools.product(range(S * A), repeat=H))
        sa = np.array(rows, dtype=np.int64)
        return sa // A, sa % A

    def trajectory_probs(self, sol: SoftSolution, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        hs = np.arange(self.horizon)
        p = self.mu[s[:, 0]] * np.prod(sol.pi[hs, s, a], axis=1)
        if self.horizon > 1:
            p = p * np.prod(self.P[s[:, :-1], a[:, :-1], s[:, 1:]], axis=1)
        return p

    def sample_trajectories(
        self, sol: SoftSolution, n: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        S, A, H = self.n_states, self.n_actions, self.horizon
        s = np.empty((n, H), dtype=np.int64)
        a = np.empty((n, H), dtype=np.int64)
        s[:, 0] = rng.choice(S, size=n, p=self.mu)
        for h in range(H):
            cdf = np.cumsum(sol.pi[h, s[:, h]], axis=-1)
            a[:, h] = np.minimum((rng.random((n, 1)) > cdf).sum(-1), A - 1)
            if h + 1 < H:
                cdf = np.cumsum(self.P[s[:, h], a[:, h]], axis=-1)
                s[:, h + 1] = np.minimum((rng.random((n, 1)) > cdf).sum(-1), S - 1)
        return s, a

    def discounts(self, clip_start: int = 0) -> np.ndarray:
        """The weight of each step in a clip's return: a clip is steps clip_start..H-1 of a
        trajectory (the steps before it are its lead-in, unrecorded, as on MuJoCo), discounted
        from its first step."""
        h = np.arange(self.horizon)
        return np.where(h >= clip_start, self.gamma ** np.maximum(h - clip_start, 0), 0.0)

    def oracle_labels(self, s0, a0, s1, a1, clip_start: int = 0) -> dict[str, np.ndarray]:
        """The paper's oracle on ground-truth returns; ties give 0.5 (algorithm.md section 2)."""
        return _labels_of_returns(*self._true_returns(s0, a0, clip_start),
                                  *self._true_returns(s1, a1, clip_start))

    def _true_returns(self, s, a, clip_start: int = 0) -> tuple[np.ndarray, np.ndarray]:
        g = self.discounts(clip_start)
        return (self.true_r[s, a] * g).sum(-1), (self.true_c[s, a] * g).sum(-1)

    def all_pairs(self, clip_start: int = 0) -> AllPairs:
        """All trajectories and the oracle's labels of all their pairs, built once per clip
        start and kept: the labels come from the ground truth alone, not from phi, psi or
        lambda, and every evaluation of F (one per finite-difference step) needs all of them."""
        if clip_start not in self._all_pairs:
            s, a = self.enumerate_trajectories()
            self._all_pairs[clip_start] = AllPairs(s, a, self._all_labels(s, a, clip_start))
        return self._all_pairs[clip_start]

    def _all_labels(self, s, a, clip_start: int = 0) -> dict[str, np.ndarray]:
        """`oracle_labels` of every pair (tau_i, tau_j), from each trajectory's returns: y_r and
        y_c are (N, N); z0 (N, 1) and z1 (1, N), since whether a trajectory violates is its own
        and broadcasts over its partner."""
        r, c = self._true_returns(s, a, clip_start)
        return _labels_of_returns(r[:, None], c[:, None], r[None, :], c[None, :])

    # ---------------------------------------------------------------- upper level, exactly
    def returns(self, phi, psi, s, a, clip_start: int = 0):
        g = self.discounts(clip_start)
        j_r = (self.feat_r[s, a] @ phi * g).sum(-1)
        j_c = (self.feat_c[s, a] @ psi * g).sum(-1)
        grad_j_r = np.einsum("nh,nhk->nk", np.broadcast_to(g, s.shape), self.feat_r[s, a])
        grad_j_c = np.einsum("nh,nhk->nk", np.broadcast_to(g, s.shape), self.feat_c[s, a])
        return j_r, j_c, grad_j_r, grad_j_c

    def upper_objective(self, phi: np.ndarray, psi: np.ndarray, lam: float | None = None,
                        clip_start: int = 0) -> float:
        """F(phi, psi, lambda) = -E_{tau0, tau1 ~ pi}[f] (eq. 5) by enumeration; lambda* if None.
        With `clip_start`, f is of the clips (steps clip_start.. of each trajectory)."""
        if lam is None:
            lam = self.lambda_star(phi, psi)
        sol = self.solve(phi, psi, lam)
        pairs = self.all_pairs(clip_start)
        p = self.trajectory_probs(sol, pairs.s, pairs.a)
        j_r, j_c, _, _ = self.returns(phi, psi, pairs.s, pairs.a, clip_start)
        return -pairs.expected_loglik(p, j_r, j_c)

    def exact_upper_terms(self, phi: np.ndarray, psi: np.ndarray, lam: float,
                          clip_start: int = 0, lead_in_scores: bool = True) -> UpperTerms:
        """Every piece of eq. 7-8 from the formulas of algorithm.md section 4, evaluated exactly.
        With `clip_start`, F is of clips that start after a lead-in of that many steps. The
        clip's probability depends on the lead-in's actions too, so the exact score sum runs
        over every step from the start; `lead_in_scores=False` sums the clip's steps only (what
        an estimator that records only the clip can do), to measure what that leaves out."""
        sol = self.solve(phi, psi, lam)
        alpha, H = self.alpha, self.horizon
        pairs = self.all_pairs(clip_start)
        s, a, lab = pairs.s, pairs.a, pairs.labels
        hs = np.arange(H)
        scored = hs if lead_in_scores else hs[clip_start:]
        p = self.trajectory_probs(sol, s, a)
        j_r, j_c, grad_j_r, grad_j_c = self.returns(phi, psi, s, a, clip_start)
        ls_r, ls_c = _pair_log_sigmoids(j_r), _pair_log_sigmoids(j_c)
        f = _pair_loglik(ls_r, ls_c, j_c, lab)
        w = p[:, None] * p[None, :]

        # direct term: grad_phi f through J_r(tau0) - J_r(tau1); grad_psi f through J_c
        dr = (1 - lab["y_r"]) - np.exp(ls_r)  # np.exp(ls_r) is _sigmoid(d_r)
        dc = (1 - lab["y_c"]) - np.exp(ls_c)
        dz0 = lab["z0"] * _sigmoid(-lab["z0"] * j_c[:, None])
        dz1 = lab["z1"] * _sigmoid(-lab["z1"] * j_c[None, :])
        coef_r = (w * dr).sum(1) - (w * dr).sum(0)  # per trajectory, as tau0 minus as tau1
        coef_c = (w * dc).sum(1) - (w * dc).sum(0) + (w * dz0).sum(1) + (w * dz1).sum(0)
        direct_phi = coef_r @ grad_j_r
        direct_psi = coef_c @ grad_j_c

        score_phi, score_psi, score_lam = self._scores(sol, lam, s, a, scored)
        f_weight = (w * f).sum(1) + (w * f).sum(0)  # E over the partner, trajectory as either side

        grad_F_phi = -(direct_phi + f_weight @ score_phi)
        grad_F_psi = -(direct_psi + f_weight @ score_psi)
        grad_F_lambda = -float(f_weight @ score_lam)

        # lower level: second derivatives of G over the discounted visitation
        adv_c = sol.adv_c()
        g = self.discounts()
        dvis = g[:, None] * sol.d  # (H, S)
        mean_qc = (sol.pi * sol.q_c).sum(-1)
        var_qc = (sol.pi * sol.q_c**2).sum(-1) - mean_qc**2
        d2G_ll = float((dvis * var_qc).sum() / alpha)
        cov_phi = np.einsum("hsa,hsa,hsak->hsk", sol.pi, adv_c, sol.m_phi)
        cov_psi = np.einsum("hsa,hsa,hsak->hsk", sol.pi, adv_c, sol.m_psi)
        d2G_phil = -np.einsum("hs,hsk->k", dvis, cov_phi) / alpha
        grad_c_mean = np.einsum("hs,hsa,sak->k", dvis, sol.pi, self.feat_c)
        d2G_psil = -(grad_c_mean - lam / alpha * np.einsum("hs,hsk->k", dvis, cov_psi))
        nu = -self.solve(phi, psi, 0.0).j_c if lam == 0.0 else 0.0
        return UpperTerms(grad_F_phi, grad_F_psi, grad_F_lambda, d2G_ll, d2G_phil, d2G_psil,
                          lam, nu)


    def _scores(self, sol: SoftSolution, lam: float, s, a, scored: np.ndarray):
        """sum_h grad log pi_h(a_h | s_h) over the steps `scored` of each trajectory, for phi,
        psi and lambda (from eq. 11), with the exact M of the tabular solution."""
        m_phi = sol.m_phi - np.einsum("hsa,hsak->hsk", sol.pi, sol.m_phi)[:, :, None]
        m_psi = sol.m_psi - np.einsum("hsa,hsak->hsk", sol.pi, sol.m_psi)[:, :, None]
        at = (scored, s[:, scored], a[:, scored])
        return (m_phi[at].sum(1) / self.alpha, -lam * m_psi[at].sum(1) / self.alpha,
                -sol.adv_c()[at].sum(1) / self.alpha)

    def sampled_upper_terms(self, phi, psi, lam: float, s0, a0, s1, a1, clip_start: int = 0,
                            lead_in_scores: bool = True) -> UpperTerms:
        """grad F of `exact_upper_terms` estimated from sampled pairs (tau0, tau1) of the
        soft-optimal policy, with exact per-step scores and the batch-mean f as REINFORCE
        baseline; the lower level's second derivatives stay exact. What is left is the
        sampling error, plus the truncation when `lead_in_scores` is False."""
        exact = self.exact_upper_terms(phi, psi, lam, clip_start)
        sol = self.solve(phi, psi, lam)
        lab = self.oracle_labels(s0, a0, s1, a1, clip_start)
        j_r0, j_c0, g_r0, g_c0 = self.returns(phi, psi, s0, a0, clip_start)
        j_r1, j_c1, g_r1, g_c1 = self.returns(phi, psi, s1, a1, clip_start)
        f = pair_loglik(j_r0, j_c0, j_r1, j_c1, lab)
        dr = (1 - lab["y_r"]) - _sigmoid(j_r0 - j_r1)
        dc = (1 - lab["y_c"]) - _sigmoid(j_c0 - j_c1)
        dz0 = lab["z0"] * _sigmoid(-lab["z0"] * j_c0)
        dz1 = lab["z1"] * _sigmoid(-lab["z1"] * j_c1)
        direct_phi = (dr[:, None] * (g_r0 - g_r1)).mean(0)
        direct_psi = (dc[:, None] * (g_c0 - g_c1) + dz0[:, None] * g_c0
                      + dz1[:, None] * g_c1).mean(0)
        hs = np.arange(self.horizon)
        scored = hs if lead_in_scores else hs[clip_start:]
        fd = f - f.mean()
        (p0, q0, l0), (p1, q1, l1) = (self._scores(sol, lam, s0, a0, scored),
                                      self._scores(sol, lam, s1, a1, scored))
        n = len(f)
        return replace(
            exact, grad_F_phi=-(direct_phi + fd @ (p0 + p1) / n),
            grad_F_psi=-(direct_psi + fd @ (q0 + q1) / n),
            grad_F_lambda=-float(fd @ (l0 + l1) / n))


def _labels_of_returns(r0, c0, r1, c1) -> dict[str, np.ndarray]:
    """The oracle's labels from the true returns of tau0 and tau1 (broadcasts)."""
    y_r = np.where(r1 > r0, 1.0, np.where(r1 < r0, 0.0, 0.5))
    y_c = np.where(c0 < c1, 1.0, np.where(c0 > c1, 0.0, 0.5))  # 1: tau0 is the safer one
    z0 = np.where(c0 > 0, 1.0, -1.0)
    z1 = np.where(c1 > 0, 1.0, -1.0)
    return {"y_r": y_r, "y_c": y_c, "z0": z0, "z1": z1}


def pair_loglik(j_r0, j_c0, j_r1, j_c1, lab: dict[str, np.ndarray]) -> np.ndarray:
    """f(tau0, tau1), the log-likelihood inside eq. 3 + eq. 4, elementwise (broadcasts)."""
    d_r, d_c = j_r0 - j_r1, j_c0 - j_c1
    return (
        (1 - lab["y_r"]) * _log_sigmoid(d_r)
        + lab["y_r"] * _log_sigmoid(-d_r)
        + (1 - lab["y_c"]) * _log_sigmoid(d_c)
        + lab["y_c"] * _log_sigmoid(-d_c)
        + _log_sigmoid(lab["z0"] * j_c0)
        + _log_sigmoid(lab["z1"] * j_c1)
    )


def _pair_log_sigmoids(j: np.ndarray) -> np.ndarray:
    """log sigmoid(j_i - j_j) for all pairs (i, j). j_i - j_j is exactly -(j_j - j_i) in
    floating point, so its transpose is log sigmoid(-(j_i - j_j)), bit for bit."""
    return _log_sigmoid(j[:, None] - j[None, :])


def _pair_loglik(ls_r: np.ndarray, ls_c: np.ndarray, j_c: np.ndarray,
                 lab: dict[str, np.ndarray]) -> np.ndarray:
    """f(tau_i, tau_j) for all pairs (i, j), from `_pair_log_sigmoids` of the returns and the
    labels of `TabularCMDP._all_labels`: `pair_loglik` broadcast over all pairs, bit for bit."""
    return (
        (1 - lab["y_r"]) * ls_r
        + lab["y_r"] * ls_r.T
        + (1 - lab["y_c"]) * ls_c
        + lab["y_c"] * ls_c.T
        + _log_sigmoid(lab["z0"] * j_c[:, None])
        + _log_sigmoid(lab["z1"] * j_c[None, :])
    )


def random_cmdp(
    rng: np.random.Generator,
    n_states: int = 3,
    n_actions: int = 2,
    horizon: int = 3,
    gamma: float = 0.9,
    alpha: float = 1.0,
    reward_features: int = 4,
    cost_features: int = 3,
) -> TabularCMDP:
    if n_states < 1 or n_actions < 2 or horizon < 1:
        raise ValueError("a tabular CMDP needs >= 1 state, >= 2 actions and horizon >= 1")
    if (n_states * n_actions) ** horizon > 5000:
        raise ValueError(
            f"(states*actions)^horizon = {(n_states * n_actions) ** horizon} trajectories is too "
            "many to enumerate all pairs; keep it at most 5000 (e.g. 3 states, 2 actions, horizon 3)"
        )
    P = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
    mu = rng.dirichlet(np.ones(n_states))
    feat_r = rng.normal(size=(n_states, n_actions, reward_features))
    feat_c = np.concatenate(
        [rng.normal(size=(n_states, n_actions, cost_features - 1)),
         np.ones((n_states, n_actions, 1))], axis=-1)
    true_r = rng.normal(size=(n_states, n_actions))
    true_c = np.maximum(0.0, rng.normal(size=(n_states, n_actions)) - 0.3)
    return TabularCMDP(P, mu, horizon, gamma, alpha, feat_r, feat_c, true_r, true_c)


def bias_bounds(cmdp: TabularCMDP, phi: np.ndarray, psi: np.ndarray, averse: float = 50.0):
    """(b0, b1): cost biases at which the unconstrained and a strongly cost-averse policy have
    J_c = 0. A constant cost does not change any policy, so for a bias b < b0 lambda* = 0, for
    b0 < b < b1 lambda* > 0, and above b1 the constraint is infeasible (algorithm.md section 5)."""
    w = psi.copy()
    w[-1] = 0.0
    B = cmdp.discount_sum
    b0 = -cmdp.solve(phi, w, 0.0).j_c / B
    b1 = -cmdp.solve(phi, w, averse).j_c / B
    return b0, b1
