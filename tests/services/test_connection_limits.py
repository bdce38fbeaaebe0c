"""What one client may hold of a running service (docs/reliability.md, "Limits"), over real
sockets to a real `cbrlhf serve`: the request head is bounded before it is parsed, a body
that never finishes is cut off, a body where none is taken is refused from the headers, one
address cannot take every connection, and no answer that a client reads slowly (a clip, an
export, a static file, a large JSON page) holds what another request needs.

Distinct loopback addresses (127.0.0.2, 127.0.0.3) stand for distinct clients (Linux routes
all of 127/8 to loopback)."""

from __future__ import annotations

import select
import socket
import threading
import time
from contextlib import ExitStack, closing

import httpx
import pytest
from sqlalchemy import insert

from cbrlhf.labeling import db, models
from tests.servers import serving
from tests.services.conftest import ADMIN_TOKEN, auth

BASE_ENV = {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN}


def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def _connect(url: str, source: str = "127.0.0.1", rcvbuf: int | None = None,
             timeout: float = 5.0) -> socket.socket:
    s = socket.socket()
    if rcvbuf is not None:  # before connecting: the window the server sees stays this small
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.settimeout(timeout)
    s.bind((source, 0))
    s.connect(("127.0.0.1", _port(url)))
    return s


def _answer(s: socket.socket) -> bytes:
    """What the server sends until the end of a head, or until it closes."""
    out = b""
    try:
        while b"\r\n\r\n" not in out:
            chunk = s.recv(65536)
            if not chunk:
                break
            out += chunk
    except ConnectionResetError:
        pass
    return out


def _exchange(url: str, raw: bytes, source: str = "127.0.0.1") -> bytes:
    with closing(_connect(url, source)) as s:
        try:
            s.sendall(raw)
        except (BrokenPipeError, ConnectionResetError):
            pass  # refused part-way: the answer may still be there to read
        return _answer(s)


def _closed_within(s: socket.socket, seconds: float) -> tuple[bytes, float]:
    """(what came, when the server ended the connection), or fails after `seconds`."""
    t0 = time.monotonic()
    s.settimeout(seconds)
    out = b""
    try:
        while chunk := s.recv(65536):
            out += chunk
    except TimeoutError:
        pytest.fail(f"the connection was still open after {seconds} s: {out[:200]!r}")
    except ConnectionResetError:
        pass
    return out, time.monotonic() - t0


def _client(url: str, source: str = "127.0.0.1", **kw) -> httpx.Client:
    return httpx.Client(base_url=url, transport=httpx.HTTPTransport(local_address=source),
                        **kw)


