"""The HTTP oracle answers as its teacher would, from what the service holds, or says why it
cannot: a myopic teacher reads the per-step ground truth the service sends, and refuses a clip
registered with returns only rather than answer as a plain one."""

from __future__ import annotations

import pytest

from cbrlhf.labeling.client import ApiError, LabelingClient
from cbrlhf.oracle import run_oracle
from cbrlhf_core.feedback.oracle import teacher_from_names
from tests.services.conftest import ADMIN_TOKEN

# the plain return prefers clip 0 (10 > 5); weighted towards the clip's end, clip 1 wins
EARLY, LATE = [10.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 5.0]


def one_query(url: str, name: str, per_step: bool):
    admin = LabelingClient(url, ADMIN_TOKEN)
    exp = admin.create_experiment(name, "Swimmer", "cb-rlhf")["id"]
    trainer = LabelingClient(url, admin.create_account(f"{name}-trainer", "trainer")["token"])
    ids = []
    for side, rewards in enumerate((EARLY, LATE)):
        steps = {"rewards": rewards, "costs": [0.0] * 4} if per_step else {}
        ids.append(trainer.register_trajectory(
            experiment_id=exp, key=f"1-0/{side}", policy_version=1, iteration=1, seed=side,
            length=4, reward_return=sum(rewards), cost_return=0.0, **steps)["id"])
    trainer.create_queries([{"experiment_id": exp, "iteration": 1, "pair_key": "1-0",
                             "traj0_id": ids[0], "traj1_id": ids[1]}])
    oracle = LabelingClient(url, admin.create_account(f"{name}-oracle", "oracle")["token"])
    return admin, exp, oracle


def test_the_myopic_teacher_reads_the_per_step_truth_over_http(server):
    _, exp, oracle = one_query(server, "steps", per_step=True)
    given = []
    run_oracle(oracle, teacher_from_names(["myopic"], gamma=0.5), experiment=exp,
               max_labels=1, on_label=given.append)
    assert given[0]["y_r"] == 1  # clip 1: what the end of the clips shows
    plain = []
    _, exp, oracle = one_query(server, "plain", per_step=True)
    run_oracle(oracle, teacher_from_names(["rational"]), experiment=exp, max_labels=1,
               on_label=plain.append)
    assert plain[0]["y_r"] == 0


def test_a_myopic_teacher_refuses_clips_without_per_step_values(server):
    admin, exp, oracle = one_query(server, "returns", per_step=False)
    with pytest.raises(ApiError, match="per-step") as refused:
        run_oracle(oracle, teacher_from_names(["myopic"]), experiment=exp, max_labels=1)
    assert "gamma 0.9" in str(refused.value) and "2 of its trajectories" in str(refused.value)
    assert admin.labels_since(exp, 0)["labels"] == []
    # the lease was given back: the query is free at once for another oracle, here one whose
    # teacher reads returns only (the rational one)
    other = LabelingClient(server, admin.create_account("plain-oracle", "oracle")["token"])
    given = []
    assert run_oracle(other, teacher_from_names(["rational"]), experiment=exp, max_labels=1,
                      idle_exit_s=0, on_label=given.append) == 1
    assert given[0]["y_r"] == 0
