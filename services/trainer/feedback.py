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
    one query per pair, and reads labels after its cursor.

    Sync (`label`): waits until every query has the labels it wants or `timeout_s` passes;
    then the unanswered queries are withdrawn and the iteration goes on with what arrived.
    Async (`submit`, `collect`, `pending`, `withdraw`): never waits; the queries it has asked
    for are kept with the answers each still wants. Every call is idempotent, so a restarted
    trainer re-registers nothing, and the cursor and the waiting queries (in `state_dict`)
    mean no label is read twice."""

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
        self.waiting: dict[str, dict] = {}
        """pair key -> {"id": query id, "wanted": answers it asks for, "got": answers read}"""
        self.last_round: dict = {}

    def state_dict(self) -> dict:
        return {"cursor": self.cursor, "waiting": {k: dict(v) for k, v in self.waiting.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.cursor = int(state.get("cursor", 0))
        self.waiting = {k: dict(v) for k, v in state.get("waiting", {}).items()}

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
        self.last_round["render_s"] = time.monotonic() - t
        for (rec, _), clip in zip(todo, clips):
            self.client.upload_clip(rec["id"], clip, name=f"{rec['id']}.mp4")

    def round_metrics(self) -> dict[str, float]:
        """What the last iteration's feedback stage measured (the trainer logs it), once."""
        round_, self.last_round = self.last_round, {}
        out = {"labels/timed_out": float(bool(round_.get("timed_out"))),
               "time/feedback_wait_s": round_.get("wait_s", 0.0),  # async never waits
               "time/feedback_render_s": round_.get("render_s", 0.0)}
        out.update({f"time/feedback_{k}": round_[k] for k in ("register_s", "clips_s")
                    if k in round_})
        return out

    # ------------------------------------------------------------------ async
    def submit(self, pairs: Sequence[TrajectoryPair], iteration: int) -> None:
        """Register the pairs' trajectories, clips and queries; wait for nothing."""
        if not pairs:
            return
        started = time.monotonic()
        self.last_round = {}
        trajectories = [tau for p in pairs for tau in (p.tau0, p.tau1)]
        keys = [f"{p.pair_key}/{side}" for p in pairs for side in (0, 1)]
        records = [self._register(tau, key, iteration) for tau, key in zip(trajectories, keys)]
        t_register = time.monotonic()
        self._upload_clips(records, trajectories)
        t_clips = time.monotonic()
        queries = []
        for i, p in enumerate(pairs):
            q = {"experiment_id": self.experiment_id, "iteration": iteration,
                 "pair_key": p.pair_key, "traj0_id": records[2 * i]["id"],
                 "traj1_id": records[2 * i + 1]["id"]}
            if self.labels_per_query is not None:
                q["labels_wanted"] = self.labels_per_query
            queries.append(q)
        for q in self.client.create_queries(queries):
            self.waiting.setdefault(q["pair_key"], {"id": q["id"], "wanted": q["labels_wanted"],
                                                    "got": 0})
        self.last_round.update(wanted=sum(self.waiting[p.pair_key]["wanted"]
                                          - self.waiting[p.pair_key]["got"] for p in pairs),
                               register_s=t_register - started, clips_s=t_clips - t_register)

    def collect(self) -> list[Label]:
        """Every label stored after the cursor for a waiting query (all pages)."""
        out: list[Label] = []
        while True:
            page = self.client.labels_since(self.experiment_id, self.cursor)
            for lab in page["labels"]:
                entry = self.waiting.get(lab["pair_key"])
                if entry is None:
                    continue  # a withdrawn query's late answer, or another run's
                out.append(Label(lab["pair_key"], lab["y_r"], lab["y_c"], lab["z0"], lab["z1"],
                                 lab["annotator"]))
                entry["got"] += 1
                if entry["got"] >= entry["wanted"]:
                    del self.waiting[lab["pair_key"]]
            self.cursor = page["cursor"]
            if not page["labels"]:
                return out

    def pending(self) -> list[str]:
        return list(self.waiting)

    def withdraw(self, pair_keys: Sequence[str], *, keep_started: bool = True) -> list[str]:
        """Cancel the queries of these pairs in the service. With `keep_started`, a query
        partly answered, or leased to someone now, stays."""
        entries = {k: self.waiting[k] for k in pair_keys if k in self.waiting
                   and not (keep_started and self.waiting[k]["got"] > 0)}
        if not entries:
            return []
        ids = [e["id"] for e in entries.values()]
        cancelled = set(self.client.cancel_queries(ids, keep_leased=keep_started)["cancelled"])
        gone = [k for k, e in entries.items() if e["id"] in cancelled or not keep_started]
        for k in gone:
            del self.waiting[k]
        return gone

    # ------------------------------------------------------------------ sync
    def label(self, pairs: Sequence[TrajectoryPair], iteration: int) -> list[Label]:
        if not pairs:
            return []
        self.submit(pairs, iteration)
        t_asked = time.monotonic()
        keys = {p.pair_key for p in pairs}
        total = self.last_round["wanted"]
        got: list[Label] = []
        deadline = t_asked + self.timeout_s
        while True:
            got += [lab for lab in self.collect() if lab.pair_key in keys]
            if self.on_progress is not None:
                self.on_progress(len(got), total)
            missing = [k for k in keys if k in self.waiting]
            if not missing:
                break
            if time.monotonic() > deadline:
                self.withdraw(missing, keep_started=False)
                log.warning("iteration %d: %d of %d labels arrived within %.0f s; going on with "
                            "them and withdrawing %d queries", iteration, len(got), total,
                            self.timeout_s, len(missing))
                break
            time.sleep(self.poll_s)
        self.last_round.update(received=len(got), timed_out=len(got) < total,
                               wait_s=time.monotonic() - t_asked)
        order = {p.pair_key: i for i, p in enumerate(pairs)}
        return sorted(got, key=lambda lab: order[lab.pair_key])  # pair order, as the oracle's

    def post_metrics(self, iteration: int, metrics: dict) -> None:
        """Finite numbers only (a NaN is a missing value, not a measurement)."""
        values = {k: float(v) for k, v in metrics.items()
                  if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)}
        self.client.post_metrics(self.experiment_id, iteration, values)
