"""The labeling service's rules, each on SQLite and on PostgreSQL (FastAPI TestClient)."""

from __future__ import annotations

import csv
import io
import json
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlmodel import Session

from cbrlhf.labeling import db, label_writer, labels, query_queue
from cbrlhf.labeling.core.config import Settings, SettingsError
from cbrlhf.labeling.main import create_app
from cbrlhf.labeling.models import LabelRecord, utcnow
from tests.services.conftest import ADMIN_TOKEN, Service, auth, make_service

MP4 = b"\x00\x00\x00\x18ftypmp42\x00\x00\x00\x00mp42isom" + bytes(range(256)) * 8


# ------------------------------------------------------------------ tokens and roles
def test_writes_need_a_valid_token_of_the_right_role(service: Service):
    exp = service.experiment()
    annotator = service.person("ann", experiments=[exp])
    writes = [("POST", "/experiments", {"name": "x", "env": "Swimmer", "algorithm": "pebble"}),
              ("POST", "/accounts", {"name": "y", "role": "annotator"}),
              ("POST", "/trajectories", {}), ("POST", "/queries", {"queries": []}),
              ("POST", "/labels", {}), ("POST", f"/experiments/{exp}/metrics", {"metrics": []}),
              ("PATCH", f"/experiments/{exp}", {"status": "running"})]
    for method, path, body in writes:
        r = service.http.request(method, "/api/v1" + path, json=body)
        assert r.status_code == 401, (path, r.text)
        assert r.headers["www-authenticate"] == "Bearer"
        r = service.http.request(method, "/api/v1" + path, json=body, headers=auth("cbr_wrong"))
        assert r.status_code == 401 and "not valid" in r.json()["detail"]
    for method, path, body in writes[:4] + writes[5:]:
        r = service.http.request(method, "/api/v1" + path, json=body, headers=annotator)
        assert r.status_code == 403, (path, r.text)
        assert "role" in r.json()["detail"] and "annotator" in r.json()["detail"]
    trainer = service.person("tr", role="trainer")
    r = service.http.post("/api/v1/labels", headers=trainer, json={})
    assert r.status_code == 403  # trainers do not label


def test_revoked_tokens_stop_working(service: Service):
    who = service.person("bob")
    assert service.ok("GET", "/me", who)["name"] == "bob"
    bob = next(a for a in service.ok("GET", "/accounts") if a["name"] == "bob")
    assert service.ok("DELETE", f"/accounts/{bob['id']}/tokens")["status"] == "revoked 1 token(s)"
    assert service.http.get("/api/v1/me", headers=who).status_code == 401


def test_tokens_are_stored_hashed(service: Service):
    made = service.ok("POST", "/accounts", expect=201, json={"name": "carol", "role": "oracle"})
    engine = db.make_engine(service.settings.resolved_database_url)
    with engine.connect() as conn:
        dump = "\n".join(str(tuple(row)) for table in ("api_token", "account")
                         for row in conn.exec_driver_sql(f"SELECT * FROM {table}"))
    engine.dispose()
    assert made["token"] not in dump and ADMIN_TOKEN not in dump
    assert made["token"][:8] in dump  # only the prefix, to tell tokens apart


def test_refuses_to_start_without_a_strong_admin_token(tmp_path):
    url = f"sqlite:///{tmp_path / 'a.db'}"
    for token in (None, "admin", "changeme", "short"):
        with pytest.raises(SettingsError, match="CBRLHF_ADMIN_TOKEN"):
            create_app(Settings(data_dir=tmp_path, database_url=url, admin_token=token))
    # dev mode: a token is generated, written for the owner only, and works
    app = create_app(Settings(data_dir=tmp_path, database_url=url, dev=True))
    path = tmp_path / "admin-token"
    assert path.stat().st_mode & 0o077 == 0
    with TestClient(app) as http:
        r = http.get("/api/v1/me", headers=auth(path.read_text().strip()))
        assert r.status_code == 200 and r.json()["role"] == "admin"


