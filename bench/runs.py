"""Resumable runs of `cbrlhf train` for the benchmarks: one directory per run, metrics kept in
the repository and checkpoints not, so a benchmark started again (a fresh clone too) skips
what finished, resumes what was interrupted and runs what is missing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def history(path: Path) -> list[dict]:
    metrics = path / "metrics.jsonl"
    return ([json.loads(x) for x in metrics.read_text().splitlines() if x.strip()]
            if metrics.exists() else [])


def iterations(preset: str, env: str, algorithm: str, overrides: list[str]) -> int:
    sys.path.insert(0, str(ROOT))
    from cbrlhf_core.config import build_config

    return build_config(preset, env, algorithm, 0, overrides=overrides).iterations


class StaleRun(RuntimeError):
    """A run directory made with other settings than the benchmark now asks for (a default
    changed since, or a variant's settings did): reading it, or resuming it, would report one
    configuration under another's name."""


def check_settings(path: Path, preset: str, env: str, algorithm: str,
                   overrides: list[str]) -> None:
    """Raise StaleRun if the run's config.yaml differs from the settings it would get now."""
    sys.path.insert(0, str(ROOT))
    from cbrlhf_core.checkpoint import differing_settings, flat_settings
    from cbrlhf_core.config import ConfigError, build_config, stored_config

    saved = path / "config.yaml"
    if not saved.is_file():
        return
    try:
        stored = stored_config(saved)
    except ConfigError as e:
        raise StaleRun(f"{saved} no longer reads as a config: {e}") from None
    expected = build_config(preset, env, algorithm, stored.seed, overrides=overrides)
    if differ := differing_settings(stored, expected):
        was, now = flat_settings(stored), flat_settings(expected)
        listing = ", ".join(f"{n}={was[n]!r} (now {now[n]!r})" for n in differ)
        raise StaleRun(f"{path} was made with other settings than this benchmark now gives "
                       f"it: {listing}. Move the directory away to keep it, or delete it to "
                       "run it again.")


def finished(path: Path, preset: str, env: str, algorithm: str, overrides: list[str]) -> list[dict]:
    """The run's history if it logged its last outer iteration, else [] (services/results.py:
    the one rule for "final"). A run made with other settings is a StaleRun, never read."""
    check_settings(path, preset, env, algorithm, overrides)
    h = history(path)
    return h if h and h[-1]["iteration"] >= iterations(preset, env, algorithm, overrides) else []


def train(path: Path, preset: str, env: str, algorithm: str, seed: int,
          overrides: list[str], command: str = "train", extra: tuple[str, ...] = (),
          reuse: tuple[Path, ...] = ()) -> str:
    """Run (or resume, or skip) one `cbrlhf <command>` (train, or run on a local Ray with
    `extra` flags) into `path`, its output in <command>.log. Where `path` holds nothing and a
    folder of `reuse` holds this run, finished with the same settings, `path` becomes a link
    to it instead (one config, one run; cbrlhf/sweep.py)."""
    sys.path.insert(0, str(ROOT))
    from cbrlhf.sweep import link_run, reusable_run
    from cbrlhf_core.config import build_config

    if not path.exists() and (source := reusable_run(
            build_config(preset, env, algorithm, seed, overrides=overrides), list(reuse))):
        link_run(path, source)
        return f"{path.name}: reused, {os.path.relpath(source, ROOT)}"
    if finished(path, preset, env, algorithm, overrides):
        return f"{path.name}: finished before"
    if history(path) and not (path / "checkpoint.pt").exists():  # partial, no checkpoint
        (path / "metrics.jsonl").unlink()  # (e.g. a fresh clone): starts over
    cmd = [str(ROOT / ".venv/bin/cbrlhf"), command, *extra, "--env", env, "--algorithm",
           algorithm, "--preset", preset, "--seed", str(seed), "--out", str(path), "--quiet"]
    for item in overrides:
        cmd += ["--set", item]
    if (path / "checkpoint.pt").exists():
        cmd.append("--resume")
    path.mkdir(parents=True, exist_ok=True)
    with open(path / f"{command}.log", "a") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "OMP_NUM_THREADS": "1"}).returncode
    return f"{path.name}: {'finished' if rc == 0 else f'failed (exit {rc}, see {command}.log)'}"


def kept_section(doc: Path, heading: str) -> str:
    """A report's hand-written section, from `heading` to the end ("" where it has none): what
    a report made again from its runs carries over."""
    text = doc.read_text() if doc.is_file() else ""
    return text[text.index(heading):] if heading in text else ""


SUPERSEDED = "> **Superseded"


def write_report(doc: Path, text: str) -> None:
    """Write a report made again from its runs. A superseded note that the page carries (a
    blockquote starting SUPERSEDED, put there when a newer page replaced it) stays under the
    title, so that remaking an old page never makes it read as current again."""
    old = doc.read_text().splitlines() if doc.is_file() else []
    start = next((i for i, line in enumerate(old) if line.startswith(SUPERSEDED)), None)
    if start is not None and SUPERSEDED not in text:
        end = start
        while end < len(old) and old[end].startswith(">"):
            end += 1
        title, _, body = text.partition("\n")
        text = "\n".join([title, "", *old[start:end], "", body.lstrip("\n")])
    doc.write_text(text)
