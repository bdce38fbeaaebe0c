"""The synthetic oracle as an HTTP client: it leases queries like any annotator (role oracle),
reads the ground truth the service shows to oracles only, and answers with the core oracle's
teachers. Its answers for a pair depend only on (seed, pair key), so they equal what the
in-process oracle gives for the same pairs."""

from __future__ import annotations

import time
from collections.abc import Callable

from cbrlhf.labeling.client import ApiError, LabelingClient, new_submission_id
from cbrlhf.labeling.schemas import LEASE_BATCH_MAX
from cbrlhf_core.config import TeacherConfig
from cbrlhf_core.data.trajectory import TrajectoryPair
from cbrlhf_core.feedback import SyntheticOracle
from cbrlhf_core.feedback.oracle import BatchReturns, trajectory_from_returns


def answer(oracle: SyntheticOracle, leased: dict):
    """The teacher's label for a leased query, or an ApiError saying why the ground truth the
    service holds cannot give it."""
    truth = leased["ground_truth"]
    if truth is None:
        raise ApiError(403, "the service shows no ground truth to this token: the oracle needs a "
                            "token with role oracle")
    gamma = oracle.teacher.gamma
    if gamma != 1.0:  # the myopic discount is the one reader of per-step values
        missing = [c["trajectory_id"] for c, t in zip(leased["clips"], truth)
                   if t["rewards"] is None]
        if missing:
            raise ApiError(422, f"query {leased['query_id']} ({leased['pair_key']}): the myopic "
                                f"teacher (gamma {gamma:g}) weighs each step, but {len(missing)} "
                                f"of its trajectories ({', '.join(map(str, missing))}) were "
                                f"registered without per-step rewards and costs; register them "
                                f"with the trajectories, or use a teacher with gamma 1")
    # with gamma 1 every teacher reads sums: a clip known by its returns is one step of them
    trajs = [trajectory_from_returns(t["rewards"] if t["rewards"] is not None else [t["reward_return"]],
                                     t["costs"] if t["costs"] is not None else [t["cost_return"]])
             for t in truth]
    pair = TrajectoryPair(trajs[0], trajs[1], leased["iteration"], leased["pair_key"])
    bt = leased.get("batch_truth")
    batch = None if bt is None else BatchReturns(bt["mean_reward_return"], bt["mean_cost_return"])
    return oracle.label_pair(pair, oracle.rng_for(leased["pair_key"]), batch)


def run_oracle(client: LabelingClient, teacher: TeacherConfig, seed: int = 0,
               experiment: int | None = None, max_labels: int | None = None,
               idle_exit_s: float | None = None, poll_s: float | None = None,
               max_poll_s: float | None = None,
               on_label: Callable[[dict], None] | None = None,
               should_stop: Callable[[], bool] = lambda: False, delay_s: float = 0.0,
               batch: int | None = None) -> int:
    """Label pending queries until `max_labels` are given, nothing was pending for `idle_exit_s`
    seconds, or `should_stop()`; returns the number of labels given.

    It leases up to `batch` queries at a time (`POST /queries/lease`: one request for a round
    instead of one per query); by default as many as the service hands out at once, and one
    with `delay_s`, so that a slow annotator holds one lease and leaves the rest to the others.
    With nothing pending it asks again after `poll_s` (default: the service's
    `retry_after_s`), and with `max_poll_s` the wait doubles with each empty answer up to that
    bound, back to `poll_s` after a label: a trainer's queries come in bursts, and every empty
    ask costs the service a request. `delay_s`: seconds spent on each pair before answering,
    as a person watching the clips would (a slow annotator)."""
    oracle = SyntheticOracle(teacher, seed=seed)
    if batch is None:
        batch = 1 if delay_s > 0 else LEASE_BATCH_MAX
    given = 0
    idle_since = time.monotonic()
    empty = 0  # empty answers since the last label
    while not should_stop() and (max_labels is None or given < max_labels):
        count = batch if max_labels is None else min(batch, max_labels - given)
        nxt = client.lease_queries(count, experiment)
        if not nxt["queries"]:
            if idle_exit_s is not None and time.monotonic() - idle_since > idle_exit_s:
                break
            wait = poll_s if poll_s is not None else nxt["retry_after_s"]
            if max_poll_s is not None:
                wait = min(wait * 2 ** min(empty, 30), max(max_poll_s, wait))
            empty += 1
            time.sleep(wait)
            continue
        empty = 0
        for i, leased in enumerate(nxt["queries"]):
            try:
                lab = answer(oracle, leased)
            except ApiError:
                for q in nxt["queries"][i:]:  # free for an annotator who can answer
                    client.release_lease(q["query_id"])
                raise
            if delay_s > 0:
                time.sleep(delay_s)
            try:
                stored = client.submit_label(leased["query_id"], lab.y_r, lab.y_c, lab.z0,
                                             lab.z1, submission_id=new_submission_id())
            except ApiError as exc:
                if exc.status != 409:  # 409: the query was withdrawn or filled meanwhile
                    raise
                continue
            given += 1
            idle_since = time.monotonic()
            if on_label is not None:
                on_label(stored)
    return given