# ------------------------------------------------------------------ experiments and visibility
def test_launch_needs_a_configured_cluster(service: Service):
    r = service.http.post("/api/v1/experiments", headers=service.admin, json={
        "name": "x", "env": "Swimmer", "algorithm": "parl", "launch": {"preset": "test"}})
    assert r.status_code == 422 and "CBRLHF_RAY_ADDRESS" in r.json()["detail"]
    r = service.http.post("/api/v1/experiments", headers=service.admin, json={
        "name": "y", "env": "Swimmer", "algorithm": "parl",
        "launch": {"overrides": ["sac.lr=1; rm -rf /"]}})
    assert r.status_code == 422  # nothing shell-like reaches the command line


def test_bad_experiments_get_a_message(service: Service):
    service.experiment("one")
    for body, words in (({"name": "one", "env": "Swimmer", "algorithm": "parl"}, "exists"),
                        ({"name": "two", "env": "Ant", "algorithm": "parl"}, "unknown env"),
                        ({"name": "two", "env": "Swimmer", "algorithm": "ppo"}, "unknown algorithm"),
                        ({"name": "two", "env": "Swimmer", "algorithm": "parl", "gold_rate": 2},
                         "gold_rate"),
                        ({"name": "two", "env": "Swimmer", "algorithm": "parl", "typo": 1}, "typo")):
        r = service.http.post("/api/v1/experiments", json=body, headers=service.admin)
        assert r.status_code in (409, 422) and words in r.json()["detail"], r.text


def test_annotators_see_only_their_experiments_and_no_ground_truth(service: Service):
    mine, other = service.experiment("mine"), service.experiment("other")
    who = service.person("ann", experiments=[mine])
    assert [e["id"] for e in service.ok("GET", "/experiments", who)] == [mine]
    assert service.http.get(f"/api/v1/experiments/{other}", headers=who).status_code == 404
    q = service.queries(other, 1)[0]
    assert service.http.get(f"/api/v1/trajectories/{q['traj0_id']}", headers=who).status_code == 404
    assert service.ok("GET", f"/queries/next?experiment={other}", who, expect=404)
    q = service.queries(mine, 1)[0]
    public = service.ok("GET", f"/trajectories/{q['traj0_id']}", who)
    assert "reward_return" not in public and "rewards" not in public and "seed" not in public
    leased = service.ok("GET", "/queries/next", who)["query"]
    assert leased["query_id"] == q["id"] and leased["ground_truth"] is None
    oracle = service.person("orc", role="oracle")
    private = service.ok("GET", f"/trajectories/{q['traj0_id']}", oracle)
    assert private["rewards"] == [1.0, 0.0]


# ------------------------------------------------------------------ trajectories and clips
def test_registering_twice_is_a_no_op_and_a_conflict_says_so(service: Service):
    exp = service.experiment()
    body = {"experiment_id": exp, "key": "k/0", "policy_version": 3, "iteration": 1, "seed": 7,
            "length": 2, "reward_return": 1.5, "cost_return": 0.0, "rewards": [1.0, 0.5],
            "costs": [0.0, 0.0]}
    first = service.ok("POST", "/trajectories", expect=201, json=body)
    again = service.ok("POST", "/trajectories", expect=200, json=body)
    assert again["id"] == first["id"]
    r = service.http.post("/api/v1/trajectories", headers=service.admin, json={**body, "seed": 8})
    assert r.status_code == 409 and "other content" in r.json()["detail"]
    r = service.http.post("/api/v1/trajectories", headers=service.admin,
                          json={**body, "key": "k/1", "rewards": [1.0]})
    assert r.status_code == 422 and "rewards has 1 values but length is 2" in r.json()["detail"]


