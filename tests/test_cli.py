"""The command line: clear errors for bad input, and the in-process train command end to end."""

import json
import subprocess
import sys


def cbrlhf(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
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
    again = cbrlhf("train", "--preset", "test", "--out", str(run))
    assert again.returncode == 2 and "--resume" in again.stderr
    # a longer budget continues the same run from iteration 3
    more = cbrlhf("train", "--preset", "test", "--algo", "safe-rlhf", "--out", str(run),
                  "--resume")
    assert more.returncode == 0, more.stderr
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 2  # budget already reached


def test_ctrl_c_on_train_says_how_to_resume_and_the_resume_needs_no_flags(tmp_path):
    """Ctrl-C (SIGINT, even where it was inherited ignored, as `nohup ... &` leaves it) stops
    `cbrlhf train` with exit code 130 and the command that continues it; that command alone,
    without the run's flags, continues with the checkpoint's settings."""
    import signal
    import time

    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "train", "--preset", "test", "--algo",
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
