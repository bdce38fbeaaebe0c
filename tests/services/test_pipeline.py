"""The Ray pipeline: rollout workers with off-screen clips, faults, `cbrlhf run` end to end
(embedded service and oracle), a killed trainer actor, and a two-node cluster on loopback."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cbrlhf.rollout.gl import choose_backend
from cbrlhf_core.config import preset
from cbrlhf_core.data.trajectory import TrajectoryPair

if choose_backend() is None and os.environ.get("CBRLHF_REQUIRE_ALL") == "1":
    raise RuntimeError("the rendering tests must run here: apt install libosmesa6")
pytestmark = [pytest.mark.ray, pytest.mark.render, pytest.mark.skipif(
    choose_backend() is None, reason="no off-screen OpenGL (apt install libosmesa6)")]
ray = pytest.importorskip("ray")
CBRLHF = str(Path(sys.executable).with_name("cbrlhf"))


def tiny(env: str = "Swimmer", iterations: int = 2):
    cfg = preset("test")
    cfg.env = env
    cfg.total_steps = iterations * cfg.steps_per_iter
    cfg.feedback.pairs_per_iter = 6
    return cfg


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    yield
    ray.shutdown()


def test_pool_rolls_out_like_the_core_and_renders_mp4(local_ray):
    from cbrlhf.rollout.render import count_frames
    from cbrlhf.rollout.workers import RolloutPool
    from cbrlhf_core.rollout import LocalRollout

    cfg = tiny("HalfCheetah")
    pool = RolloutPool(cfg, workers=2, cpus_per_worker=0.5)
    try:
        assert {i["gl"] for i in pool.clip_info} == {choose_backend()}
        local = LocalRollout(cfg)
        weights = local.actor.state_dict()
        trajs = pool(weights, 3, list(range(5)))
        reference = local(weights, 3, list(range(5)))
        local.close()
        assert [t.seed for t in trajs] == list(range(5))
        for a, b in zip(trajs, reference):
            np.testing.assert_array_equal(a.qpos, b.qpos)
            np.testing.assert_array_equal(a.rewards, b.rewards)
        clips = pool.render_clips(trajs[:3])
        assert all(c[4:8] == b"ftyp" for c in clips)
        assert [count_frames(c) for c in clips] == [len(t) + 1 for t in trajs[:3]]
        assert pool.render_clips(trajs[:3]) == clips  # the same clip, byte for byte
    finally:
        pool.shutdown()


def test_the_pool_computes_the_rollout_score_terms_of_the_core(local_ray):
    """The counterfactual rollouts of upper.score_estimator=rollout run on the workers, the
    points split over them, with the in-process backend's result; a trainer uses them."""
    import torch

    from cbrlhf.rollout.workers import RolloutPool
    from cbrlhf_core.feedback import SyntheticOracle
    from cbrlhf_core.models.networks import StateActionModel
    from cbrlhf_core.queries import pairs_to_batch
    from cbrlhf_core.rollout import LocalRollout
    from cbrlhf_core.trainer import Trainer
    from cbrlhf_core.upper.rollout_scores import select_points

    cfg = tiny()
    cfg.upper.score_estimator = "rollout"
    cfg.upper.rollout_points, cfg.upper.rollout_count, cfg.upper.rollout_horizon = 2, 2, 5
    pool = RolloutPool(cfg, workers=2, cpus_per_worker=0.5, render=None)
    try:
        local = LocalRollout(cfg)
        weights = local.actor.state_dict()
        clips = local(weights, 1, list(range(4)))
        pairs = [TrajectoryPair(clips[0], clips[1], 1, "a"), TrajectoryPair(clips[2], clips[3], 1, "b")]
        batch = pairs_to_batch(pairs, SyntheticOracle(seed=0).label(pairs, 1),
                               cfg.feedback.clip_length, torch.device("cpu"))
        points = select_points(batch, len(clips[0].qpos[0]), 3, seed=0).points
        models = [StateActionModel(batch.obs0.shape[-1], batch.act0.shape[-1], (8,))]
        settings = {"gamma": 0.99, "horizon": 5, "rollouts": 2}
        on_ray = pool.score_differences(weights, models, points, **settings)
        reference = local.score_differences(weights, models, points, **settings)
        local.close()
        assert on_ray.shape == (len(points), 9) and np.abs(on_ray).sum() > 0
        np.testing.assert_allclose(on_ray, reference, rtol=1e-6, atol=1e-9)
        history = Trainer(cfg, SyntheticOracle(seed=0), rollout=pool).run()
        assert history[-1]["upper/score_norm_reward"] > 0
        assert history[-1]["upper/score_norm_cost"] > 0
    finally:
        pool.shutdown()


