"""The hypergradient code against finite differences on random tabular CMDPs (algorithm.md s.5)."""

import json
import subprocess
import sys

import numpy as np
import pytest

import cbrlhf_core.envs.tabular as tabular
from cbrlhf_core.envs.tabular import TabularCMDP, bias_bounds, pair_loglik, random_cmdp
from cbrlhf_core.gradcheck import GradcheckSettings, _finite_differences, run_gradcheck
from cbrlhf_core.upper.hypergradient import UpperTerms, combine, min_norm_on_segment


@pytest.mark.parametrize("seed,states,actions,horizon", [
    (0, 3, 2, 3), (1, 3, 2, 3), (2, 2, 3, 3), (3, 4, 2, 2), (4, 2, 2, 4),
])
def test_exact_hypergradients_match_finite_differences(seed, states, actions, horizon):
    r = run_gradcheck(GradcheckSettings(seed=seed, states=states, actions=actions,
                                        horizon=horizon))
    assert r["interior"]["lambda_star"] > 0
    assert r["boundary"]["lambda_star"] == 0.0 and r["boundary"]["nu"] > 0
    for case in ("interior", "boundary"):
        assert r[case]["rel_err_phi"] <= 1e-6, r[case]
        assert r[case]["rel_err_psi"] <= 1e-6, r[case]
    assert r["kink"]["branch_phi"] == "subdifferential"
    assert r["kink"]["branch_psi"] == "subdifferential"
    assert r["passed"]


@pytest.mark.parametrize("seed,states", [(0, 3), (1, 4)])
def test_clips_after_a_lead_in_need_the_lead_in_scores(seed, states):
    """A clip that starts after unrecorded steps: the exact hypergradient with the scores of
    every step from the episode's start matches finite differences of F of the clips; the
    clip's steps alone miss how the policy moves the clip's start state."""
    lead_in = run_gradcheck(GradcheckSettings(seed=seed, states=states,
                                              samples=(200, 50_000)))["studies"]["lead_in"]
    assert set(lead_in) == {"1", "2"}  # horizon 3: lead-ins of 1 and 2 steps
    for errs in lead_in.values():
        assert errs["lead-in and clip"] <= 1e-6, lead_in
        assert errs["clip only"] > 1e-2, lead_in
        # from samples: with the lead-in's scores the error shrinks towards 0; without them
        # it stays near the truncation's
        sampled = errs["sampled, lead-in and clip"]
        assert sampled["50000"] < sampled["200"] and sampled["50000"] < 0.1, lead_in
        assert abs(errs["sampled, clip only"]["50000"] - errs["clip only"]) < 0.1, lead_in


@pytest.mark.parametrize("clip_start", [0, 2])
def test_F_over_all_pairs_is_the_sum_of_f_over_every_pair(clip_start):
    """The all-pairs shortcuts (labels from each trajectory's returns, log-sigmoids transposed
    for the swapped pair, F without forming f) against the oracle and f pair by pair."""
    rng = np.random.default_rng(2)
    cmdp = random_cmdp(rng, 2, 3, 3)
    phi, psi = rng.normal(size=4), rng.normal(size=3)
    s, a = cmdp.enumerate_trajectories()
    n = len(s)
    i, j = (k.ravel() for k in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))
    labels = cmdp.oracle_labels(s[i], a[i], s[j], a[j], clip_start)
    pairs = cmdp.all_pairs(clip_start)
    for name, pair_by_pair in labels.items():
        np.testing.assert_array_equal(np.broadcast_to(pairs.labels[name], (n, n)).ravel(),
                                      pair_by_pair)
    with pytest.raises(ValueError, match="read-only"):
        pairs.labels["y_r"][0, 0] = 0.0
    lam = 0.3
    p = cmdp.trajectory_probs(cmdp.solve(phi, psi, lam), s, a)
    j_r, j_c, _, _ = cmdp.returns(phi, psi, s, a, clip_start)
    f = pair_loglik(j_r[i], j_c[i], j_r[j], j_c[j], labels)
    all_f = tabular._pair_loglik(tabular._pair_log_sigmoids(j_r), tabular._pair_log_sigmoids(j_c),
                                 j_c, pairs.labels)
    np.testing.assert_array_equal(all_f.ravel(), f)  # what exact_upper_terms uses, bit for bit
    F = cmdp.upper_objective(phi, psi, lam, clip_start)
    assert F == pytest.approx(-(p[i] * p[j] * f).sum(), rel=1e-13, abs=0)


def test_labels_of_all_pairs_are_built_once_per_clip_start(monkeypatch):
    """They come from the ground truth alone: built once, not at each of the ~60 evaluations
    of F of the finite differences."""
    built = []
    build = TabularCMDP._all_labels

    def counted(self, s, a, clip_start=0):
        built.append(clip_start)
        return build(self, s, a, clip_start)

    monkeypatch.setattr(TabularCMDP, "_all_labels", counted)
    run_gradcheck(GradcheckSettings(seed=0))
    assert built == [0]
    built.clear()
    run_gradcheck(GradcheckSettings(seed=0, samples=(50,)))  # the lead-in study's clips too
    assert sorted(built) == [0, 1, 2]