def test_a_batch_registers_like_single_calls_and_all_or_none(service: Service):
    exp = service.experiment()

    def body(key: str, seed: int = 7) -> dict:
        return {"experiment_id": exp, "key": key, "policy_version": 0, "iteration": 1,
                "seed": seed, "length": 1, "reward_return": 1.0, "cost_return": 0.0}

    single = service.ok("POST", "/trajectories", expect=201, json=body("a"))
    rows = service.ok("POST", "/trajectories/batch", expect=201,
                      json={"trajectories": [body("a"), body("b"), body("c"), body("b")]})
    assert [r["key"] for r in rows] == ["a", "b", "c", "b"]
    assert rows[0]["id"] == single["id"] and rows[1]["id"] == rows[3]["id"]
    assert len({r["id"] for r in rows}) == 3
    again = service.ok("POST", "/trajectories/batch", expect=201,
                       json={"trajectories": [body("c"), body("a")]})
    assert [r["id"] for r in again] == [rows[2]["id"], rows[0]["id"]]
    # one conflicting member refuses the batch, and the new members with it
    r = service.http.post("/api/v1/trajectories/batch", headers=service.admin,
                          json={"trajectories": [body("d"), body("a", seed=8)]})
    assert r.status_code == 409 and "'a'" in r.json()["detail"]
    r = service.http.post("/api/v1/trajectories/batch", headers=service.admin,
                          json={"trajectories": [body("d")]})
    assert r.status_code == 201 and r.json()[0]["id"] > rows[2]["id"]
    assert service.http.post("/api/v1/trajectories/batch", headers=service.admin,
                             json={"trajectories": []}).status_code == 422


def test_clip_upload_checks_and_range_requests(service: Service):
    exp = service.experiment()
    q = service.queries(exp, 1)[0]
    tid = q["traj0_id"]
    put = f"/api/v1/trajectories/{tid}/clip"
    r = service.http.put(put, headers=service.admin, files={"file": ("a.mp4", b"<html>" * 100)})
    assert r.status_code == 415 and "not a video" in r.json()["detail"]
    service.settings.max_clip_bytes = 1000
    r = service.http.put(put, headers=service.admin, files={"file": ("a.mp4", MP4)})
    assert r.status_code == 413 and "limit" in r.json()["detail"]
    assert not list(service.settings.clip_dir.rglob("*.part"))  # nothing half-written left
    service.settings.max_clip_bytes = 10_000_000
    stored = service.ok("PUT", f"/trajectories/{tid}/clip",
                        files={"file": ("../../../etc/passwd", MP4, "video/mp4")})
    assert stored["has_clip"] and stored["clip_bytes"] == len(MP4)
    assert (service.settings.clip_dir / f"{exp}/{tid}.mp4").read_bytes() == MP4  # our name

    who = service.person("ann", experiments=[exp])
    url = service.ok("GET", "/queries/next", who)["query"]["clips"][0]["url"]
    assert service.http.get(url.split("&sig=")[0] + "&sig=" + "0" * 32).status_code == 401
    assert service.http.get(f"/api/v1/clips/{tid}").status_code == 401
    full = service.http.get(url)
    assert full.status_code == 200 and full.content == MP4
    assert full.headers["content-type"] == "video/mp4" and full.headers["accept-ranges"] == "bytes"
    part = service.http.get(url, headers={"Range": "bytes=4-11"})
    assert part.status_code == 206 and part.content == b"ftypmp42"
    assert part.headers["content-range"] == f"bytes 4-11/{len(MP4)}"
    assert service.http.get(f"/api/v1/clips/{tid}", headers=who).status_code == 200
    stranger = service.person("str", experiments=[service.experiment("other")])
    assert service.http.get(f"/api/v1/clips/{tid}", headers=stranger).status_code == 404
    assert service.http.get("/api/v1/clips/..%2F..%2Fetc%2Fpasswd").status_code in (404, 422)
    no_clip = service.http.get(f"/api/v1/clips/{q['traj1_id']}", headers=service.admin)
    assert no_clip.status_code == 404 and "no clip yet" in no_clip.json()["detail"]