def test_a_rollout_does_not_wait_behind_rendering_clips(local_ray):
    """Clips render on clip workers of lower priority: a rollout asked while many clips are
    rendering comes back before they are done (on an actor that rendered it would queue
    behind them: Ray runs an actor's calls in order)."""
    from cbrlhf.rollout.workers import CLIP_NICENESS, RolloutPool
    from cbrlhf_core.rollout import LocalRollout

    cfg = tiny("HalfCheetah")
    pool = RolloutPool(cfg, workers=1, cpus_per_worker=0.5)
    try:
        base = ray.get(pool.workers[0].info.remote())
        assert pool.clip_info[0]["pid"] != base["pid"]
        assert pool.clip_info[0]["niceness"] >= CLIP_NICENESS
        weights = LocalRollout(cfg).actor.state_dict()
        trajs = pool(weights, 1, list(range(4)))
        job = pool.render_clips_async(trajs * 10)  # 40 clips: seconds of rendering
        again = pool(weights, 2, [7])
        assert len(again) == 1 and again[0].seed == 7
        ready, _ = ray.wait(job.calls, timeout=0)
        assert ready == [], "the rollout waited for the clips"
        assert len(job.result()) == 40
    finally:
        pool.shutdown()


@pytest.mark.chaos
def test_a_killed_worker_is_replaced_and_its_task_retried(local_ray):
    from cbrlhf.rollout.workers import RolloutPool
    from cbrlhf_core.rollout import LocalRollout

    cfg = tiny("HalfCheetah")
    pool = RolloutPool(cfg, workers=1, cpus_per_worker=0.5)
    try:
        weights = LocalRollout(cfg).actor.state_dict()
        trajs = pool(weights, 1, list(range(6)))
        expected = pool.render_clips(trajs)
        pid = pool.clip_info[0]["pid"]
        pending = pool.clip_workers[0].render.remote(trajs)
        time.sleep(0.5)  # mid-task
        os.kill(pid, signal.SIGKILL)
        assert ray.get(pending, timeout=120) == expected
        assert ray.get(pool.clip_workers[0].info.remote())["pid"] != pid  # a new process
    finally:
        pool.shutdown()


def _db(path: Path):
    con = sqlite3.connect(path)
    con.row_factory = sqlite3.Row
    return con


