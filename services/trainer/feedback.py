"""The core's FeedbackSource over the labeling service: the trainer cannot tell a person in the
browser from the HTTP oracle, nor either from the in-process oracle."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from cbrlhf.labeling.client import LabelingClient
from cbrlhf_core.data.trajectory import Trajectory, TrajectoryPair
from cbrlhf_core.feedback import Label

log = logging.getLogger("cbrlhf.trainer")
STILL_WAITING_LOG_S = 60.0


class ClipJob(Protocol):
    """Clips being rendered and uploaded (by the clip workers): `result()` waits until they
    are all in the service; `done()` says, without waiting, whether they are."""

    def result(self) -> object: ...

    def done(self) -> bool: ...


ROUNDS_RENDERING_MAX = 2
"""Rounds of clips that may still be rendering when the next round is submitted: the
rendering lags the trainer by up to this many iterations before the trainer waits for it, so a
renderer slower than training holds it back instead of piling up clips without bound."""


RenderClips = Callable[[Sequence[Trajectory], Sequence[int]], ClipJob]
"""Starts rendering the trajectories' clips, each to be uploaded as the clip of the trajectory
id beside it, and returns at once (RolloutPool.upload_clips_async bound to the service): the
videos never pass through the trainer."""


@dataclass
class _ClipUpload:
    """Clips of registered trajectories that are rendering or still to render."""

    ids: list[int]
    trajectories: list[Trajectory]
    job: ClipJob | None = None  # None: not started (restored from a checkpoint)
    waited_s: float = field(default=0.0)


class HttpFeedbackSource:
    """Registers the pairs' trajectories (and their MP4 clips, if `render_clips` is given) and
    one query per pair, and reads labels after its cursor.

    Clips: with `clips_first` (people label) a query is published only once its clips are
    uploaded. Without it (the synthetic oracle, which reads the ground truth) the queries go
    out as soon as the pairs are registered, and the clips render on the workers while the
    trainer goes on; each `submit` uploads those that are ready (waiting only when more than
    ROUNDS_RENDERING_MAX rounds are behind), `finish_clips()` waits for all of them, and the
    trajectories still without a clip are in `state_dict`, so a restart renders them too.

    Sync (`label`): waits until every query has the labels it wants or `timeout_s` passes;
    then the unanswered queries are withdrawn and the iteration goes on with what arrived.
    Async (`submit`, `collect`, `pending`, `withdraw`): never waits; the queries it has asked
    for are kept with the answers each still wants. Every call is idempotent, so a restarted
    trainer re-registers nothing, and the cursor and the waiting queries (in `state_dict`)
    mean no label is read twice.

    A trainer resumed from its checkpoint repeats the interrupted iteration, whose queries the
    service may already hold with answers: the labels read for a query this state has not
    asked are kept until the repeated `submit` asks it again, and are then read as if they had
    just arrived. A withdrawn query stays readable until the next `collect`, which reads the
    answers stored before its cancel."""

    def __init__(self, client: LabelingClient, experiment_id: int, *, timeout_s: float = 600.0,
                 poll_s: float = 0.2, labels_per_query: int | None = None,
                 render_clips: RenderClips | None = None, clips_first: bool = True,
                 on_progress: Callable[[int, int], None] | None = None):
        self.client = client
        self.experiment_id = experiment_id
        self.timeout_s = timeout_s
        self.poll_s = poll_s
        self.labels_per_query = labels_per_query
        self.render_clips = render_clips
        self.clips_first = clips_first
        self.rendering: list[_ClipUpload] = []
        self.on_progress = on_progress
        self.cursor = 0
        self.waiting: dict[str, dict] = {}
        """pair key -> {"id": query id, "wanted": answers it asks for, "got": answers read,
        "withdrawn": cancelled, read until the next collect}"""
        self.unasked: dict[str, list[dict]] = {}
        """Labels read for queries this state has not asked: a resumed iteration's, until its
        submit asks them again."""
        self.claimed: list[dict] = []
        """Those labels once asked again: the next collect reads them first."""
        self.last_round: dict = {}

    def state_dict(self) -> dict:
        return {"cursor": self.cursor, "waiting": {k: dict(v) for k, v in self.waiting.items()},
                "claimed": list(self.claimed),
                "unrendered": [{"ids": u.ids, "trajectories": u.trajectories}
                               for u in self.rendering]}

    def load_state_dict(self, state: dict) -> None:
        self.cursor = int(state.get("cursor", 0))
        self.waiting = {k: dict(v) for k, v in state.get("waiting", {}).items()}
        self.claimed = list(state.get("claimed", []))
        self.unasked = {}
        self.rendering = [_ClipUpload(list(u["ids"]), list(u["trajectories"]))
                          for u in state.get("unrendered", [])]

    def _registration(self, tau: Trajectory, key: str, iteration: int) -> dict:
        return dict(
            experiment_id=self.experiment_id, key=key, policy_version=int(tau.policy_version),
            iteration=iteration, seed=int(tau.seed), length=len(tau),
            reward_return=float(tau.rewards.sum()), cost_return=float(tau.costs.sum()),
            rewards=[float(x) for x in tau.rewards], costs=[float(x) for x in tau.costs])

    def _start_clips(self, records: list[dict], trajectories: list[Trajectory]) -> None:
        """Start rendering (in parallel, on the rollout workers) the clips still missing: a
        resumed iteration re-renders nothing that the service already holds. With
        `clips_first` wait for them and upload them now."""
        todo = [(rec, tau) for rec, tau in zip(records, trajectories) if not rec["has_clip"]]
        if self.render_clips is None or not todo:
            return
        upload = _ClipUpload([rec["id"] for rec, _ in todo], [tau for _, tau in todo])
        upload.job = self.render_clips(upload.trajectories, upload.ids)
        self.rendering.append(upload)
        if self.clips_first:
            self.finish_clips()

    def finish_clips(self, behind: int = 0) -> None:
        """Forget the rounds whose clips are uploaded, oldest first, waiting for a round only
        while more than `behind` rounds would still be rendering (0: wait for every one). The
        time waited is the trainer's share of the rendering (`time/feedback_render_s`)."""
        for upload in self.rendering:  # a restored checkpoint's rounds start rendering now
            if upload.job is None and self.render_clips is not None:
                upload.job = self.render_clips(upload.trajectories, upload.ids)
        while self.rendering:
            upload = self.rendering[0]
            if (len(self.rendering) <= behind and upload.job is not None
                    and not upload.job.done()):
                return
            t = time.monotonic()
            if upload.job is not None:
                upload.job.result()
            self.last_round["render_s"] = (self.last_round.get("render_s", 0.0)
                                           + time.monotonic() - t)
            self.rendering.pop(0)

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
        self.last_round = {}
        # the earlier iterations' clips, rendered while the trainer went on
        self.finish_clips(behind=0 if self.clips_first else ROUNDS_RENDERING_MAX)
        started = time.monotonic()
        trajectories = [tau for p in pairs for tau in (p.tau0, p.tau1)]
        keys = [f"{p.pair_key}/{side}" for p in pairs for side in (0, 1)]
        records = self.client.register_trajectories(
            [self._registration(tau, key, iteration) for tau, key in zip(trajectories, keys)])
        t_register = time.monotonic()
        self._start_clips(records, trajectories)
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
            if q["pair_key"] not in self.waiting:
                self.waiting[q["pair_key"]] = {"id": q["id"], "wanted": q["labels_wanted"],
                                               "got": 0}
                self.claimed += self.unasked.pop(q["pair_key"], [])
        # labels of this or an earlier iteration still unasked belong to no query it will ask
        self.unasked = {k: labs for k, labs in self.unasked.items()
                        if labs[0]["iteration"] > iteration}
        self.last_round.update(wanted=sum(self.waiting[p.pair_key]["wanted"]
                                          - self.waiting[p.pair_key]["got"] for p in pairs),
                               register_s=t_register - started, clips_s=t_clips - t_register)

    def collect(self) -> list[Label]:
        """Every label for a waiting query: those claimed by the last submit, then those
        stored after the cursor (all pages)."""
        out: list[Label] = []
        fields = ("pair_key", "iteration", "y_r", "y_c", "z0", "z1", "annotator")
        arrived, self.claimed = self.claimed, []
        while True:
            for lab in arrived:
                entry = self.waiting.get(lab["pair_key"])
                if entry is None:
                    self.unasked.setdefault(lab["pair_key"], []).append(
                        {f: lab[f] for f in fields})
                    continue
                out.append(Label(lab["pair_key"], lab["y_r"], lab["y_c"], lab["z0"], lab["z1"],
                                 lab["annotator"]))
                entry["got"] += 1
                if entry["got"] >= entry["wanted"]:
                    del self.waiting[lab["pair_key"]]
            page = self.client.labels_since(self.experiment_id, self.cursor)
            if not page["labels"]:
                break
            arrived, self.cursor = page["labels"], page["cursor"]
        # the cursor is past every cancel made before this call: no answer can follow one
        self.waiting = {k: e for k, e in self.waiting.items() if not e.get("withdrawn")}
        return out

    def pending(self) -> list[str]:
        return [k for k, e in self.waiting.items() if not e.get("withdrawn")]

    def withdraw(self, pair_keys: Sequence[str], *, keep_started: bool = True) -> list[str]:
        """Cancel the queries of these pairs in the service; returns the keys it reports
        withdrawn, now or by an earlier call (a resumed iteration repeats its withdrawals),
        never a complete query's. With `keep_started`, the service keeps those someone has
        started: a live lease, or an answer in, read or not."""
        live = set(self.pending())
        entries = {k: self.waiting[k] for k in pair_keys if k in live}
        if not entries:
            return []
        ids = [e["id"] for e in entries.values()]
        cancelled = set(self.client.cancel_queries(ids, keep_started=keep_started)["cancelled"])
        gone = [k for k, e in entries.items() if e["id"] in cancelled]
        for k in gone:
            self.waiting[k]["withdrawn"] = True
        return gone

    def wait_for_labels(self) -> list[Label]:
        """Block until a label arrives for a waiting query, or none is left waiting, however
        long that takes (`feedback.wait_first_label`); returns what arrived. Progress goes to
        `on_progress`, and a line to the log every STILL_WAITING_LOG_S."""
        started = noted = time.monotonic()
        while True:
            got = self.collect()
            waiting = [self.waiting[k] for k in self.pending()]
            if got or not waiting:
                self.last_round["wait_s"] = (self.last_round.get("wait_s", 0.0)
                                             + time.monotonic() - started)
                return got
            if self.on_progress is not None:
                self.on_progress(0, sum(e["wanted"] - e["got"] for e in waiting))
            if time.monotonic() - noted >= STILL_WAITING_LOG_S:
                noted = time.monotonic()
                log.warning("still waiting for a label: %d queries asked, none answered in "
                            "%.0f s", len(waiting), noted - started)
            time.sleep(self.poll_s)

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
            missing = keys & set(self.pending())
            if not missing:
                break
            if time.monotonic() > deadline:
                withdrawn = self.withdraw(sorted(missing), keep_started=False)
                # what was answered before the cancel is stored: read it too
                got += [lab for lab in self.collect() if lab.pair_key in keys]
                log.warning("iteration %d: %d of %d labels arrived within %.0f s; going on with "
                            "them and withdrawing %d queries", iteration, len(got), total,
                            self.timeout_s, len(withdrawn))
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