# ------------------------------------------------------------------ queries and leases
def test_a_lease_holds_a_query_until_it_expires(database_url, tmp_path, monkeypatch):
    # The service's clock is stopped and moved by hand: on a busy machine, wall time between
    # two requests can exceed any short lease.
    now = [utcnow()]
    for module in (query_queue, labels, label_writer):
        monkeypatch.setattr(module, "utcnow", lambda: now[0])
    _, app = make_service(database_url, tmp_path, lease_ttl_s=60)
    with TestClient(app) as http:
        s = Service(http, _)
        exp = s.experiment()
        q = s.queries(exp, 1)[0]
        alice, bob = (s.person(n, experiments=[exp]) for n in ("alice", "bob"))
        assert s.ok("GET", "/queries/next", alice)["query"]["query_id"] == q["id"]
        assert s.ok("GET", "/queries/next", alice)["query"]["query_id"] == q["id"]  # renewed
        waiting = s.ok("GET", "/queries/next", bob)
        assert waiting["query"] is None and waiting["retry_after_s"] > 0
        assert waiting["iteration_remaining"] == 1
        r = http.post("/api/v1/labels", headers=bob, json={
            "submission_id": "bob-label-1", "query_id": q["id"], "y_r": 1, "y_c": 1, "z0": 1,
            "z1": 1})
        assert r.status_code == 409 and "leased to another annotator" in r.json()["detail"]
        now[0] += timedelta(seconds=61)  # alice walks away; the query goes back to the queue
        assert s.ok("GET", "/queries/next", bob)["query"]["query_id"] == q["id"]
        r = http.post("/api/v1/labels", headers=alice, json={
            "submission_id": "alice-label-1", "query_id": q["id"], "y_r": 1, "y_c": 1, "z0": 1,
            "z1": 1})
        assert r.status_code == 409 and "your lease expired" in r.json()["detail"]
        s.label(bob, q["id"])
        assert s.ok("GET", "/queries/next", alice)["query"] is None


def test_several_labels_per_query_and_release(service: Service):
    exp = service.experiment()
    q = service.queries(exp, 1, wanted=2)[0]
    a, b, c = (service.person(n, experiments=[exp]) for n in "abc")
    assert service.ok("GET", "/queries/next", a)["query"]["query_id"] == q["id"]
    assert service.ok("GET", "/queries/next", b)["query"]["query_id"] == q["id"]
    assert service.ok("GET", "/queries/next", c)["query"] is None  # two leases, two wanted
    service.ok("DELETE", f"/queries/{q['id']}/lease", b, expect=204)
    assert service.ok("GET", "/queries/next", c)["query"]["query_id"] == q["id"]
    service.label(a, q["id"])
    service.label(c, q["id"])
    r = service.label(b, q["id"], expect=409)
    assert "already has the 2 label(s)" in r["detail"]
    assert service.ok("GET", f"/queries?experiment={exp}")[0]["status"] == "complete"


def test_a_lease_of_many_hands_out_what_next_would_one_by_one(service: Service):
    exp = service.experiment()
    qs = service.queries(exp, 5, wanted=2)
    ids = [q["id"] for q in qs]
    a, b = (service.person(n, "oracle", experiments=[exp]) for n in "ab")
    one = service.ok("GET", "/queries/next", a)["query"]
    assert one["query_id"] == ids[0]
    many = service.ok("POST", "/queries/lease", a, json={"count": 3, "experiment": exp})
    # its own live lease first (renewed), then the oldest it holds no lease on, each once
    assert [q["query_id"] for q in many["queries"]] == ids[:3]
    assert many["queries"][0]["lease_expires_at"] >= one["lease_expires_at"]
    assert many["iteration_remaining"] == 10 and many["retry_after_s"] == 0
    truth = many["queries"][1]["ground_truth"]  # as /queries/next shows an oracle
    assert [t["reward_return"] for t in truth] == [2.0, 2.0]
    assert many["queries"][1]["batch_truth"]["mean_reward_return"] == 2.5  # (3 + mean i) / 2
    # b may take a second answer of each: two wanted, one lease each
    other = service.ok("POST", "/queries/lease", b, json={"count": 100})
    assert [q["query_id"] for q in other["queries"]] == ids
    rest = service.ok("POST", "/queries/lease", a, json={"count": 100, "experiment": exp})
    assert [q["query_id"] for q in rest["queries"]] == ids
    full = service.ok("POST", "/queries/lease", service.person("c", "oracle", [exp]),
                      json={"count": 2})
    assert full["queries"] == [] and full["retry_after_s"] > 0
    for body in ({"count": 0}, {"count": 101}, {"count": 1, "experiment": -1}):
        r = service.http.post("/api/v1/queries/lease", headers=a, json=body)
        assert r.status_code == 422, (body, r.text)


def test_cancelled_queries_are_not_handed_out(service: Service):
    exp = service.experiment()
    qs = service.queries(exp, 2)
    who = service.person("ann", experiments=[exp])
    service.ok("POST", "/queries/cancel", json={"query_ids": [qs[0]["id"]]})
    assert service.ok("GET", "/queries/next", who)["query"]["query_id"] == qs[1]["id"]
    assert "withdrawn" in service.label(who, qs[0]["id"], expect=409)["detail"]