def test_a_finite_difference_step_recomputes_one_of_the_pair_log_sigmoids(monkeypatch):
    """A step moves phi or psi, so only the reward's or the cost's N^2 log-sigmoids change,
    and the other's are the last evaluation's."""
    rng = np.random.default_rng(0)
    cmdp = random_cmdp(rng)
    phi, psi = rng.normal(size=4), rng.normal(size=3)
    evaluations, log_sigmoids = [], []
    evaluate, log_sigmoid = tabular.AllPairs.expected_loglik, tabular.logsigmoid
    monkeypatch.setattr(tabular.AllPairs, "expected_loglik",
                        lambda *args: evaluations.append(1) or evaluate(*args))
    monkeypatch.setattr(tabular, "logsigmoid", lambda x: log_sigmoids.append(1) or log_sigmoid(x))
    _finite_differences(cmdp, phi, psi, GradcheckSettings())
    assert len(evaluations) == 4 * (phi.size + psi.size)  # two step sizes, both directions
    # both at the first step in phi and at the first in psi, one at every other step
    assert len(log_sigmoids) == len(evaluations) + 2


def test_sampled_estimators_converge_and_lambda_only_beats_mc():
    errs = run_gradcheck(GradcheckSettings(seed=3, samples=(200, 50_000)))["studies"]["sampled"][
        "estimators"]
    # exact per-step scores: only sampling noise remains, and it shrinks with samples
    assert errs["exact-score"]["50000"] < 0.1
    assert errs["exact-score"]["50000"] < errs["exact-score"]["200"]
    # the documented ranking of the neural estimators (docs/studies/hypergradient-estimators.md)
    assert errs["lambda-only"]["50000"] < errs["mc"]["50000"]
    # M learned from the sampled transitions (no exact M): as close as the exact scores
    assert errs["successor"]["50000"] < 0.1
    assert errs["successor"]["50000"] < errs["successor"]["200"]
    assert errs["successor"]["50000"] < errs["lambda-only"]["50000"]


def test_successor_features_learned_from_samples_converge_to_the_exact_ones():
    from cbrlhf_core.envs.tabular import empirical_transitions, successor_features

    rng = np.random.default_rng(0)
    cmdp = random_cmdp(rng)
    phi, psi = rng.normal(size=cmdp.feat_r.shape[-1]), rng.normal(size=cmdp.feat_c.shape[-1])
    sol = cmdp.solve(phi, psi, 0.5)
    errors = []
    for n in (100, 10_000):
        s, a = cmdp.sample_trajectories(sol, n, np.random.default_rng(n))
        p_hat = empirical_transitions(s, a, cmdp.n_states, cmdp.n_actions)
        m_hat = successor_features(sol.pi, p_hat, cmdp.feat_r, cmdp.gamma)
        errors.append(np.abs(m_hat - sol.m_phi).max())
    assert errors[1] < 0.1 and errors[1] < errors[0] / 5  # 0.67 at 100 trajectories, 0.057 at 10,000
    # with the true dynamics it is the solution's own M exactly
    assert np.allclose(successor_features(sol.pi, cmdp.P, cmdp.feat_r, cmdp.gamma), sol.m_phi)


def test_interior_hypergradient_differs_from_partial_gradient():
    """The implicit-derivative term matters: dropping it breaks agreement with finite differences."""
    rng = np.random.default_rng(0)
    cmdp = random_cmdp(rng)
    phi, psi = rng.normal(size=4), rng.normal(size=3)
    b0, b1 = bias_bounds(cmdp, phi, psi)
    psi[-1] = b0 + 0.3 * (b1 - b0)
    lam = cmdp.lambda_star(phi, psi)
    terms = cmdp.exact_upper_terms(phi, psi, lam)
    h = combine(terms, eps=1e-2)
    assert np.linalg.norm(h.H_psi - terms.grad_F_psi) > 1e-3 * np.linalg.norm(h.H_psi)


def test_lambda_star_is_root_of_cost():
    rng = np.random.default_rng(1)
    cmdp = random_cmdp(rng)
    phi, psi = rng.normal(size=4), rng.normal(size=3)
    b0, b1 = bias_bounds(cmdp, phi, psi)
    psi[-1] = 0.5 * (b0 + b1)
    lam = cmdp.lambda_star(phi, psi)
    assert lam > 0
    assert abs(cmdp.solve(phi, psi, lam).j_c) < 1e-9
    psi[-1] = b1 + 1.0
    with pytest.raises(ValueError, match="infeasible"):
        cmdp.lambda_star(phi, psi)


def test_min_norm_on_segment():
    h, g = np.array([1.0, 1.0]), np.array([1.0, -1.0])
    point, kappa = min_norm_on_segment(h, g)
    assert kappa == pytest.approx(0.5)
    np.testing.assert_allclose(point, [1.0, 0.0])
    point, kappa = min_norm_on_segment(np.array([2.0]), np.array([1.0]))
    assert kappa == 0.0 and point[0] == 1.0


