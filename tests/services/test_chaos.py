"""Faults: the labeling service killed with SIGKILL under load, restarted on the same database."""

from __future__ import annotations

import threading
import time

import httpx
import pytest

from cbrlhf.labeling.client import LabelingClient
from tests.pg import free_port
from tests.servers import start_serve
from tests.services.conftest import ADMIN_TOKEN

pytestmark = pytest.mark.chaos


def test_sigkill_under_load_loses_and_duplicates_no_acknowledged_label(database_url, tmp_path):
    env = {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN, "CBRLHF_DATABASE_URL": database_url}
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = start_serve(tmp_path / "data", env, port)
    try:
        admin = LabelingClient(url, ADMIN_TOKEN)
        exp = admin.create_experiment("chaos", "Swimmer", "cb-rlhf")["id"]
        trajs = [admin.register_trajectory(experiment_id=exp, key=f"t{i}", policy_version=0,
                                           iteration=1, seed=i, length=1, reward_return=float(i),
                                           cost_return=0.0)["id"] for i in range(2)]
        annotators, per_annotator = 6, 60
        queries = admin.create_queries([
            {"experiment_id": exp, "iteration": 1, "pair_key": f"q{j}", "traj0_id": trajs[0],
             "traj1_id": trajs[1]} for j in range(annotators * per_annotator)])
        tokens = [admin.create_account(f"a{i}", "annotator", [exp])["token"]
                  for i in range(annotators)]
        acked: dict[str, tuple[int, float]] = {}  # submission id -> (label id, when)
        errors: list[BaseException] = []
        lock = threading.Lock()

        def annotate(i: int) -> None:
            # retries connection errors and 503s with the same submission id, for up to 60 s
            with LabelingClient(url, tokens[i], timeout_s=10, retry_s=60) as client:
                for q in queries[i * per_annotator:(i + 1) * per_annotator]:
                    sid = f"chaos-label-{q['id']}"
                    try:
                        label = client.submit_label(q["id"], 1, 0, -1, 1, submission_id=sid)
                    except BaseException as exc:
                        errors.append(exc)
                        return
                    with lock:
                        acked[sid] = (label["id"], time.monotonic())

        threads = [threading.Thread(target=annotate, args=(i,)) for i in range(annotators)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 30
        while len(acked) < 40 and time.monotonic() < deadline:
            time.sleep(0.01)
        proc.kill()  # SIGKILL: no shutdown hook runs, whatever is in flight is cut off
        proc.wait(10)
        killed_at = time.monotonic()
        before = len(acked)
        time.sleep(0.5)
        proc = start_serve(tmp_path / "data", env, port)
        for t in threads:
            t.join(120)
        assert not errors, errors
        assert before >= 40 and len(acked) == annotators * per_annotator
        assert any(when > killed_at for _, when in acked.values())  # the run went on after

        stored, cursor = [], 0
        while True:
            page = admin.labels_since(exp, since=cursor, limit=1000)
            if not page["labels"]:
                break
            stored += page["labels"]
            cursor = page["cursor"]
        by_submission = {lab["submission_id"]: lab for lab in stored}
        assert len(stored) == len(by_submission) == len(acked)  # exactly once each
        assert {sid: lab["id"] for sid, lab in by_submission.items()} == {
            sid: label_id for sid, (label_id, _) in acked.items()}
        assert len({lab["seq"] for lab in stored}) == len(stored)
        assert sorted(lab["query_id"] for lab in stored) == sorted(q["id"] for q in queries)
        admin.close()
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.postgres
def test_database_down_is_a_503_with_a_message_and_the_service_recovers(tmp_path):
    from tests.pg import PostgresServer

    pg = PostgresServer()  # a server of its own: this test stops it
    proc = None
    try:
        env = {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN, "CBRLHF_DATABASE_URL": pg.create_database("down")}
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        proc = start_serve(tmp_path / "data", env, port)
        admin = LabelingClient(url, ADMIN_TOKEN, retry_s=0)
        exp = admin.create_experiment("down", "Swimmer", "cb-rlhf")["id"]
        trajs = [admin.register_trajectory(experiment_id=exp, key=f"t{i}", policy_version=0,
                                           iteration=1, seed=i, length=1, reward_return=float(i),
                                           cost_return=0.0)["id"] for i in range(2)]
        q = admin.create_queries([{"experiment_id": exp, "iteration": 1, "pair_key": "q",
                                   "traj0_id": trajs[0], "traj1_id": trajs[1]}])[0]
        person = admin.create_account("ann", "annotator", [exp])["token"]
        label = {"submission_id": "down-label-1", "query_id": q["id"], "y_r": 1, "y_c": 0,
                 "z0": -1, "z1": 1}
        calls = [("GET", "/healthz", None, None), ("GET", "/api/v1/experiments", ADMIN_TOKEN, None),
                 ("GET", f"/api/v1/queries/next?experiment={exp}", person, None),
                 ("POST", "/api/v1/labels", person, label),
                 ("GET", "/api/v1/me", "cbr_a-token-nobody-has-seen-yet", None)]
        pg.stop()
        time.sleep(2.5)  # past the token cache's lifetime: every call needs the database
        with httpx.Client(base_url=url, timeout=30) as http:
            for method, path, token, body in calls:
                headers = {"Authorization": f"Bearer {token}"} if token else {}
                r = http.request(method, path, headers=headers, json=body)
                assert r.status_code == 503, (path, r.status_code, r.text)
                text = r.json().get("detail") or r.json().get("database")
                assert text and "unavailable" in str(r.json()), (path, r.text)
            pg.start()
            deadline = time.monotonic() + 30
            while http.get("/healthz").status_code != 200:
                assert time.monotonic() < deadline, "the service did not recover"
                time.sleep(0.2)
            r = http.post("/api/v1/labels", json=label,
                          headers={"Authorization": f"Bearer {person}"})
            assert r.status_code == 201, r.text  # the retry after the outage is stored once
            again = http.post("/api/v1/labels", json=label,
                              headers={"Authorization": f"Bearer {person}"})
            assert again.status_code == 200 and again.json()["id"] == r.json()["id"]
        admin.close()
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(10)
        pg.close()


def _mount_tiny_filesystem(path) -> bool:
    """A 64 KiB tmpfs at `path` (needs root and mount rights); False where it cannot be made."""
    import shutil
    import subprocess

    path.mkdir(parents=True, exist_ok=True)
    if shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_full_or_unwritable_clip_storage_is_a_clear_error_and_serves_nothing(tmp_path,
                                                                            monkeypatch):
    import errno
    import subprocess

    from fastapi.testclient import TestClient

    from tests.services.conftest import Service, make_service

    cfg, app = make_service(f"sqlite:///{tmp_path / 'x.db'}", tmp_path)
    mounted = _mount_tiny_filesystem(cfg.clip_dir)
    try:
        if not mounted:  # the disk is the boundary: make it report ENOSPC as a full one does
            import builtins

            real_open = builtins.open

            class Full:
                def __init__(self, f):
                    self.f = f

                def __enter__(self):
                    return self

                def __exit__(self, *exc):
                    self.f.close()

                def write(self, data):
                    raise OSError(errno.ENOSPC, "No space left on device")

                def __getattr__(self, name):
                    return getattr(self.f, name)

            def full_open(file, mode="r", *args, **kwargs):
                f = real_open(file, mode, *args, **kwargs)
                return Full(f) if str(file).endswith(".part") else f

            monkeypatch.setattr("cbrlhf.labeling.clips.open", full_open, raising=False)
        with TestClient(app) as http:
            service = Service(http, cfg)
            exp = service.experiment()
            q = service.queries(exp, 1)[0]
            big = b"\x00\x00\x00\x18ftypmp42\x00\x00\x00\x00mp42isom" + bytes(200_000)
            r = http.put(f"/api/v1/trajectories/{q['traj0_id']}/clip", headers=service.admin,
                         files={"file": ("a.mp4", big, "video/mp4")})
            assert r.status_code == 507 and "no space left" in r.json()["detail"], r.text
            assert not list(cfg.clip_dir.rglob("*.part")) and not list(cfg.clip_dir.rglob("*.mp4"))
            r = http.get(f"/api/v1/clips/{q['traj0_id']}", headers=service.admin)
            assert r.status_code == 404 and "no clip yet" in r.json()["detail"]
            trajectory = service.ok("GET", f"/trajectories/{q['traj0_id']}")
            assert not trajectory["has_clip"]

            # unwritable: the experiment's folder is taken by a file
            monkeypatch.undo()
            folder = cfg.clip_dir / str(exp)
            if folder.is_dir():
                folder.rmdir()
            folder.write_bytes(b"")
            r = http.put(f"/api/v1/trajectories/{q['traj1_id']}/clip", headers=service.admin,
                         files={"file": ("a.mp4", big[:2000], "video/mp4")})
            assert r.status_code == 503 and "not writable" in r.json()["detail"], r.text
            assert http.get(f"/api/v1/clips/{q['traj1_id']}",
                            headers=service.admin).status_code == 404
    finally:
        if mounted:
            subprocess.run(["umount", str(cfg.clip_dir)], check=False)


def test_sigkill_during_a_run_with_the_http_oracle_and_trainer(database_url, tmp_path):
    """The service dies mid-run under the trainer's feedback source and the HTTP oracle and
    comes back on the same database: the run completes with the very numbers of a run
    without the fault, and each query has exactly one label."""
    from cbrlhf_core.config import preset
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.trainer import Trainer
    from tests.services.http_run import same_numbers, train_over_http

    cfg = preset("test")
    cfg.total_steps = 3 * cfg.steps_per_iter
    reference = Trainer(cfg, SyntheticOracle(cfg.feedback.teacher, seed=cfg.seed))
    expected = reference.run()
    reference.close()

    env = {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN, "CBRLHF_DATABASE_URL": database_url}
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    procs = [start_serve(tmp_path / "data", env, port)]
    try:
        admin = LabelingClient(url, ADMIN_TOKEN)
        killed, done = threading.Event(), threading.Event()

        def kill_once_labels_flow(exp: int) -> None:
            with LabelingClient(url, ADMIN_TOKEN, retry_s=5) as watcher:
                while not done.is_set():
                    try:
                        if len(watcher.labels_since(exp, 0)["labels"]) >= 3:
                            break
                    except Exception:  # noqa: BLE001 -- not up yet: look again
                        pass
                    time.sleep(0.02)
            procs[0].kill()
            procs[0].wait(10)
            killed.set()
            time.sleep(0.5)
            procs.append(start_serve(tmp_path / "data", env, port))

        killers: list[threading.Thread] = []

        def start_killer(exp: int) -> None:
            killers.append(threading.Thread(target=kill_once_labels_flow, args=(exp,), daemon=True))
            killers[0].start()

        history, exp = train_over_http(url, admin, cfg, "chaos-run", started=start_killer)
        done.set()
        killers[0].join(60)
        assert killed.is_set(), "the service was never killed"
        assert [same_numbers(m) for m in history] == [same_numbers(m) for m in expected]
        labels = admin.labels_since(exp, 0)["labels"]
        assert len(labels) == 3 * cfg.feedback.pairs_per_iter
        assert len({lab["query_id"] for lab in labels}) == len(labels)
        assert len(admin.queries(exp)) == len(labels)  # no query was asked twice
        admin.close()
    finally:
        for proc in procs:
            proc.kill()
            proc.wait(10)