# ---- 1. the request head
def test_the_request_head_is_bounded_before_it_is_parsed(tmp_path):
    with serving(tmp_path / "data", BASE_ENV) as url:
        big_header = _exchange(url, b"GET /livez HTTP/1.1\r\nHost: x\r\nX-Big: "
                               + b"a" * 100_000 + b"\r\n\r\n")
        assert big_header.startswith(b"HTTP/1.1 431"), big_header[:200]
        big_url = _exchange(url, b"GET /livez?q=" + b"a" * 100_000 + b" HTTP/1.1\r\nHost: x\r\n\r\n")
        assert big_url.startswith(b"HTTP/1.1 431"), big_url[:200]
        many = b"".join(b"X-%d: 1\r\n" % i for i in range(101))
        too_many = _exchange(url, b"GET /livez HTTP/1.1\r\nHost: x\r\n" + many + b"\r\n")
        assert too_many.startswith(b"HTTP/1.1 431"), too_many[:200]
        # within the bounds: 90 fields, and a 200 kB body in the same write as its head (only
        # the head is counted), and two pipelined requests in one write
        fine = b"".join(b"X-%d: 1\r\n" % i for i in range(90))
        assert _exchange(url, b"GET /livez HTTP/1.1\r\nHost: x\r\n" + fine + b"\r\n"
                         ).startswith(b"HTTP/1.1 200")
        body = b'{"name": "big", "env": "Swimmer", "algorithm": "sac", "config": {"blob": "' \
               + b"x" * 200_000 + b'"}}'
        posted = _exchange(url, b"POST /api/v1/experiments HTTP/1.1\r\nHost: x\r\n"
                           + f"Authorization: Bearer {ADMIN_TOKEN}\r\n".encode()
                           + b"Content-Type: application/json\r\nContent-Length: %d\r\n\r\n"
                           % len(body) + body)
        assert posted.startswith(b"HTTP/1.1 201"), posted[:300]
        with closing(_connect(url)) as s:
            s.sendall(b"GET /livez HTTP/1.1\r\nHost: x\r\n\r\n" * 2)
            got = b""
            while got.count(b'{"status":"ok"}') < 2:
                chunk = s.recv(4096)
                assert chunk, got
                got += chunk

        # a 16 MB header: refused after its first 64 KiB; the event loop never parses the rest
        def send_huge():
            with closing(_connect(url, timeout=10)) as s:
                try:
                    s.sendall(b"GET /livez HTTP/1.1\r\nHost: x\r\nX-Huge: " + b"a" * 16_000_000)
                except OSError:
                    pass

        sender = threading.Thread(target=send_huge)
        sender.start()
        slowest = 0.0
        with _client(url, timeout=5) as http:
            while sender.is_alive():
                t0 = time.perf_counter()
                assert http.get("/livez").status_code == 200
                slowest = max(slowest, time.perf_counter() - t0)
                time.sleep(0.02)
        sender.join()
        assert slowest < 0.5, f"/livez took {slowest:.2f} s beside a 16 MB header"


# ---- 2. request bodies
def test_a_body_that_trickles_or_stalls_is_cut_off(tmp_path):
    env = {**BASE_ENV, "CBRLHF_BODY_IDLE_TIMEOUT_S": "0.6", "CBRLHF_BODY_TIMEOUT_S": "2"}
    head = (f"POST /api/v1/experiments HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer "
            f"{ADMIN_TOKEN}\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n"
            ).encode()
    with serving(tmp_path / "data", env) as url:
        # a part of the body, then nothing: cut off after the time allowed between reads
        with closing(_connect(url)) as stalled:
            stalled.sendall(head + b'{"name": ')
            out, after = _closed_within(stalled, 3)
        assert out.startswith(b"HTTP/1.1 408") and b"for 0.6 s" in out, out
        assert 0.4 < after < 1.8, after
        # a byte every 0.2 s: never idle that long, cut off at the total deadline
        with closing(_connect(url)) as trickle:
            trickle.sendall(head)
            t0 = time.monotonic()
            trickle.settimeout(0.2)
            out = b""
            while time.monotonic() - t0 < 4:
                try:
                    trickle.sendall(b" ")
                    chunk = trickle.recv(4096)
                except TimeoutError:
                    continue
                except (BrokenPipeError, ConnectionResetError):
                    break
                if not chunk:
                    break
                out += chunk
            elapsed = time.monotonic() - t0
        assert out.startswith(b"HTTP/1.1 408") and b"within 2 s" in out, out
        assert 1.8 < elapsed < 3.5, elapsed
        # a body that comes in pieces, each in time, is read
        with closing(_connect(url)) as pieces:
            body = b'{"name": "slow-but-fine", "env": "Swimmer", "algorithm": "sac"}'
            pieces.sendall(head.replace(b"1000", str(len(body)).encode()) + body[:20])
            time.sleep(0.3)
            pieces.sendall(body[20:])
            assert _answer(pieces).startswith(b"HTTP/1.1 201")
        with _client(url, timeout=5) as http:
            assert http.get("/livez").status_code == 200


