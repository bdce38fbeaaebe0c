"""One config and seed through every path: `cbrlhf train`, `cbrlhf run` (the embedded default)
and a one-run `cbrlhf sweep` must log the same numbers, bit for bit; and a run directory that
holds a run is refused by both commands unless `--resume`, which refuses flags that would make
it another run.

    python tests/repro_paths.py [--preset test] [--env Swimmer] [--algo cb-rlhf] [--seed 0]

prints, for each path, the iterations it logged and the metrics where it differs from `train`
(timings and the HTTP source's own round metrics aside), then what each command answers when
pointed at `train`'s finished run, and exits non-zero on a difference or an answer that is not
a refusal. tests/test_repro_paths.py runs it."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

# Wall-clock timings differ from run to run (metrics only one path logs, such as the HTTP
# source's round metrics, are left out: only the keys `train` logs are compared).
PATH_SPECIFIC = ("time/",)


def cbrlhf(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cbrlhf.cli", *args], capture_output=True,
                          text=True)


def comparable(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if not k.startswith(PATH_SPECIFIC)}


def read_metrics(run_dir: Path) -> list[dict]:
    return [comparable(json.loads(line))
            for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def differences(reference: list[dict], other: list[dict]) -> list[str]:
    """Each metric of `reference` that `other` lacks or logs differently, per iteration."""
    out = []
    if len(reference) != len(other):
        out.append(f"{len(other)} iterations, not {len(reference)}")
    for ref, got in zip(reference, other):
        for key, value in ref.items():
            if key not in got:
                out.append(f"iteration {ref['iteration']}: {key} missing")
            elif got[key] != value and not (value != value and got[key] != got[key]):  # nan
                out.append(f"iteration {ref['iteration']}: {key} {got[key]!r} != {value!r}")
    return out


def run_paths(root: Path, preset: str, env: str, algo: str, seed: int) -> dict[str, list[dict]]:
    """Each path's metrics, run into directories under `root`."""
    flags = ["--preset", preset, "--env", env, "--algo", algo, "--seed", str(seed)]
    results = {}
    for name, args in (("train", ["train", *flags]),
                       ("run", ["run", *flags, "--no-clips"])):
        out = cbrlhf(*args, "--out", str(root / name))
        if out.returncode != 0:
            raise RuntimeError(f"cbrlhf {name} failed: {out.stderr.strip()[-2000:]}")
        results[name] = read_metrics(root / name)
    sweep_file = root / "one-run.yaml"
    sweep_file.write_text(f"name: one-run\npreset: {preset}\nalgorithms: [{algo}]\n"
                          f"envs: [{env}]\nseeds: [{seed}]\nconcurrency: 1\n")
    out = cbrlhf("sweep", str(sweep_file), "--out", str(root / "sweep"))
    if out.returncode != 0:
        raise RuntimeError(f"cbrlhf sweep failed: {out.stderr.strip()[-2000:]}")
    results["sweep"] = read_metrics(root / "sweep" / f"{env}-{algo}-s{seed}")
    return results


def refusals(run_dir: Path, preset: str, env: str, algo: str, seed: int) -> dict[str, str]:
    """What `train` and `run` say when pointed at the finished run in `run_dir`: once without
    --resume, once with --resume and another algorithm and task. Each must refuse (exit 2)
    with its reason; the value is that reason, or what went wrong."""
    other_env = "Hopper" if env != "Hopper" else "Swimmer"
    other_algo = "pebble" if algo != "pebble" else "cb-rlhf"
    out = {}
    for command in ("train", "run"):
        for name, flags in (("again", ["--preset", preset, "--seed", str(seed)]),
                            ("resume as another run", ["--algo", other_algo, "--env", other_env,
                                                       "--resume"])):
            answer = cbrlhf(command, *flags, "--out", str(run_dir))
            reason = " ".join(answer.stderr.split())
            out[f"{command} {name}"] = (reason if answer.returncode == 2 and "error:" in reason
                                        else f"NOT REFUSED (exit {answer.returncode})")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="test")
    parser.add_argument("--env", default="Swimmer")
    parser.add_argument("--algo", default="cb-rlhf")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        results = run_paths(Path(tmp), args.preset, args.env, args.algo, args.seed)
        answers = refusals(Path(tmp) / "train", args.preset, args.env, args.algo, args.seed)
    failed = False
    for case, reason in answers.items():
        print(f"{case}: {reason}")
        failed |= reason.startswith("NOT REFUSED")
    for name in ("run", "sweep"):
        diff = differences(results["train"], results[name])
        keys = len(results["train"][0]) if results["train"] else 0
        print(f"{name}: {len(results[name])} iterations, "
              + ("identical to train" if not diff else f"{len(diff)} differences from train")
              + f" ({keys} metrics an iteration compared)")
        for line in diff[:20]:
            print("   ", line)
        failed |= bool(diff)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
