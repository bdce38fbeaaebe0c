"""Labeling API throughput: `POST /api/v1/labels` under wrk, beside a trivial endpoint.

One `cbrlhf serve` process (uvicorn) on loopback per backend (SQLite, then a private
PostgreSQL server); wrk with 32 connections posts labels with unique submission ids to distinct
queries (a Lua script), then the same load on `GET /livez` gives the ceiling of the same
server. Afterwards the labels in the database are counted against wrk's 2xx answers: every
acknowledged label must be stored, exactly once.

    python bench/labels_api.py [--duration 10 --connections 32 --backends sqlite postgres]

Needs `wrk` (apt) and, for PostgreSQL, the server binaries (apt postgresql).
Writes bench/results/labels_api.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import machine  # bench/machine.py, beside this script

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cbrlhf.labeling.client import LabelingClient  # noqa: E402
from tests.pg import PostgresServer, free_port  # noqa: E402

ADMIN = "bench-admin-token-0123456789abcdef"
CBRLHF = str(Path(sys.executable).with_name("cbrlhf"))

LUA = r"""
-- globals, not locals: setup() runs in the main Lua state and thread:set() writes the
-- thread's global, which a `local` of the same name would shadow
counter = 0
threads = {}
next_tid = 0
function setup(thread)
  thread:set("tid", next_tid)
  next_tid = next_tid + 1
  table.insert(threads, thread)
end
function init(args)
  first = tonumber(args[1]); stride = tonumber(args[2]); token = args[3]
  ok = 0; bad = 0
  wrk.method = "POST"
  wrk.headers["Content-Type"] = "application/json"
  wrk.headers["Authorization"] = "Bearer " .. token
end
function request()
  local q = first + tid * stride + counter
  counter = counter + 1
  local body = string.format(
    '{"submission_id":"bench-%d-%d","query_id":%d,"y_r":1,"y_c":0,"z0":-1,"z1":1,"time_ms":500}',
    tid, counter, q)
  return wrk.format(nil, "/api/v1/labels", nil, body)
end
function response(status, headers, body)
  if status >= 200 and status < 300 then ok = ok + 1 else bad = bad + 1 end
end
function done(summary, latency, requests)
  local ok_all, bad_all = 0, 0
  for _, t in ipairs(threads) do ok_all = ok_all + t:get("ok"); bad_all = bad_all + t:get("bad") end
  io.write(string.format('RESULT {"requests":%d,"ok":%d,"not_ok":%d,"socket_errors":%d,' ..
    '"seconds":%f,"p50_ms":%f,"p99_ms":%f}\n', summary.requests, ok_all, bad_all,
    summary.errors.connect + summary.errors.read + summary.errors.write + summary.errors.timeout,
    summary.duration / 1e6, latency:percentile(50) / 1000, latency:percentile(99) / 1000))
end
"""

TRIVIAL_LUA = r"""
function done(summary, latency, requests)
  io.write(string.format('RESULT {"requests":%d,"ok":%d,"not_ok":%d,"socket_errors":%d,' ..
    '"seconds":%f,"p50_ms":%f,"p99_ms":%f}\n', summary.requests,
    summary.requests - summary.errors.status, summary.errors.status,
    summary.errors.connect + summary.errors.read + summary.errors.write + summary.errors.timeout,
    summary.duration / 1e6, latency:percentile(50) / 1000, latency:percentile(99) / 1000))