def test_a_body_where_none_is_taken_is_refused_from_the_headers(tmp_path):
    with serving(tmp_path / "data", BASE_ENV) as url:
        # each declares a body and sends none of it: the answer must come from the headers
        for line in (b"GET /livez", b"HEAD /healthz", b"DELETE /api/v1/queries/1/lease",
                     b"OPTIONS /api/v1/labels", b"GET /api/v1/experiments", b"POST /",
                     b"PUT /index.html", b"POST /healthz"):
            for framing in (b"Content-Length: 100000", b"Transfer-Encoding: chunked"):
                got = _exchange(url, line + b" HTTP/1.1\r\nHost: x\r\n" + framing + b"\r\n"
                                + f"Authorization: Bearer {ADMIN_TOKEN}\r\n\r\n".encode())
                assert got.startswith(b"HTTP/1.1 413"), (line, framing, got[:300])
                assert b"takes no request body" in got or line.startswith(b"HEAD"), got
        # an empty body is no body
        ok = _exchange(url, b"GET /livez HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n")
        assert ok.startswith(b"HTTP/1.1 200"), ok


# ---- 2. connections per address
def test_one_address_cannot_take_every_connection(tmp_path):
    env = {**BASE_ENV, "CBRLHF_MAX_CONNECTIONS": "40", "CBRLHF_MAX_CONNECTIONS_PER_ADDRESS": "10",
           "CBRLHF_HEADER_TIMEOUT_S": "30"}
    with serving(tmp_path / "data", env) as url, ExitStack() as held:
        silent = [held.enter_context(closing(_connect(url, "127.0.0.3"))) for _ in range(40)]
        time.sleep(0.3)  # the server has seen them all
        with _client(url, "127.0.0.2", timeout=5) as other:
            for _ in range(5):
                r = other.get("/livez")
                assert r.status_code == 200, r.text
        # the same address is told why, with a 503 and Retry-After, before it sends anything
        refused = _exchange(url, b"GET /livez HTTP/1.1\r\nHost: x\r\n\r\n", "127.0.0.3")
        assert refused.startswith(b"HTTP/1.1 503") and b"retry-after" in refused.lower() \
            and b"connections from one address" in refused, refused
        answered, _, _ = select.select(silent, [], [], 1.0)  # the 30 beyond the cap, only
        assert len(answered) == 30, len(answered)
        assert all(s.recv(4096).startswith(b"HTTP/1.1 503") for s in answered)
        for s in silent:
            s.close()
        time.sleep(0.3)
        with _client(url, "127.0.0.3", timeout=5) as again:  # its count went down again
            assert again.get("/livez").status_code == 200


# ---- 3. slow readers of streamed answers
def _prepare(url: str, database_url: str, tmp_path, n_labels: int = 10_000) -> dict:
    """An experiment with an 8 MB clip and `n_labels` labels (an export of several MB), and
    another with a query to label while they are read."""
    http = httpx.Client(base_url=url + "/api/v1", headers=auth(ADMIN_TOKEN), timeout=30)
    made = {}
    for name in ("big", "live"):
        made[name] = http.post("/experiments", json={"name": name, "env": "Swimmer",
                                                     "algorithm": "sac"}).json()["id"]
    traj = []
    for exp in (made["big"], made["live"]):
        for k in range(2):
            r = http.post("/trajectories", json={
                "experiment_id": exp, "key": f"t{k}", "policy_version": 0, "iteration": 1,
                "seed": 0, "length": 2, "reward_return": 1.0, "cost_return": 0.0,
                "rewards": [1.0, 0.0], "costs": [0.0, 0.0]})
            assert r.status_code == 201, r.text
            traj.append(r.json()["id"])
    clip = b"\x00\x00\x00\x18ftypmp42" + b"\x00" * (8 << 20)
    r = http.put(f"/trajectories/{traj[0]}/clip", files={"file": ("c.mp4", clip, "video/mp4")})
    assert r.status_code == 200, r.text
    annotator = http.post("/accounts", json={"name": "ann", "role": "annotator",
                                             "experiments": [made["live"]]}).json()
    r = http.post("/queries", json={"queries": [{
        "experiment_id": made["live"], "iteration": 1, "pair_key": f"live-{i}",
        "traj0_id": traj[2], "traj1_id": traj[3]} for i in range(20)]})
    assert r.status_code == 201, r.text
    live_queries = [q["id"] for q in r.json()]
    engine = db.make_engine(database_url)
    with engine.begin() as conn:  # the labels to export, written directly: quicker than POSTs
        first = conn.execute(insert(models.Query).returning(models.Query.id), [
            {"experiment_id": made["big"], "iteration": 1, "pair_key": f"p{i:06d}-" + "k" * 185,
             "traj0_id": traj[0], "traj1_id": traj[1], "policy_version": 0, "labels_wanted": 1,
             "status": "done"} for i in range(n_labels)]).scalars().all()
        conn.execute(insert(models.LabelRecord), [
            {"seq": i + 1, "experiment_id": made["big"], "query_id": q,
             "annotator_id": annotator["id"], "submission_id": f"s{i:06d}-" + "s" * 90,
             "y_r": 1.0, "y_c": 0.0, "z0": -1, "z1": 1, "iteration": 1, "policy_version": 0}
            for i, q in enumerate(first)])
    engine.dispose()
    http.close()
    return {"big": made["big"], "clip": traj[0], "live": live_queries,
            "annotator": auth(annotator["token"])}


