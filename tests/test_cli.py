"""The command line: clear errors for bad input, and the in-process train command end to end."""

import json
import os
import subprocess
import sys

import pytest


def cbrlhf(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "cbrlhf.cli", *args], capture_output=True,
                          text=True, cwd=cwd)


def test_envs_lists_all_tasks():
    out = cbrlhf("envs")
    assert out.returncode == 0, out.stderr
    for name in ("Walker2d", "HalfCheetah", "Hopper", "Swimmer"):
        assert name in out.stdout
    out = cbrlhf("envs", "--cost", "velocity")
    assert out.returncode == 0 and "2.3415" in out.stdout


def test_bad_input_gives_a_message_not_a_traceback(tmp_path):
    for args, needle in [
        (("envs", "--cost", "speed"), "speed"),
        (("train", "--env", "Ant", "--preset", "test"), "unknown task"),
        (("train", "--algo", "ppo", "--preset", "test"), "unknown algorithm"),
        (("train", "--preset", "test", "--set", "sac.lr=fast"), "sac.lr expects float"),
        (("train", "--preset", "test", "--set", "sac.nope=1"), "unknown setting"),
        (("train", "--preset", "test", "--steps", "0"), "--steps: Input should be greater"),
        (("train", "--preset", "huge"), "unknown preset"),
        (("train", "--preset", "test", "--resume", "--out", str(tmp_path / "x")), "no checkpoint"),
        (("train", "--preset", "test", "--set", "feedback.mode=async", "--out", str(tmp_path / "y")),
         "needs a source that takes queries without waiting"),
        (("run", "--preset", "test", "--feedback", "later"), "--feedback: feedback.mode must be"),
        (("run", "--preset", "test", "--oracle-annotators", "0"), "--oracle-annotators"),
    ]:
        out = cbrlhf(*args)
        assert out.returncode == 2, (args, out.stdout, out.stderr)
        assert needle in out.stderr, (args, out.stderr)
        assert "Traceback" not in out.stderr


def test_train_writes_metrics_checkpoint_and_plots_and_resumes(tmp_path):
    run = tmp_path / "run"
    out = cbrlhf("train", "--preset", "test", "--algo", "safe-rlhf", "--steps", "400",
                 "--out", str(run))
    assert out.returncode == 0, out.stderr
    assert "violation rate" in out.stdout
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [1, 2]
    assert (run / "checkpoint.pt").is_file() and (run / "curves.png").stat().st_size > 1000
    assert (run / "config.yaml").read_text().startswith("env: Swimmer\nalgorithm: safe-rlhf\n")
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))  # as `run` writes
    again = cbrlhf("train", "--preset", "test", "--out", str(run))
    assert again.returncode == 2 and "--resume" in again.stderr
    # the preset's budget (600 steps) is longer: the resume extends the run to iteration 3
    more = cbrlhf("train", "--preset", "test", "--algo", "safe-rlhf", "--out", str(run),
                  "--resume", "--set", "upper.indirect_ratio_max=10")
    assert more.returncode == 0, more.stderr
    assert "resuming with total_steps 400 -> 600" in more.stdout
    # a setting the algorithm never reads is not a change to refuse, nor one to make silently
    assert "resuming with upper.indirect_ratio_max stays 1.0: safe-rlhf does not read it" in (
        " ".join(more.stdout.split()))
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [1, 2, 3]
    assert "total_steps: 600" in (run / "config.yaml").read_text()
    # each session that worked on the run names its code and processor (sweep_commits reads it)
    from cbrlhf.sweep import code_commit, sweep_commits

    sessions = [line.split()[0] for line in (run / "sessions.log").read_text().splitlines()]
    assert sessions == ["start", "end", "start", "end"]
    assert sweep_commits(run) == ([code_commit()] if code_commit() else [])


def test_a_run_directory_with_a_checkpoint_is_refused_without_resume(tmp_path):
    """`train` and `run` alike: a directory holding a run is refused without --resume, and
    --resume refuses flags that would make it another run, naming each."""
    run = tmp_path / "run"
    out = cbrlhf("train", "--preset", "test", "--steps", "200", "--out", str(run))
    assert out.returncode == 0, out.stderr
    for command in ("train", "run"):
        again = cbrlhf(command, "--preset", "test", "--out", str(run))
        assert again.returncode == 2, (command, again.stdout)
        assert "already holds a run; pass --resume" in " ".join(again.stderr.split()), command
        other = cbrlhf(command, "--algo", "pebble", "--env", "Hopper", "--out", str(run),
                       "--resume")
        err = " ".join(other.stderr.split())
        assert other.returncode == 2 and "Traceback" not in err, (command, err)
        assert "algorithm 'cb-rlhf' (asked 'pebble')" in err, (command, err)
        assert "env 'Swimmer' (asked 'Hopper')" in err, (command, err)
        # one flag that may change beside one that may not: nothing is applied
        mixed = cbrlhf(command, "--steps", "1000", "--set", "sac.lr=0.1", "--out", str(run),
                       "--resume")
        assert mixed.returncode == 2, command
        assert "sac.lr 0.001 (asked 0.1)" in " ".join(mixed.stderr.split()), command
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 1


