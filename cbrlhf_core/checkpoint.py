"""Checkpoints: one file per run holding everything needed to resume exactly, written atomically
(a crash mid-write leaves the previous checkpoint intact)."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from cbrlhf_core.algorithms import unread_settings


def save_checkpoint(state: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    return torch.load(path, map_location="cpu", weights_only=False)


RESUMABLE = ("total_steps", "device")
"""Settings a resumed run may change: more (or fewer) steps extend a run or end it sooner,
and a run may move to another device. Every other setting is part of what the run is."""


def flat_settings(cfg) -> dict[str, object]:
    """A config as {dotted name: value} (`sac.lr`, `feedback.teacher.beta`, ...)."""
    from cbrlhf_core.config import to_dict

    def walk(d: dict, prefix: str):
        for key, value in d.items():
            if isinstance(value, dict):
                yield from walk(value, f"{prefix}{key}.")
            else:
                yield prefix + key, tuple(value) if isinstance(value, list) else value

    return dict(walk(to_dict(cfg), ""))


def _same(a, b) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and a != a and b != b)


def differing_settings(a, b) -> list[str]:
    """The dotted names of the settings whose values differ between configs a and b, less
    those that neither reads (algorithms.unread_settings): [] for one run's settings, what
    decides whether a stored run is the run a config asks for."""
    old, new = flat_settings(a), flat_settings(b)
    unread = unread_settings(a) & unread_settings(b)
    return [n for n in old if n not in unread and not _same(old[n], new[n])]


def holds_run(out_dir: str | Path) -> bool:
    out_dir = Path(out_dir)
    return (out_dir / "checkpoint.pt").is_file() or (out_dir / "metrics.jsonl").is_file()


def open_run_dir(out_dir: str | Path, requested, resume: bool, resume_hint: str = "--resume"):
    """What a command may do with `out_dir`: (the config to run with, the checkpoint to resume
    from or None, notes on what a resume changed).

    `requested` is the config asked for, or for a resume a function of the checkpoint's config
    that gives it (the flags given, applied on the checkpoint's settings). A directory that
    holds a run is refused unless `resume`; a resume applies the differences in RESUMABLE and
    refuses any other, naming each. Raises ConfigError with a message for people."""
    from cbrlhf_core.config import ConfigError, from_dict

    out_dir = Path(out_dir)
    checkpoint = out_dir / "checkpoint.pt"
    if not resume:
        if holds_run(out_dir):
            raise ConfigError(f"{out_dir} already holds a run; pass {resume_hint} to continue it "
                              f"or choose another --out for a new one")
        return requested, None, []
    if not checkpoint.is_file():
        raise ConfigError(f"{resume_hint}: there is no checkpoint at {checkpoint}")
    state = load_checkpoint(checkpoint)
    saved, done = from_dict(state["config"]), state["iteration"]
    if callable(requested):
        try:
            requested = requested(from_dict(state["config"]))
        except ValueError as exc:  # ConfigError too
            raise ConfigError(f"{resume_hint}: {exc}") from None
    old, new = flat_settings(saved), flat_settings(requested)
    changed = differing_settings(saved, requested)
    refused = [n for n in changed if n not in RESUMABLE]
    if refused:
        listing = "; ".join(f"{n} {old[n]!r} (asked {new[n]!r})" for n in refused)
        raise ConfigError(f"{resume_hint}: the run in {out_dir} has other settings: {listing}. "
                          f"A resume may change only {' and '.join(RESUMABLE)}; choose another "
                          f"--out for a new run")
    for name in changed:
        setattr(saved, name, getattr(requested, name))
    saved.validate()
    if saved.iterations < done:
        raise ConfigError(f"{resume_hint}: total_steps {saved.total_steps} is fewer outer "
                          f"iterations ({saved.iterations}) than the run has done ({done})")
    unread = [n for n in old if n not in changed and not _same(old[n], new[n])]
    return saved, checkpoint, [f"{n} {old[n]!r} -> {new[n]!r}" for n in changed] + [
        f"{n} stays {old[n]!r}: {saved.algorithm} does not read it" for n in unread]
