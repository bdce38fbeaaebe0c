"""Who is calling: the identity every route and service function is given."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Principal:
    id: int
    name: str
    role: str
    experiments: frozenset[int] | None
    """The experiments this token may see: an annotator's, or a scoped trainer's or oracle's,
    assignments; None for a token that sees every experiment (an admin's, or a trainer's or
    oracle's whose account has no assignment)."""

    def may_see(self, experiment_id: int) -> bool:
        return self.experiments is None or experiment_id in self.experiments