def test_proposition1_branches():
    base = dict(grad_F_phi=np.array([1.0, 0.0]), grad_F_psi=np.array([0.0, 1.0]),
                grad_F_lambda=2.0, d2G_dlambda2=1.0, d2G_dphi_dlambda=np.array([1.0, 0.0]),
                d2G_dpsi_dlambda=np.array([0.0, -1.0]))
    interior = combine(UpperTerms(**base, lam=0.5, nu=0.0), eps=0.1)
    assert interior.branch_phi == "exact"
    np.testing.assert_allclose(interior.H_phi, [1.0 - 2.0, 0.0])  # grad F - (d2G)^-1 cross * dF/dl
    small = combine(UpperTerms(**base, lam=0.01, nu=0.0), eps=0.1)
    assert small.branch_phi == "subdifferential"
    boundary = combine(UpperTerms(**base, lam=0.0, nu=1.0), eps=0.1)
    assert boundary.branch_phi == "exact"
    np.testing.assert_allclose(boundary.g_phi, base["grad_F_phi"])
    kink = combine(UpperTerms(**base, lam=0.0, nu=0.0), eps=0.1)
    assert kink.branch_psi == "subdifferential" and 0.0 <= kink.kappa_psi <= 1.0
    capped = combine(UpperTerms(**base, lam=0.5, nu=0.0), eps=0.1, lambda_capped=True)
    np.testing.assert_allclose(capped.g_phi, base["grad_F_phi"])


def gradcheck_cli(*args):
    return subprocess.run([sys.executable, "-m", "cbrlhf.cli", "gradcheck", *args],
                          capture_output=True, text=True)


def test_gradcheck_cli_runs_the_exact_check_alone_by_default():
    out = gradcheck_cli("--seed", "5", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    for case in ("interior", "boundary"):
        for key in ("lambda_star", "rel_err_phi", "rel_err_psi"):
            assert key in result[case]
    assert result["max_rel_err"] <= 1e-6 and result["passed"]
    assert not {"studies", "sampled", "lead_in"} & set(result)
    text = gradcheck_cli("--seed", "5")
    assert text.returncode == 0 and "PASSED" in text.stdout
    assert "mc" not in text.stdout.split() and "pairs" not in text.stdout  # no study printed


def test_gradcheck_cli_studies_with_samples_say_what_their_numbers_mean():
    from cbrlhf_core.gradcheck import STUDY_NOTES

    out = gradcheck_cli("--seed", "5", "--samples", "50,60")
    assert out.returncode == 0, out.stderr
    printed = " ".join(out.stdout.split())  # the console wraps long lines
    assert printed.count("50 pairs") == printed.count("60 pairs") == 2  # both studies, both counts
    assert set(STUDY_NOTES) == {"sampled", "lead_in"}
    for note in STUDY_NOTES.values():
        assert note in printed, printed
    assert printed.endswith("PASSED")


@pytest.mark.slow
def test_gradcheck_cli_studies_flag_runs_them_at_the_default_counts():
    out = gradcheck_cli("--seed", "5", "--studies", "--json")
    assert out.returncode == 0, out.stderr
    studies = json.loads(out.stdout)["studies"]
    for errs in studies["sampled"]["estimators"].values():
        assert set(errs) == {"100", "1000", "10000"}
    for errs in studies["lead_in"].values():
        assert set(errs["sampled, clip only"]) == {"100", "1000", "10000"}


def test_gradcheck_cli_rejects_bad_input():
    out = subprocess.run(
        [sys.executable, "-m", "cbrlhf.cli", "gradcheck", "--states", "9", "--horizon", "6"],
        capture_output=True, text=True)
    assert out.returncode == 2
    assert "too many to enumerate" in out.stderr
    assert "Traceback" not in out.stderr


def test_the_path_through_lambda_is_bounded_relative_to_grad_F():
    # interior: H = grad F - (1/d2G) cross * dF/dlambda = [1, 0] - 100 * [1, 0] * 2
    terms = UpperTerms(grad_F_phi=np.array([1.0, 0.0]), grad_F_psi=np.array([0.0, 1.0]),
                       grad_F_lambda=2.0, d2G_dlambda2=0.01,
                       d2G_dphi_dlambda=np.array([1.0, 0.0]),
                       d2G_dpsi_dlambda=np.array([0.0, 0.0]), lam=5.0, nu=0.0)
    exact = combine(terms, eps=0.0)
    np.testing.assert_allclose(exact.H_phi, [-199.0, 0.0])
    assert not exact.indirect_clipped
    bounded = combine(terms, eps=0.0, indirect_ratio_max=0.5)
    np.testing.assert_allclose(bounded.H_phi, [0.5, 0.0])  # indirect shortened to 0.5 ||grad F||
    np.testing.assert_allclose(bounded.H_psi, [0.0, 1.0])  # no path for psi: unchanged
    assert bounded.indirect_clipped
