"""Whether a label is accepted: one pure rule, read by both ways a label is stored -- the ORM
reference path (`labels.submit_label`) and the group-commit fast path (`label_writer`) -- so
that a refusal added here holds on both."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class LeaseView:
    """An active lease on the query: whose, and whether it has not yet expired."""

    annotator_id: int
    live: bool


def label_refusal(*, query_id: int, status: str, gold: bool, labels_done: int,
                  labels_wanted: int, annotator_id: int,
                  leases: Sequence[LeaseView]) -> str | None:
    """Why `annotator_id`'s label for this query cannot be accepted now (the 409's message),
    or None. `leases` are the query's active leases, newest first. A gold query takes a label
    from everyone; otherwise the caller needs a live lease of their own, or room left after
    the labels stored and the live leases of others."""
    if status == "cancelled":
        return f"query {query_id} was withdrawn by its trainer"
    if status == "complete":
        return f"query {query_id} already has the {labels_wanted} label(s) it asked for"
    if gold:
        return None
    mine = next((lease for lease in leases if lease.annotator_id == annotator_id), None)
    if mine is not None and mine.live:
        return None
    others = sum(1 for lease in leases if lease.annotator_id != annotator_id and lease.live)
    if labels_done + others >= labels_wanted:
        why = "your lease expired and " if mine is not None else ""
        return (f"query {query_id} is leased to another annotator ({why}it has no room for "
                f"another label)")
    return None