def _stalled_reader(url: str, path: str, token: str | None) -> socket.socket:
    """A connection that asks for `path`, reads the start of the answer and then nothing."""
    s = _connect(url, "127.0.0.2", rcvbuf=4096)
    auth_line = f"Authorization: Bearer {token}\r\n" if token else ""
    s.sendall(f"GET {path} HTTP/1.1\r\nHost: x\r\n{auth_line}\r\n".encode())
    start = s.recv(1024)
    assert start.startswith(b"HTTP/1.1 200"), start[:300]
    return s


def test_slow_readers_of_streamed_answers_stall_no_one(database_url, tmp_path):
    webui = tmp_path / "webui"
    webui.mkdir()
    (webui / "index.html").write_text("<!doctype html><title>labels</title>")
    (webui / "big.bin").write_bytes(b"\x00" * (8 << 20))
    env = {**BASE_ENV, "CBRLHF_DATABASE_URL": database_url, "CBRLHF_WEBUI_DIR": str(webui)}
    with serving(tmp_path / "data", env) as url:
        setup = _prepare(url, database_url, tmp_path)
        big, live = setup["big"], iter(setup["live"])
        routes = {"clip": (f"/api/v1/clips/{setup['clip']}", ADMIN_TOKEN),
                  "export csv": (f"/api/v1/experiments/{big}/labels/export", ADMIN_TOKEN),
                  "export jsonl": (f"/api/v1/experiments/{big}/labels/export?format=jsonl",
                                   ADMIN_TOKEN),
                  "JSON page": (f"/api/v1/labels?experiment={big}&limit=10000", ADMIN_TOKEN),
                  "static file": ("/big.bin", None)}
        stalled = {}  # route: what the others got while its reader waited
        with _client(url, timeout=2) as http:
            for name, (path, token) in routes.items():
                with closing(_stalled_reader(url, path, token)) as reader:
                    time.sleep(0.3)  # its answer has filled the socket buffers and waits
                    for _ in range(3):
                        t0 = time.perf_counter()
                        try:
                            health = http.get("/healthz")
                            label = http.post("/api/v1/labels", headers=setup["annotator"], json={
                                "submission_id": f"live-{time.monotonic_ns()}",
                                "query_id": next(live), "y_r": 1, "y_c": 0, "z0": -1, "z1": 1})
                        except httpx.TimeoutException:
                            stalled[name] = "/healthz or POST /labels timed out at 2 s"
                            break
                        took = time.perf_counter() - t0
                        if health.status_code != 200 or label.status_code != 201 or took > 1.0:
                            stalled[name] = (f"/healthz {health.status_code}, POST /labels "
                                             f"{label.status_code} {label.text[:200]}, "
                                             f"{took:.2f} s")
                            break
                    reader.settimeout(5)
                    assert reader.recv(65536), f"{name}: the reader's answer stopped"
        assert not stalled, f"a slow reader stalled the others: {stalled}"
