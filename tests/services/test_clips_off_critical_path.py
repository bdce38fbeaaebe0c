"""Clips off the trainer's critical path, on SQLite and PostgreSQL: the synthetic oracle's
queries go out before their clips exist, and the clips follow; people's queries wait for
their clips; clips still rendering at a crash are rendered after the restart."""

from __future__ import annotations

import threading

import numpy as np
import torch

from cbrlhf.labeling.client import LabelingClient
from cbrlhf.trainer.feedback import HttpFeedbackSource
from tests.services.conftest import ADMIN_TOKEN
from tests.services.test_oracle_e2e import random_pairs


class HeldRender:
    """The rollout workers' renderer, at the boundary: each job's clips are ready once the
    test releases them, and the job records how many queries the service held when the
    trainer first waited for it."""

    def __init__(self, admin: LabelingClient, exp: int, released: bool = False,
                 says_done: bool = True):
        self.admin, self.exp = admin, exp
        self.says_done = says_done  # False: a slow renderer, never done before it is asked
        self.release = threading.Event()
        if released:
            self.release.set()
        self.queries_when_waited: list[int] = []
        self.rendered = 0

    def __call__(self, trajectories, ids):
        render = self

        class Job:
            def done(self) -> bool:
                return render.says_done and render.release.is_set()

            def result(self) -> None:
                render.queries_when_waited.append(len(render.admin.queries(render.exp)))
                assert render.release.wait(10), "the test never released the clips"
                for traj_id in ids:  # as a clip worker uploads what it rendered
                    render.admin.upload_clip(traj_id, b"\x00\x00\x00\x18ftypmp42" + bytes(16),
                                             name=f"{traj_id}.mp4")
                render.rendered += len(trajectories)

        return Job()


def _setup(url: str, name: str):
    admin = LabelingClient(url, ADMIN_TOKEN)
    exp = admin.create_experiment(name, "Swimmer", "cb-rlhf")["id"]
    trainer = LabelingClient(url, admin.create_account(f"{name}-trainer", "trainer")["token"])
    return admin, exp, trainer


def _has_clip(source: HttpFeedbackSource, pairs, iteration: int) -> list[bool]:
    return [rec["has_clip"] for rec in source.client.register_trajectories(
        [source._registration(tau, f"{p.pair_key}/{side}", iteration)
         for p in pairs for side, tau in enumerate((p.tau0, p.tau1))])]


def test_the_oracles_queries_go_out_before_their_clips_which_follow(server):
    admin, exp, trainer = _setup(server, "oracle")
    render = HeldRender(admin, exp)
    source = HttpFeedbackSource(trainer, exp, render_clips=render, clips_first=False)
    pairs = random_pairs(3, 1, np.random.default_rng(0))
    source.submit(pairs, 1)  # returns with the clips still rendering
    assert len(admin.queries(exp)) == 3
    assert _has_clip(source, pairs, 1) == [False] * 6
    render.release.set()
    later = random_pairs(2, 2, np.random.default_rng(1))
    source.submit(later, 2)  # uploads the first iteration's clips, starts the second's
    assert _has_clip(source, pairs, 1) == [True] * 6
    assert _has_clip(source, later, 2) == [False] * 4
    source.finish_clips()
    assert _has_clip(source, later, 2) == [True] * 4
    assert render.queries_when_waited == [3, 5]  # waited for only after the queries were out
    assert "time/feedback_render_s" in source.round_metrics()


def test_the_trainer_waits_for_clips_only_when_rendering_falls_rounds_behind(server):
    from cbrlhf.trainer.feedback import ROUNDS_RENDERING_MAX

    admin, exp, trainer = _setup(server, "behind")
    render = HeldRender(admin, exp, released=True, says_done=False)
    source = HttpFeedbackSource(trainer, exp, render_clips=render, clips_first=False)
    rng = np.random.default_rng(0)
    for k in range(1, ROUNDS_RENDERING_MAX + 2):  # the rounds the bound lets render
        source.submit(random_pairs(2, k, rng), k)
    assert render.queries_when_waited == []  # no submit waited for a clip
    source.submit(random_pairs(2, 9, rng), 9)  # one round more than the bound
    assert render.queries_when_waited == [2 * (ROUNDS_RENDERING_MAX + 1)]  # the oldest only
    assert render.rendered == 4 and len(source.rendering) == ROUNDS_RENDERING_MAX + 1
    source.finish_clips()
    assert render.rendered == 4 * (ROUNDS_RENDERING_MAX + 2) and source.rendering == []


def test_peoples_queries_are_published_only_with_their_clips(server):
    admin, exp, trainer = _setup(server, "people")
    render = HeldRender(admin, exp, released=True)
    source = HttpFeedbackSource(trainer, exp, render_clips=render)  # clips_first: the default
    pairs = random_pairs(3, 1, np.random.default_rng(0))
    source.submit(pairs, 1)
    assert render.queries_when_waited == [0]  # the clips were ready before any query
    assert len(admin.queries(exp)) == 3
    assert _has_clip(source, pairs, 1) == [True] * 6


def test_clips_rendering_at_a_crash_are_rendered_after_the_restart(server, tmp_path):
    admin, exp, trainer = _setup(server, "crash")
    source = HttpFeedbackSource(trainer, exp, render_clips=HeldRender(admin, exp),
                                clips_first=False)
    pairs = random_pairs(2, 1, np.random.default_rng(0))
    source.submit(pairs, 1)
    torch.save({"feedback": source.state_dict()}, tmp_path / "checkpoint.pt")  # then it dies
    render = HeldRender(admin, exp, released=True)
    again = HttpFeedbackSource(trainer, exp, render_clips=render, clips_first=False)
    again.load_state_dict(torch.load(tmp_path / "checkpoint.pt", weights_only=False)["feedback"])
    assert _has_clip(again, pairs, 1) == [False] * 4
    again.finish_clips()
    assert render.rendered == 4 and _has_clip(again, pairs, 1) == [True] * 4
