"""Group commit of labels: concurrent labels share transactions and still obey every rule."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from datetime import datetime


def test_concurrent_labels_are_stored_once_each_in_sequence(service):
    exp = service.experiment()
    people = [service.person(f"ann{i}", experiments=[exp]) for i in range(3)]
    queries = service.queries(exp, 30, wanted=2)

    def post(args):
        who, q = args
        body = {"submission_id": f"s-{q['id']}-{who['Authorization'][-6:]}", "query_id": q["id"],
                "y_r": 1, "y_c": 0, "z0": -1, "z1": 1, "time_ms": 700}
        r = service.http.post("/api/v1/labels", json=body, headers=who)
        return who, q, body, r.status_code, r.json()

    jobs = [(who, q) for q in queries for who in people]
    with ThreadPoolExecutor(12) as pool:
        answers = list(pool.map(post, jobs))
    created = [a for a in answers if a[3] == 201]
    refused = [a for a in answers if a[3] == 409]
    assert len(created) + len(refused) == len(answers), {a[3] for a in answers}
    # each query asked for two labels: exactly two were taken, the third annotator was refused
    per_query = {}
    for _, q, _, _, label in created:
        per_query.setdefault(q["id"], []).append(label)
    assert sorted(len(v) for v in per_query.values()) == [2] * len(queries)
    assert all("no room" in a[4]["detail"] or "already has" in a[4]["detail"] for a in refused)

    page = service.ok("GET", f"/labels?experiment={exp}&limit=1000")
    assert [lab["seq"] for lab in page["labels"]] == list(range(1, len(created) + 1))
    stored = {lab["id"]: lab for lab in page["labels"]}
    for _, _q, body, _, label in created:  # what the answer said is what is stored
        row = stored[label["id"]]
        assert row == {**label, "created_at": row["created_at"]}
        assert abs((datetime.fromisoformat(row["created_at"])
                    - datetime.fromisoformat(label["created_at"])).total_seconds()) < 1e-3
        assert (row["y_r"], row["y_c"], row["z0"], row["z1"], row["time_ms"]) == (
            body["y_r"], body["y_c"], body["z0"], body["z1"], body["time_ms"])
    statuses = {q["status"] for q in service.ok("GET", f"/queries?experiment={exp}&limit=1000")}
    assert statuses == {"complete"}

    # a retry of a stored submission is answered with the stored label, nothing new is made
    who, q, body, _, label = created[0]
    again = service.http.post("/api/v1/labels", json=body, headers=who)
    assert again.status_code == 200 and again.json()["id"] == label["id"]
    assert len(service.ok("GET", f"/labels?experiment={exp}&limit=1000")["labels"]) == len(created)