def test_config_show_prints_the_resolved_settings_and_typos_get_candidates():
    out = cbrlhf("config", "show", "--preset", "medium", "--env", "HalfCheetah",
                 "--set", "sac.hidden=64", "--set", "eval.sampled=no")
    assert out.returncode == 0, out.stderr
    import yaml

    shown = yaml.safe_load(out.stdout)
    assert shown["env"] == "HalfCheetah" and shown["total_steps"] == 60_000
    assert shown["sac"]["hidden"] == [64] and shown["eval"]["sampled"] is False
    for setting, needle in (("sac.lrr=3e-4", "did you mean 'sac.lr'"),
                            ("hidden=64", "did you mean 'sac.hidden'"),
                            ("sac.betas=0.9", "sac.betas expects 2 values"),
                            ("eval.sampled=maybe", "eval.sampled expects true or false"),
                            ("sac.hidden=wide", "sac.hidden expects int")):
        bad = cbrlhf("config", "show", "--set", setting)
        assert bad.returncode == 2, setting
        err = " ".join(bad.stderr.split())  # the console wraps long lines
        assert needle in err and "Traceback" not in err, (setting, err)
        assert err.count("error:") == 1, err  # one message


def test_train_into_a_file_prints_a_plain_line_per_iteration_and_quiet_prints_none(tmp_path):
    """Output that is not a terminal (nohup, SLURM, a Ray job's log) gets one line per outer
    iteration with the progress bar's fields; --quiet keeps only the results."""
    out = cbrlhf("train", "--preset", "test", "--out", str(tmp_path / "a"))
    assert out.returncode == 0, out.stderr
    lines = [x for x in out.stdout.splitlines() if x.startswith("outer iterations ")]
    assert [x.split()[2] for x in lines] == ["1/3", "2/3", "3/3"], out.stdout
    assert all("steps " in x and "labels " in x and "viol " in x for x in lines)
    quiet = cbrlhf("train", "--preset", "test", "--quiet", "--out", str(tmp_path / "b"))
    assert quiet.returncode == 0, quiet.stderr
    assert "outer iterations" not in quiet.stdout and "violation rate" in quiet.stdout


def test_ctrl_c_on_train_says_how_to_resume_and_the_resume_needs_no_flags(tmp_path):
    """Ctrl-C (SIGINT, even where it was inherited ignored, as `nohup ... &` leaves it) stops
    `cbrlhf train` with exit code 130 and the command that continues it; that command alone,
    without the run's flags, continues with the checkpoint's settings."""
    import signal
    import time

    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cbrlhf.cli", "train", "--preset", "test", "--algo",
         "safe-rlhf", "--env", "Swimmer", "--steps", "600", "--out", str(run)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.monotonic() + 300
    while not (run / "checkpoint.pt").is_file():
        assert proc.poll() is None and time.monotonic() < deadline, "no checkpoint was written"
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    err = " ".join(err.split())  # the console wraps long lines
    assert proc.returncode == 130, err
    assert f"cbrlhf train --out {run} --resume" in err and "Traceback" not in err
    done = len((run / "metrics.jsonl").read_text().splitlines())
    assert 1 <= done < 3
    more = cbrlhf("train", "--out", str(run), "--resume")
    assert more.returncode == 0, more.stderr
    assert "safe-rlhf on Swimmer: 3 outer iterations" in " ".join(more.stdout.split())
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [1, 2, 3]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("eval") / "run"
    out = cbrlhf("train", "--preset", "test", "--out", str(run), "-q")
    assert out.returncode == 0, out.stderr
    return run


def test_eval_repeats_a_finished_runs_last_evaluation(finished_run, tmp_path):
    final = json.loads((finished_run / "metrics.jsonl").read_text().splitlines()[-1])
    out = cbrlhf("eval", str(finished_run))
    assert out.returncode == 0, out.stderr
    rows = {line.split("│")[1].strip(): line for line in out.stdout.splitlines()
            if line.count("│") > 3}
    for policy, prefix in (("deterministic", "eval/"), ("sampled", "eval_sampled/")):
        assert f"{final[prefix + 'return']:.1f} ± {final[prefix + 'return_std']:.1f}" in (
            rows[policy]), (policy, out.stdout)
    missing = cbrlhf("eval", str(tmp_path / "nothing"))
    assert missing.returncode == 2 and "no checkpoint" in missing.stderr


@pytest.mark.render
def test_eval_renders_an_episode(finished_run, tmp_path):
    from cbrlhf.rollout.gl import choose_backend

    if choose_backend() is None:
        if os.environ.get("CBRLHF_REQUIRE_ALL") == "1":
            pytest.fail("no off-screen OpenGL (install libosmesa6)")
        pytest.skip("no off-screen OpenGL for --video")
    video = cbrlhf("eval", str(finished_run), "--episodes", "2", "--no-sampled", "--video",
                   str(tmp_path / "episode.mp4"))
    assert video.returncode == 0, video.stderr
    assert (tmp_path / "episode.mp4").read_bytes()[4:8] == b"ftyp"  # an MP4 container
    assert "video: " in video.stdout and "sampled" not in video.stdout.split("deterministic")[1]
