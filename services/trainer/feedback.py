"""The core's FeedbackSource over the labeling service: the trainer cannot tell a person in the
browser from the HTTP oracle, nor either from the in-process oracle."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence

from cbrlhf_core.data.trajectory import Trajectory, TrajectoryPair
from cbrlhf_core.feedback import Label
from services.labeling.client import LabelingClient

log = logging.getLogger("cbrlhf.trainer")
RenderClips = Callable[[Sequence[Trajectory]], list[bytes]]


class HttpFeedbackSource:
    """Registers the pairs' trajectories (and their MP4 clips, if `render_clips` is given) and
    one query per pair, then reads labels after its cursor until every query has the labels it
    wants or `timeout_s` passes; then the unanswered queries are withdrawn and the iteration
    goes on with what arrived. Every call is idempotent, so a restarted trainer re-registers
    nothing, and the cursor (in `state_dict`) means no label is read twice."""

    def __init__(self, client: LabelingClient, experiment_id: int, *, timeout_s: float = 600.0,
                 poll_s: float = 0.5, labels_per_query: int | None = None,
                 render_clips: RenderClips | None = None,
                 on_progress: Callable[[int, int], None] | None = None):
        self.client = client
        self.experiment_id = experiment_id
        self.timeout_s = timeout_s
        self.poll_s = poll_s
        self.labels_per_query = labels_per_query
        self.render_clips = render_clips
        self.on_progress = on_progress
        self.cursor = 0
        self.last_round: dict = {}
        self.render_s = 0.0

    def state_dict(self) -> dict:
        return {"cursor": self.cursor}

    def load_state_dict(self, state: dict) -> None:
        self.cursor = int(state.get("cursor", 0))

    def _register(self, tau: Trajectory, key: str, iteration: int) -> dict:
        return self.client.register_trajectory(
            experiment_id=self.experiment_id, key=key, policy_version=int(tau.policy_version),
            iteration=iteration, seed=int(tau.seed), length=len(tau),
            reward_return=float(tau.rewards.sum()), cost_return=float(tau.costs.sum()),
            rewards=[float(x) for x in tau.rewards], costs=[float(x) for x in tau.costs])

    def _upload_clips(self, records: list[dict], trajectories: list[Trajectory]) -> None:
        """Render (in parallel, on the rollout workers) and upload the clips still missing:
        a resumed iteration re-renders nothing that the service already holds."""
        todo = [(rec, tau) for rec, tau in zip(records, trajectories) if not rec["has_clip"]]
        if self.render_clips is None or not todo:
            return
        t = time.monotonic()
        clips = self.render_clips([tau for _, tau in todo])
        self.render_s = time.monotonic() - t
        for (rec, _), clip in zip(todo, clips):
            self.client.upload_clip(rec["id"], clip, name=f"{rec['id']}.mp4")

    def label(self, pairs: Sequence[TrajectoryPair], iteration: int) -> list[Label]:
        if not pairs:
            return []
        started = time.monotonic()
        trajectories = [tau for p in pairs for tau in (p.tau0, p.tau1)]
        keys = [f"{p.pair_key}/{side}" for p in pairs for side in (0, 1)]
        records = [self._register(tau, key, iteration) for tau, key in zip(trajectories, keys)]
        t_register = time.monotonic()
        self._upload_clips(records, trajectories)
        t_clips = time.monotonic()
        queries = []
        for i, p in enumerate(pairs):
            t0, t1 = records[2 * i]["id"], records[2 * i + 1]["id"]
            q = {"experiment_id": self.experiment_id, "iteration": iteration,
                 "pair_key": p.pair_key, "traj0_id": t0, "traj1_id": t1}
            if self.labels_per_query is not None:
                q["labels_wanted"] = self.labels_per_query
            queries.append(q)
        created = self.client.create_queries(queries)
        wanted = {q["pair_key"]: q["labels_wanted"] for q in created}
        ids = {q["pair_key"]: q["id"] for q in created}
        got: dict[str, list[Label]] = {k: [] for k in wanted}
        total = sum(wanted.values())
        deadline = time.monotonic() + self.timeout_s
        while True:
            page = self.client.labels_since(self.experiment_id, self.cursor)
            for lab in page["labels"]:
                if lab["pair_key"] in got:
                    got[lab["pair_key"]].append(Label(lab["pair_key"], lab["y_r"], lab["y_c"],
                                                      lab["z0"], lab["z1"], lab["annotator"]))
            self.cursor = page["cursor"]
            received = sum(len(v) for v in got.values())
            if self.on_progress is not None:
                self.on_progress(received, total)
            if received >= total or all(len(got[k]) >= wanted[k] for k in wanted):
                break
            if page["labels"]:
                continue  # there may be more pages
            if time.monotonic() > deadline:
                missing = [ids[k] for k in wanted if len(got[k]) < wanted[k]]
                self.client.cancel_queries(missing)
                log.warning("iteration %d: %d of %d labels arrived within %.0f s; going on with "
                            "them and withdrawing %d queries", iteration, received, total,
                            self.timeout_s, len(missing))
                break
            time.sleep(self.poll_s)
        self.last_round = {"wanted": total, "received": received, "timed_out": received < total,
                           "register_s": t_register - started, "clips_s": t_clips - t_register,
                           "wait_s": time.monotonic() - t_clips}
        return [lab for k in wanted for lab in got[k]]

    def post_metrics(self, iteration: int, metrics: dict) -> None:
        """Finite numbers only (a NaN is a missing value, not a measurement)."""
        values = {k: float(v) for k, v in metrics.items()
                  if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)}
        self.client.post_metrics(self.experiment_id, iteration, values)