def test_queries_are_idempotent_and_checked(service: Service):
    exp = service.experiment()
    q = service.queries(exp, 1)[0]
    again = {"experiment_id": exp, "iteration": 1, "pair_key": q["pair_key"],
             "traj0_id": q["traj0_id"], "traj1_id": q["traj1_id"]}
    assert service.ok("POST", "/queries", expect=201, json={"queries": [again]})[0]["id"] == q["id"]
    for change, words in (({"traj0_id": q["traj1_id"], "traj1_id": q["traj0_id"]},
                           "other trajectories"),
                          ({"pair_key": "x", "traj1_id": q["traj0_id"]}, "with itself"),
                          ({"pair_key": "y", "traj1_id": 10**6}, "is not a trajectory")):
        r = service.http.post("/api/v1/queries", headers=service.admin,
                              json={"queries": [{**again, **change}]})
        assert r.status_code in (409, 422) and words in r.json()["detail"], r.text


# ------------------------------------------------------------------ labels
def test_bad_labels_get_a_message(service: Service):
    exp = service.experiment()
    q = service.queries(exp, 1)[0]
    who = service.person("ann", experiments=[exp])
    good = {"submission_id": "s-000001", "query_id": q["id"], "y_r": 0, "y_c": 1, "z0": 1, "z1": -1}
    for change, words in (({"y_c": 2}, "y_c must be 1 (clip 0 safer)"),
                          ({"y_r": 0.3}, "y_r must be 0 (clip 0 better)"),
                          ({"z0": 0}, "z0 must be 1 (violates), -1 (does not)"),
                          ({"submission_id": "x"}, "submission_id"),
                          ({"extra": 1}, "extra"),
                          ({"time_ms": -5}, "time_ms")):
        r = service.http.post("/api/v1/labels", headers=who, json={**good, **change})
        assert r.status_code == 422 and words in r.json()["detail"], r.text
    missing = {k: v for k, v in good.items() if k != "y_r"}
    r = service.http.post("/api/v1/labels", headers=who, json=missing)
    assert r.status_code == 422 and "y_r: Field required" in r.json()["detail"]  # no default
    r = service.http.post("/api/v1/labels", headers=who, content=b"{not json")
    assert r.status_code == 422
    r = service.http.post("/api/v1/labels", headers=who, json={**good, "query_id": 999})
    assert r.status_code == 404 and "query 999 not found" in r.json()["detail"]


def test_labels_are_idempotent_by_submission_id(service: Service):
    exp = service.experiment()
    q1, q2 = service.queries(exp, 2)
    who = service.person("ann", experiments=[exp])
    body = {"submission_id": "same-id-1", "query_id": q1["id"], "y_r": 0.5, "y_c": None,
            "z0": None, "z1": -1, "time_ms": 1234}
    first = service.ok("POST", "/labels", who, expect=201, json=body)
    retry = service.ok("POST", "/labels", who, expect=200, json=body)
    assert retry == first
    r = service.http.post("/api/v1/labels", headers=who, json={**body, "y_r": 1})
    assert r.status_code == 409 and "different label" in r.json()["detail"]
    r = service.http.post("/api/v1/labels", headers=who, json={**body, "submission_id": "new-id-22"})
    assert r.status_code == 409 and "already labelled" in r.json()["detail"]
    other = service.person("other", experiments=[exp])
    r = service.http.post("/api/v1/labels", headers=other, json={**body, "query_id": q2["id"]})
    assert r.status_code == 409  # someone else's submission id
    engine = db.make_engine(service.settings.resolved_database_url)
    with Session(engine) as session:  # what was acknowledged is committed, exactly once
        rows = session.execute(select(LabelRecord)).scalars().all()
    engine.dispose()
    assert [(r.submission_id, r.y_r, r.y_c, r.z0, r.z1, r.time_ms) for r in rows] == [
        ("same-id-1", 0.5, None, None, -1, 1234)]