def test_cbrlhf_run_end_to_end(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([CBRLHF, "run", "--preset", "test", "--steps", "400",
                           "--pairs-per-iter", "6", "--out", str(out), "--clip-size", "128"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "cb-rlhf on Swimmer (seed 0)" in proc.stdout
    history = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["iteration"] for m in history] == [1, 2]
    assert all(m["labels/received"] == 6 for m in history)
    assert (out / "curves.png").stat().st_size > 0
    assert any((out / "tensorboard").iterdir())
    con = _db(out / "service" / "cbrlhf.db")
    assert con.execute("select count(*) from query").fetchone()[0] == 12
    assert con.execute("select count(*) from label").fetchone()[0] == 12
    assert con.execute("select count(distinct query_id) from label").fetchone()[0] == 12
    assert con.execute("select status from experiment").fetchone()[0] == "finished"
    names = {r[0] for r in con.execute("select distinct name from metric")}
    assert {"eval/return", "lagrange/lambda", "upper/L_r"} <= names
    # every queried trajectory's clip, uploaded by the clip workers before the run ended
    assert con.execute("select count(*) from trajectory").fetchone()[0] == 24
    assert con.execute("select count(*) from trajectory where clip_file is null").fetchone()[0] == 0
    clip = con.execute("select clip_file, length from trajectory limit 1").fetchone()
    from cbrlhf.rollout.render import count_frames

    data = (out / "service" / "clips" / clip["clip_file"]).read_bytes()
    assert count_frames(data) == clip["length"] + 1


@pytest.mark.chaos
def test_a_killed_trainer_resumes_from_its_checkpoint(tmp_path):
    from cbrlhf.pipeline import RunTarget, run_experiment
    from cbrlhf.run_options import PipelineOptions

    cfg = tiny(iterations=3)
    out = tmp_path / "run"
    killed = []

    def on_progress(p):
        # kill the trainer once, mid-run, after its first checkpoint
        if not killed and p.get("iteration", 0) >= 1 and p.get("pid"):
            os.kill(p["pid"], signal.SIGKILL)
            killed.append(p["iteration"])

    settings = PipelineOptions(workers=1, cpus_per_worker=0.5, tensorboard=False)
    history = run_experiment(cfg, out, RunTarget(), settings, on_progress=on_progress)
    assert killed, "the trainer was never killed"
    assert [m["iteration"] for m in history] == [1, 2, 3]
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["iteration"] for m in lines] == [1, 2, 3]  # nothing logged twice
    con = _db(out / "service" / "cbrlhf.db")
    n = 3 * cfg.feedback.pairs_per_iter
    assert con.execute("select count(*) from query").fetchone()[0] == n
    assert con.execute("select count(*) from trajectory").fetchone()[0] == 2 * n
    assert tuple(con.execute("select count(*), count(distinct query_id) from label").fetchone()) == (n, n)
    assert all(m["labels/received"] == cfg.feedback.pairs_per_iter for m in history)

    # the same seed without the kill: the resumed run ends with the same numbers
    calm = run_experiment(cfg, tmp_path / "calm", RunTarget(), settings)
    learned = [k for k in history[-1] if not k.startswith("time/")]
    assert [k for k in calm[-1] if not k.startswith("time/")] == learned
    for key in learned:
        assert history[-1][key] == pytest.approx(calm[-1][key], rel=1e-6, abs=1e-9), key


def test_two_node_cluster_on_loopback(tmp_path):
    from tests.raycluster import LoopbackCluster

    if ray.is_initialized():
        ray.shutdown()
    cluster = LoopbackCluster(head_cpus=1)
    try:
        cluster.add_node(cpus=2)
        cluster.wait_for_nodes(2)
        ray.init(address=cluster.address, logging_level="ERROR", log_to_driver=False)
        try:
            deadline = time.monotonic() + 60  # both nodes up and offering their CPUs
            while ray.cluster_resources().get("CPU", 0) < 3 and time.monotonic() < deadline:
                time.sleep(0.5)
            assert len([n for n in ray.nodes() if n["Alive"]]) == 2
            cluster.wait_until_ready()
        finally:
            ray.shutdown()
        out = tmp_path / "run"
        proc = subprocess.run([CBRLHF, "run", "--ray-address", cluster.address, "--preset", "test",
                               "--steps", "200", "--pairs-per-iter", "4", "--out", str(out),
                               "--clip-size", "64"], capture_output=True, text=True, timeout=600,
                              env=cluster.env)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        con = _db(out / "service" / "cbrlhf.db")
        assert con.execute("select count(*) from label").fetchone()[0] == 4
    finally:
        cluster.stop()


def test_sweep_runs_a_grid_and_writes_the_table(tmp_path):
    spec = tmp_path / "tiny.yaml"
    spec.write_text("name: tiny\npreset: test\nalgorithms: [cb-rlhf, pebble]\nenvs: [Swimmer]\n"
                    "seeds: [0, 1]\nsteps: 200\npairs_per_iter: 4\nconcurrency: 2\n")
    out = tmp_path / "sweep"
    proc = subprocess.run([CBRLHF, "sweep", str(spec), "--out", str(out)], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = (out / "table.csv").read_text().splitlines()
    assert rows[0].startswith("algorithm,env,seeds") and len(rows) == 3
    assert all(",Swimmer,2," in r for r in rows[1:])
    table = (out / "table.md").read_text()
    assert "| Swimmer |" in table and "pebble" in table and "±" in table
    assert (out / "table.png").stat().st_size > 0
    # a second call keeps the finished runs and only aggregates
    again = subprocess.run([CBRLHF, "sweep", str(spec), "--out", str(out)], capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0 and (out / "table.csv").read_text().splitlines() == rows


def test_a_sweep_reuses_a_run_made_elsewhere_and_never_trains_into_a_foreign_one(tmp_path):
    """`reuse:`: a cell that `cbrlhf train` made with the cell's settings is linked in, not run
    again, and counted done from the start; the same name made with other settings is passed
    over and the cell runs; a link to a run that is not the cell's is refused as a failed
    cell, the run behind it untouched."""
    flags = ["--preset", "test", "--steps", "200", "--pairs-per-iter", "4", "--env", "Swimmer",
             "--algorithm", "pebble", "--quiet"]
    made, other = tmp_path / "made", tmp_path / "other"
    for out, extra in ((made / "Swimmer-pebble-s1", ["--seed", "1"]),
                       (other / "Swimmer-pebble-s0", ["--seed", "0", "--set", "sac.lr=0.002"])):
        proc = subprocess.run([CBRLHF, "train", *flags, *extra, "--out", str(out)],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stdout + proc.stderr
    kept = (made / "Swimmer-pebble-s1" / "metrics.jsonl").read_bytes()
    foreign = (other / "Swimmer-pebble-s0" / "metrics.jsonl").read_bytes()
    (tmp_path / "specs").mkdir()
    spec = tmp_path / "specs" / "grid.yaml"
    grid = "name: grid\npreset: test\nalgorithms: [pebble]\nenvs: [Swimmer]\nsteps: 200\n" \
           "pairs_per_iter: 4\nconcurrency: 1\n"
    spec.write_text(grid + "seeds: [0, 1]\nreuse: [../other, ../made]\n")
    out = tmp_path / "sweep"
    ran, reused = out / "Swimmer-pebble-s0", out / "Swimmer-pebble-s1"
    proc = subprocess.Popen([CBRLHF, "sweep", str(spec), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    first = next(line for line in proc.stdout if line.startswith("runs "))
    # the reused cell counts before the one ahead of it in the grid has run
    assert first.startswith("runs 1/2") and not (ran / "checkpoint.pt").exists(), first
    rest, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, first + rest
    assert "1 of 2 runs reused" in rest, rest
    assert reused.is_symlink() and reused.resolve() == (made / "Swimmer-pebble-s1").resolve()
    assert (reused / "metrics.jsonl").read_bytes() == kept  # not run again
    assert not ran.is_symlink() and (ran / "checkpoint.pt").is_file()  # other settings: ran
    assert (out / "table.csv").read_text().splitlines()[1].split(",")[2] == "2"  # both seeds
    # a link the sweep did not make to a run with other settings: refused, not trained into
    spec.write_text(grid + "seeds: [0]\n")
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "Swimmer-pebble-s0").symlink_to(other / "Swimmer-pebble-s0")
    proc = subprocess.run([CBRLHF, "sweep", str(spec), "--out", str(stray)], capture_output=True,
                          text=True, timeout=600)
    said = " ".join(proc.stderr.split())  # as one line, whatever the console's width
    assert proc.returncode == 1 and "remove the link to run the cell here" in said, said
    assert (other / "Swimmer-pebble-s0" / "metrics.jsonl").read_bytes() == foreign
    assert (stray / "table.csv").read_text().splitlines()[1].split(",")[2] == "0"  # nor read


@pytest.mark.chaos
@pytest.mark.parametrize("how", ["SIGKILL", "SIGINT"])
def test_a_killed_sweep_resumes_without_redoing_finished_runs(tmp_path, how):
    """`cbrlhf sweep` killed mid-grid (SIGKILL to every process of it, as a reboot would) or
    interrupted (Ctrl-C: SIGINT to its process group): the next call keeps the finished runs
    as they are, resumes the interrupted one from its checkpoint and runs the rest; the wall
    time counts both sessions. Ctrl-C says how to resume and marks nothing failed."""
    from cbrlhf.sweep import sweep_wall_seconds

    spec = tmp_path / "grid.yaml"
    spec.write_text("name: grid\npreset: test\nalgorithms: [safe-rlhf]\nenvs: [Swimmer]\n"
                    "seeds: [0, 1, 2]\nsteps: 600\npairs_per_iter: 4\nconcurrency: 1\n")
    out = tmp_path / "sweep"
    first, second = out / "Swimmer-safe-rlhf-s0", out / "Swimmer-safe-rlhf-s1"

    def iterations(run: Path) -> list[int]:
        path = run / "metrics.jsonl"
        return ([json.loads(x)["iteration"] for x in path.read_text().splitlines()]
                if path.is_file() else [])

    # started as `nohup cbrlhf sweep ... &` starts it, with SIGINT inherited ignored: Ctrl-C
    # (kill -INT) must stop it all the same
    proc = subprocess.Popen([CBRLHF, "sweep", str(spec), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.monotonic() + 400
    while not (iterations(first) == [1, 2, 3] and iterations(second)):
        assert proc.poll() is None and time.monotonic() < deadline, "the sweep never got there"
        time.sleep(0.2)
    os.killpg(proc.pid, getattr(signal, how))
    _, err = proc.communicate(timeout=120)
    if how == "SIGINT":
        assert proc.returncode == 130 and "resume" in err and "Traceback" not in err, err
        assert not list(out.glob("*/error.txt"))  # interrupted, not failed
    finished = (first / "metrics.jsonl").read_bytes()
    stamp = (first / "metrics.jsonl").stat().st_mtime_ns
    interrupted = iterations(second)
    assert 1 <= len(interrupted) < 3

    again = subprocess.run([CBRLHF, "sweep", str(spec), "--out", str(out)], capture_output=True,
                           text=True, timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    assert (first / "metrics.jsonl").read_bytes() == finished  # not redone
    assert (first / "metrics.jsonl").stat().st_mtime_ns == stamp
    assert iterations(second) == [1, 2, 3]  # resumed: no iteration logged twice
    assert iterations(out / "Swimmer-safe-rlhf-s2") == [1, 2, 3]
    sessions = (out / "sessions.log").read_text().splitlines()
    ends = ["end"] if how == "SIGINT" else []
    assert [line.split()[0] for line in sessions] == ["start", *ends, "start", "end"]
    assert "commit" in sessions[0]  # the code each session ran
    assert 0 < sweep_wall_seconds(out)


def test_sweep_files_are_checked(tmp_path):
    bad = tmp_path / "bad.yaml"
    for text, words in (("algorithms: [ppo]\nenvs: [Swimmer]\nseeds: [0]\n", "unknown algorithm"),
                        ("algorithms: [parl]\nenvs: [Ant]\nseeds: [0]\n", "unknown task"),
                        ("algorithms: [parl]\nenvs: [Swimmer]\nseeds: [0]\nsteeps: 5\n", "steeps"),
                        ("algorithms: [parl]\nenvs: [Swimmer]\n", "seeds must be"),
                        ("[1, 2", "not valid YAML")):
        bad.write_text(text)
        proc = subprocess.run([CBRLHF, "sweep", str(bad)], capture_output=True, text=True)
        assert proc.returncode == 2 and words in proc.stderr, (text, proc.stderr)
        assert "Traceback" not in proc.stderr


def test_rendering_self_test_names_what_to_install():
    code = ("from cbrlhf.rollout.render import ClipRenderer, RenderError\n"
            "try:\n    ClipRenderer('Swimmer')\nexcept RenderError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "MUJOCO_GL": "glx", "DISPLAY": ""})
    assert "off-screen rendering with MUJOCO_GL=glx failed" in out.stdout, out.stdout + out.stderr
    assert "libosmesa6" in out.stdout
