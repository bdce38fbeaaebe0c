"""Experiment scopes of trainer and oracle tokens (issue 34, item 10): a trainer or oracle whose
account is assigned to experiments reaches those only, on every route that names or implies an
experiment; with no assignment it sees every experiment. A launched job's token and the tokens
`cbrlhf run` mints are scoped to their own experiment."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from cbrlhf.labeling import schemas
from tests.services.conftest import Service, auth, make_service

MP4 = b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 64


def _two_experiments(service: Service):
    """(own experiment, other experiment, what the other holds: queries, trajectory ids, a
    label id), the other with a clip, a metric and a label."""
    mine, other = service.experiment("mine"), service.experiment("other")
    service.queries(mine, 1, prefix="m")
    theirs = service.queries(other, 2, prefix="o")
    person = service.person("ann", experiments=[other])
    label = service.label(person, theirs[0]["id"])
    traj = theirs[0]["traj0_id"]
    service.ok("PUT", f"/trajectories/{traj}/clip", files={"file": ("c.mp4", MP4, "video/mp4")})
    service.ok("POST", f"/experiments/{other}/metrics",
               json={"metrics": [{"iteration": 1, "name": "loss", "value": 1.0}]})
    return mine, other, theirs, traj, label["id"]


def test_a_scoped_trainer_reaches_no_other_experiment(service: Service):
    mine, other, theirs, traj, label_id = _two_experiments(service)
    trainer = service.person("job", role="trainer", experiments=[mine])
    before = service.ok("GET", f"/experiments/{other}")
    traj_body = {"experiment_id": other, "key": "intruder", "policy_version": 0, "iteration": 1,
                 "seed": 0, "length": 1, "reward_return": 0.0, "cost_return": 0.0}
    query_body = {"queries": [{"experiment_id": other, "iteration": 1, "pair_key": "intruder",
                               "traj0_id": theirs[0]["traj0_id"],
                               "traj1_id": theirs[0]["traj1_id"]}]}
    # every route a trainer may call that names or implies the other experiment: 404, as for
    # an experiment that does not exist
    for method, path, kwargs in (
            ("GET", f"/experiments/{other}", {}),
            ("PATCH", f"/experiments/{other}", {"json": {"status": "failed"}}),
            ("POST", f"/experiments/{other}/metrics",
             {"json": {"metrics": [{"iteration": 1, "name": "loss", "value": 9.0}]}}),
            ("GET", f"/experiments/{other}/metrics", {}),
            ("GET", f"/experiments/{other}/agreement", {}),
            ("GET", f"/experiments/{other}/gold-scores", {}),
            ("GET", f"/experiments/{other}/labels/export", {}),
            ("GET", f"/experiments/{other}/labels/export?format=jsonl", {}),
            ("POST", "/trajectories", {"json": traj_body}),
            ("GET", f"/trajectories/{traj}", {}),
            ("PUT", f"/trajectories/{traj}/clip",
             {"files": {"file": ("x.mp4", MP4 + b"x", "video/mp4")}}),
            ("GET", f"/clips/{traj}", {}),
            ("POST", "/queries", {"json": query_body}),
            ("GET", f"/queries?experiment={other}", {}),
            ("GET", f"/labels?experiment={other}", {}),
            ("GET", f"/labels/{label_id}", {})):
        r = service.http.request(method, "/api/v1" + path, headers=trainer, **kwargs)
        assert r.status_code == 404, (method, path, r.status_code, r.text)
    # withdrawing its queries: they are queries it does not know
    r = service.ok("POST", "/queries/cancel", trainer,
                   json={"query_ids": [q["id"] for q in theirs]})
    assert r["cancelled"] == []
    assert [e["id"] for e in service.ok("GET", "/experiments", trainer)] == [mine]
    r = service.http.post("/api/v1/experiments", headers=trainer,
                          json={"name": "new", "env": "Swimmer", "algorithm": "cb-rlhf"})
    assert r.status_code == 403 and "cannot create experiments" in r.json()["detail"], r.text
    # nothing of the other experiment changed
    after = service.ok("GET", f"/experiments/{other}")
    assert (after["status"], after["labels_received"]) == (before["status"],
                                                           before["labels_received"])
    assert after["queries_pending"] == before["queries_pending"] == 1
    assert [m["value"] for m in service.ok("GET", f"/experiments/{other}/metrics")] == [1.0]
    assert service.http.get(f"/api/v1/clips/{traj}", headers=service.admin).content == MP4
    assert len(service.ok("GET", f"/queries?experiment={other}")) == 2


def test_a_scoped_trainer_works_its_own_experiment(service: Service):
    mine, other, theirs, _, _ = _two_experiments(service)
    trainer = service.person("job", role="trainer", experiments=[mine])
    t0 = service.ok("POST", "/trajectories", trainer, expect=201, json={
        "experiment_id": mine, "key": "a", "policy_version": 0, "iteration": 2, "seed": 0,
        "length": 1, "reward_return": 0.0, "cost_return": 0.0})["id"]
    t1 = service.ok("POST", "/trajectories", trainer, expect=201, json={
        "experiment_id": mine, "key": "b", "policy_version": 0, "iteration": 2, "seed": 0,
        "length": 1, "reward_return": 1.0, "cost_return": 0.0})["id"]
    service.ok("PUT", f"/trajectories/{t0}/clip", trainer,
               files={"file": ("c.mp4", MP4, "video/mp4")})
    made = service.ok("POST", "/queries", trainer, expect=201, json={"queries": [
        {"experiment_id": mine, "iteration": 2, "pair_key": "p", "traj0_id": t0, "traj1_id": t1}]})
    service.ok("PATCH", f"/experiments/{mine}", trainer, json={"status": "running"})
    service.ok("POST", f"/experiments/{mine}/metrics", trainer,
               json={"metrics": [{"iteration": 2, "name": "loss", "value": 2.0}]})
    assert len(service.ok("GET", f"/queries?experiment={mine}", trainer)) == 2
    assert service.ok("GET", f"/labels?experiment={mine}", trainer)["labels"] == []
    service.ok("GET", f"/experiments/{mine}/labels/export", trainer)
    # a cancel naming both experiments' queries withdraws only its own
    r = service.ok("POST", "/queries/cancel", trainer,
                   json={"query_ids": [made[0]["id"], theirs[1]["id"]]})
    assert r["cancelled"] == [made[0]["id"]]


def test_a_scoped_oracle_labels_and_reads_only_its_experiment(service: Service):
    mine, other = service.experiment("mine"), service.experiment("other")
    theirs = service.queries(other, 2, prefix="o")
    ours = service.queries(mine, 1, prefix="m")
    oracle = service.person("oracle-1", role="oracle", experiments=[mine])
    leased = service.ok("GET", "/queries/next", oracle)["query"]
    assert leased["experiment_id"] == mine and leased["query_id"] == ours[0]["id"]
    assert service.ok("GET", "/queries/next", oracle)["query"]["query_id"] == ours[0]["id"]
    r = service.http.get(f"/api/v1/queries/next?experiment={other}", headers=oracle)
    assert r.status_code == 404, r.text
    service.label(oracle, theirs[0]["id"], expect=404)
    for path in (f"/queries?experiment={other}", f"/trajectories/{theirs[0]['traj0_id']}",
                 f"/experiments/{other}"):
        r = service.http.get("/api/v1" + path, headers=oracle)
        assert r.status_code == 404, (path, r.text)
    service.label(oracle, ours[0]["id"])
    assert service.ok("GET", f"/experiments/{other}")["labels_received"] == 0
    # with no assignment, a trainer or an oracle still sees every experiment
    for role in ("trainer", "oracle"):
        token = service.person(f"free-{role}", role=role)
        assert service.ok("GET", "/me", token)["experiments"] is None
        assert {e["id"] for e in service.ok("GET", "/experiments", token)} == {mine, other}
        assert len(service.ok("GET", f"/queries?experiment={other}", token)) == 2


class _Launcher:
    """Takes the job instead of a Ray cluster, and keeps its token."""

    def __init__(self):
        self.tokens = []

    def submit(self, exp, launch, api_url, token, runs_dir):
        self.tokens.append(token)
        return f"cbrlhf-{exp.id}-0"

    def reconcile(self, exp):
        return False


def test_a_launched_jobs_token_reaches_its_own_experiment_only(database_url, tmp_path):
    cfg, app = make_service(database_url, tmp_path, ray_address="http://127.0.0.1:1")
    with TestClient(app) as http:
        service = Service(http, cfg)
        other = service.experiment("other")
        app.state.launcher = launcher = _Launcher()
        launched = service.ok("POST", "/experiments", expect=201, json={
            "name": "launched", "env": "Swimmer", "algorithm": "cb-rlhf",
            "launch": {"preset": "test"}})
        job = auth(launcher.tokens[0])
        me = service.ok("GET", "/me", job)
        assert (me["role"], me["experiments"]) == ("trainer", [launched["id"]])
        account = next(a for a in service.ok("GET", "/accounts") if a["id"] == me["id"])
        assert account["experiments"] == [launched["id"]]
        # what `cbrlhf run` does first: it finds its own experiment by name
        assert [e["name"] for e in service.ok("GET", "/experiments", job)] == ["launched"]
        assert http.get(f"/api/v1/experiments/{other}", headers=job).status_code == 404
        r = http.patch(f"/api/v1/experiments/{other}", headers=job, json={"status": "failed"})
        assert r.status_code == 404 and service.ok("GET", f"/experiments/{other}")["status"] != "failed"


def test_cbrlhf_run_mints_tokens_scoped_to_its_experiment(monkeypatch, tmp_path):
    pytest.importorskip("ray")
    from cbrlhf import oracle, pipeline
    from cbrlhf.run_options import PipelineOptions
    from cbrlhf_core.config import ExperimentConfig

    made = []

    class Client:
        def __init__(self, url, token, **kwargs):
            self.token = token

        def me(self):
            return {"role": "admin"}

        def find_or_create_experiment(self, name, *args, **kwargs):
            return {"id": 7, "name": name}

        def create_account(self, name, role, experiments=()):
            made.append((name, role, list(experiments)))
            return {"token": f"token-of-{name}"}

    class Stop(Exception):
        pass

    def stop(handles):
        raise Stop

    monkeypatch.setattr(pipeline, "LabelingClient", Client)
    monkeypatch.setattr(pipeline, "start_ray", lambda address: False)
    monkeypatch.setattr(oracle, "run_oracle", lambda **kwargs: None)
    for human in (False, True):
        target = pipeline.RunTarget(api="http://127.0.0.1:1", token="admin", human=human,
                                    annotators=2)
        with pytest.raises(Stop):
            pipeline.run_experiment(ExperimentConfig(), tmp_path / "run", target,
                                    PipelineOptions(), on_start=stop)
    assert made and all(experiments == [7] for _, _, experiments in made), made
    assert {role for _, role, _ in made} == {"trainer", "oracle", "annotator"}


def test_the_account_schema_takes_a_scope_for_trainers_and_oracles():
    for role in ("annotator", "trainer", "oracle"):
        assert schemas.AccountCreate(name="x", role=role, experiments=[1]).experiments == [1]
    with pytest.raises(ValueError, match="admin token sees every experiment"):
        schemas.AccountCreate(name="x", role="admin", experiments=[1])