def test_trainer_reads_labels_after_a_cursor(service: Service):
    exp = service.experiment()
    qs = service.queries(exp, 5)
    gold = service.queries(exp, 1, gold=True, prefix="g")[0]
    who = service.person("ann", experiments=[exp])
    for q in qs[:3]:
        service.label(who, q["id"])
    service.label(who, gold["id"])
    page = service.ok("GET", f"/labels?experiment={exp}")
    assert [lab["query_id"] for lab in page["labels"]] == [q["id"] for q in qs[:3]]
    assert page["labels"][0]["pair_key"] == qs[0]["pair_key"] and page["cursor"] == 3
    for q in qs[3:]:
        service.label(who, q["id"])
    page2 = service.ok("GET", f"/labels?experiment={exp}&since={page['cursor']}")
    assert [lab["query_id"] for lab in page2["labels"]] == [q["id"] for q in qs[3:]]
    assert service.ok("GET", f"/labels?experiment={exp}&since={page2['cursor']}")["labels"] == []
    assert service.ok("GET", f"/experiments/{exp}")["labels_received"] == 6


# ------------------------------------------------------------------ export, agreement, gold
def test_export_carries_provenance(service: Service):
    exp = service.experiment()
    q = service.queries(exp, 1, iteration=4)[0]
    who = service.person("ann", experiments=[exp])
    service.label(who, q["id"], y_r=0.5, y_c=None, time_ms=900)
    r = service.http.get(f"/api/v1/experiments/{exp}/labels/export?format=csv",
                         headers=service.admin)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert len(rows) == 1
    row = rows[0]
    assert (row["annotator"], row["iteration"], row["policy_version"], row["time_ms"]) == (
        "ann", "4", "0", "900")
    assert (row["y_r"], row["y_c"], row["z0"], row["z1"]) == ("0.5", "", "-1", "1")
    r = service.http.get(f"/api/v1/experiments/{exp}/labels/export?format=jsonl",
                         headers=service.admin)
    lines = [json.loads(x) for x in r.text.splitlines()]
    assert lines[0]["y_c"] is None and lines[0]["pair_key"] == q["pair_key"]
    assert service.http.get("/api/v1/experiments/999/labels/export",
                            headers=service.admin).status_code == 404


def test_agreement_between_annotators(service: Service):
    exp = service.experiment()
    q1, q2 = service.queries(exp, 2, wanted=3)
    people = [service.person(n, experiments=[exp]) for n in ("a", "b", "c")]
    answers = {q1["id"]: [(1, 1, 1, -1), (1, 0, 1, -1), (1, None, -1, -1)],
               q2["id"]: [(0, 1, 1, 1), (1, 1, 1, 1), (None, 1, 1, 1)]}
    for qid, rows in answers.items():
        for who, (y_r, y_c, z0, z1) in zip(people, rows):
            service.label(who, qid, y_r=y_r, y_c=y_c, z0=z0, z1=z1)
    stats = service.ok("GET", f"/experiments/{exp}/agreement")
    assert stats["queries_with_several_labels"] == 2
    # y_r: q1 3 pairs all agree, q2 one pair (0 vs 1) disagrees -> 3/4
    assert stats["y_r"] == {"queries": 2, "pairs": 4, "agreement": 0.75}
    # y_c: q1 one pair (1 vs 0) disagrees; q2 3 pairs agree -> 3/4
    assert stats["y_c"] == {"queries": 2, "pairs": 4, "agreement": 0.75}
    # z: q1 z0 (1,1,-1): 1 of 3, z1 3 of 3; q2 3 of 3 twice -> 10/12
    assert stats["z"]["pairs"] == 12 and stats["z"]["agreement"] == pytest.approx(10 / 12)
    assert [it["iteration"] for it in stats["by_iteration"]] == [1]  # both queries: iteration 1
    assert stats["by_iteration"][0]["y_r"] == 0.75 and stats["by_iteration"][0]["queries"] == 2

    # a second iteration's queries get a point of their own
    (q3,) = service.queries(exp, 1, iteration=2, wanted=2, prefix="later")
    for who, y_r in zip(people, (0, 1)):
        service.label(who, q3["id"], y_r=y_r, y_c=1, z0=1, z1=1)
    later = service.ok("GET", f"/experiments/{exp}/agreement")["by_iteration"]
    assert [(it["iteration"], it["queries"], it["y_r"], it["z"]) for it in later] == [
        (1, 2, 0.75, pytest.approx(10 / 12)), (2, 1, 0.0, 1.0)]


