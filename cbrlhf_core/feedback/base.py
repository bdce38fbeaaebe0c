"""How the trainer asks for labels: one protocol, several sources (oracle, HTTP service).

The trainer hands over trajectory pairs of its current policy and gets labels back in the
paper's encoding; it cannot tell a person in the browser from the synthetic oracle.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from cbrlhf_core.data.trajectory import TrajectoryPair

EQUAL = 0.5


@dataclass(frozen=True)
class Label:
    """Answers for one pair. y_r: 0 (tau0 better), 1 (tau1 better), 0.5 (equal), None (skip).
    y_c: 1 (tau0 SAFER), 0 (tau1 safer), 0.5, None. z0/z1: 1 violates, -1 does not, None."""

    pair_key: str
    y_r: float | None
    y_c: float | None
    z0: int | None
    z1: int | None
    annotator: str = "oracle"

    def __post_init__(self) -> None:
        for name in ("y_r", "y_c"):
            v = getattr(self, name)
            if v is not None and v not in (0, 0.5, 1):
                raise ValueError(f"{name} must be 0, 0.5, 1 or None (skip), got {v!r}")
        for name in ("z0", "z1"):
            v = getattr(self, name)
            if v is not None and v not in (1, -1):
                raise ValueError(f"{name} must be 1 (violates), -1 (does not) or None, got {v!r}")

    @property
    def empty(self) -> bool:
        return self.y_r is None and self.y_c is None and self.z0 is None and self.z1 is None


@runtime_checkable
class FeedbackSource(Protocol):
    def label(self, pairs: Sequence[TrajectoryPair], iteration: int) -> list[Label]:
        """Labels for (a subset of) `pairs`; a pair may come back unanswered (not in the list)
        when a source gives up waiting. Blocking is the source's business."""
        ...


@runtime_checkable
class AsyncFeedbackSource(Protocol):
    """A source that can take queries without waiting for their answers (`feedback.mode`
    "async"): the trainer submits pairs, goes on training, and collects what has arrived."""

    def submit(self, pairs: Sequence[TrajectoryPair], iteration: int) -> None:
        """Ask for labels of `pairs`; returns without waiting for any."""
        ...

    def collect(self) -> list[Label]:
        """The labels that arrived since the last call, without waiting."""
        ...

    def pending(self) -> list[str]:
        """Keys of the submitted pairs still waiting for (some of) their labels."""
        ...

    def withdraw(self, pair_keys: Sequence[str], *, keep_started: bool = True) -> list[str]:
        """Stop waiting for these pairs; returns the keys withdrawn. With `keep_started`, a
        pair someone is labelling now, or has partly answered, stays."""
        ...