end
"""


def wrk(url: str, script: Path, duration: int, connections: int, threads: int,
        args: list[str]) -> dict:
    cmd = ["wrk", f"-t{threads}", f"-c{connections}", f"-d{duration}s", "--timeout", "10s",
           "-s", str(script), url, "--", *args]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    line = next(x for x in out.splitlines() if x.startswith("RESULT "))
    result = json.loads(line[len("RESULT "):])
    result["per_s"] = result["ok"] / result["seconds"]
    return result


def serve(database_url: str, data_dir: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "CBRLHF_ADMIN_TOKEN": ADMIN, "CBRLHF_DATABASE_URL": database_url}
    proc = subprocess.Popen([CBRLHF, "serve", "--port", str(port), "--data-dir", str(data_dir),
                             "--log-level", "warning"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/healthz").status_code == 200:
                return proc, url
        except httpx.TransportError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("cbrlhf serve did not start")


def prepare(url: str, queries: int) -> tuple[int, str, int]:
    """An experiment with `queries` pending queries (over two trajectories) and an annotator;
    returns (first query id, annotator token, experiment id)."""
    admin = LabelingClient(url, ADMIN)
    exp = admin.create_experiment("bench", "Swimmer", "cb-rlhf")["id"]
    token = admin.create_account("bench-annotator", "annotator", [exp])["token"]
    ids = [admin.register_trajectory(experiment_id=exp, key=f"t{i}", policy_version=0,
                                     iteration=1, seed=i, length=1, reward_return=float(i),
                                     cost_return=0.0)["id"] for i in range(2)]
    first = None
    for start in range(0, queries, 1000):
        made = admin.create_queries([{"experiment_id": exp, "iteration": 1, "pair_key": f"q{j}",
                                      "traj0_id": ids[0], "traj1_id": ids[1]}
                                     for j in range(start, min(queries, start + 1000))])
        first = made[0]["id"] if first is None else first
    admin.close()
    return first, token, exp


def run_backend(name: str, database_url: str, args, tmp: Path) -> dict:
    proc, url = serve(database_url, tmp / f"data-{name}")
    try:
        stride = args.queries // args.threads
        first, token, exp = prepare(url, args.queries)
        lua, trivial = tmp / "labels.lua", tmp / "trivial.lua"
        lua.write_text(LUA)
        trivial.write_text(TRIVIAL_LUA)
        ceiling = wrk(url + "/livez", trivial, args.duration, args.connections, args.threads, [])
        labels = wrk(url, lua, args.duration, args.connections, args.threads,
                     [str(first), str(stride), token])
        admin = LabelingClient(url, ADMIN)
        stored = admin.experiment(exp)["labels_received"]
        admin.close()
    finally:
        proc.terminate()
        proc.wait(10)
    return {"backend": name, "labels": labels, "trivial": ceiling, "stored": stored,
            "lost_or_duplicated": stored - labels["ok"],
            "share_of_ceiling": labels["per_s"] / ceiling["per_s"],
            "p99_vs_ceiling": labels["p99_ms"] / ceiling["p99_ms"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=int, default=10)
    ap.add_argument("--connections", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--queries", type=int, default=None,
                    help="Pending queries prepared; must exceed the labels wrk can post "
                         "(default 12,000 per second of --duration).")
    ap.add_argument("--backends", nargs="+", default=["sqlite", "postgres"],
                    choices=["sqlite", "postgres"])
    args = ap.parse_args()
    args.queries = args.queries or 12_000 * args.duration
    if shutil.which("wrk") is None:
        sys.exit("wrk is not installed: apt-get install wrk")
    tmp = Path(tempfile.mkdtemp(prefix="cbrlhf-bench-api-"))
    results = []
    for backend in args.backends:
        if backend == "sqlite":
            results.append(run_backend("sqlite", f"sqlite:///{tmp / 'bench.db'}", args, tmp))
        else:
            pg = PostgresServer()
            try:
                # fsync stays on here: durability is part of what is measured
                pg.stop()
                pg.root.joinpath("data", "postgresql.auto.conf").write_text("fsync = on\n")
                pg.start()
                results.append(run_backend("postgres", pg.create_database("bench"), args, tmp))
            finally:
                pg.close()
    out = {"machine": machine.describe(),
           "settings": vars(args), "results": results}
    path = ROOT / "bench" / "results" / "labels_api.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print("| backend | labels/s | p50 ms | p99 ms | trivial GET/s | its p99 ms | share | "
          "stored vs 2xx |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        lab, triv = r["labels"], r["trivial"]
        print(f"| {r['backend']} | {lab['per_s']:.0f} | {lab['p50_ms']:.1f} | {lab['p99_ms']:.1f} | "
              f"{triv['per_s']:.0f} | {triv['p99_ms']:.1f} | {100 * r['share_of_ceiling']:.0f} % | "
              f"{r['stored']} / {lab['ok']} |")
    shutil.rmtree(tmp, ignore_errors=True)
    for r in results:
        if r["labels"]["not_ok"]:  # a measured rate with refused requests in it means nothing
            sys.exit(f"{r['backend']}: {r['labels']['not_ok']} labels were refused; if the "
                     f"{args.queries} queries ran out, raise --queries")
        print(f"api_labels_per_s_{r['backend']}={r['labels']['per_s']:.0f}")
        print(f"api_p99_vs_ceiling_{r['backend']}={r['p99_vs_ceiling']:.2f}")
    first = results[0]
    print(f"api_share_of_ceiling_{first['backend']}={first['share_of_ceiling']:.2f}")


if __name__ == "__main__":
    main()