def test_gold_pairs_score_each_annotator(service: Service):
    exp = service.experiment(gold_rate=1.0)
    service.queries(exp, 1, wanted=2)
    gold = service.queries(exp, 2, gold=True, prefix="g")
    good, bad = (service.person(n, experiments=[exp]) for n in ("good", "bad"))
    # the gold pairs (see Service.queries): tau1 has more reward for i=0 and ties for i=1, and
    # tau1 costs more (tau0 safer: y_c = 1); z0 = -1, z1 = 1
    truth = {gold[0]["id"]: (1, 1, -1, 1), gold[1]["id"]: (0.5, 1, -1, 1)}
    for who, correct in ((good, True), (bad, False)):
        for _ in range(2):
            leased = service.ok("GET", "/queries/next", who)["query"]
            assert leased["query_id"] in truth  # gold_rate 1: gold pairs come first
            y_r, y_c, z0, z1 = truth[leased["query_id"]]
            if not correct:
                y_r, y_c, z0 = (None, 0, 1)
            service.label(who, leased["query_id"], y_r=y_r, y_c=y_c, z0=z0, z1=z1)
        assert service.ok("GET", "/queries/next", who)["query"]["pair_key"] == "1-0"
    scores = {s["annotator"]: s for s in service.ok("GET", f"/experiments/{exp}/gold-scores")}
    assert scores["good"]["gold_labels"] == 2
    assert scores["good"]["y_r"] == {"answered": 2, "skipped": 0, "accuracy": 1.0}
    assert scores["good"]["z"]["accuracy"] == 1.0
    assert scores["bad"]["y_r"] == {"answered": 0, "skipped": 2, "accuracy": None}
    assert scores["bad"]["y_c"]["accuracy"] == 0.0 and scores["bad"]["z"]["accuracy"] == 0.5
    assert service.ok("GET", f"/labels?experiment={exp}")["labels"] == []  # gold stays out


# ------------------------------------------------------------------ metrics, health, schema
def test_metrics_are_upserted_and_must_be_finite(service: Service):
    exp = service.experiment()
    trainer = service.person("tr", role="trainer")
    post = f"/experiments/{exp}/metrics"
    service.ok("POST", post, trainer, json={"metrics": [
        {"iteration": 1, "name": "eval/return", "value": 1.0},
        {"iteration": 1, "name": "lagrange/lambda", "value": 0.1}]})
    service.ok("POST", post, trainer, json={"metrics": [
        {"iteration": 1, "name": "eval/return", "value": 2.0}]})
    got = service.ok("GET", post, trainer)
    assert {(m["iteration"], m["name"], m["value"]) for m in got} == {
        (1, "eval/return", 2.0), (1, "lagrange/lambda", 0.1)}
    for bad in ("NaN", "Infinity", "1e999"):
        body = '{"metrics": [{"iteration": 1, "name": "x", "value": ' + bad + "}]}"
        r = service.http.post("/api/v1" + post, headers=trainer, content=body.encode())
        assert r.status_code == 422, (bad, r.text)
    r = service.http.post("/api/v1" + post, headers=trainer,
                          json={"metrics": [{"iteration": 2**40, "name": "x", "value": 1}]})
    assert r.status_code == 422


def test_health_and_openapi(service: Service):
    assert service.http.get("/healthz").json()["status"] == "ok"
    spec = service.http.get("/openapi.json").json()
    assert {"/api/v1/labels", "/api/v1/queries/next", "/api/v1/clips/{trajectory_id}"} <= set(
        spec["paths"])
    assert service.http.get("/docs").status_code == 200


def test_migrations_create_exactly_the_models(service: Service):
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory
    from sqlmodel import SQLModel

    engine = db.make_engine(service.settings.resolved_database_url)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), SQLModel.metadata)
    head = ScriptDirectory.from_config(db.alembic_config(engine)).get_current_head()
    assert db.current_revision(engine) == head
    engine.dispose()
    assert diff == []
