"""Who is calling: the identity every route and service function is given."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Principal:
    id: int
    name: str
    role: str
    experiments: frozenset[int] | None
    """Experiments an annotator is assigned to; None for roles that see every experiment."""

    def may_see(self, experiment_id: int) -> bool:
        return self.experiments is None or experiment_id in self.experiments
