from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response, status

from cbrlhf.labeling import errors, experiments, models, query_queue, schemas
from cbrlhf.labeling.api.deps import (
    IdPath,
    IdQuery,
    Insider,
    Labeller,
    RoleFirstRoute,
    SessionDep,
    SettingsDep,
    Trainer,
)
from cbrlhf.labeling.core.security import sign_clip

router = APIRouter(prefix="/queries", tags=["queries"], route_class=RoleFirstRoute)
RETRY_AFTER_S = 2.0


@router.post("", response_model=list[schemas.QueryPublic], status_code=status.HTTP_201_CREATED)
def create_queries(body: schemas.QueryBatch, session: SessionDep, who: Trainer):
    """Trajectory pairs to label. Idempotent by (experiment, pair_key)."""
    return [row for row, _created in query_queue.create_queries(session, body, who)]


@router.get("", response_model=list[schemas.QueryPublic])
def list_queries(session: SessionDep, who: Insider, experiment: IdQuery,
                 iteration: Annotated[int | None, Query(ge=0, le=2**31)] = None,
                 status: Literal["pending", "complete", "cancelled"] | None = None):
    experiments.get_experiment(session, experiment, who)
    return query_queue.list_queries(session, experiment, iteration, status)


@router.post("/cancel", response_model=schemas.Cancelled)
def cancel_queries(body: schemas.QueryCancel, session: SessionDep, who: Trainer):
    """Withdraw pending queries (a trainer that stopped waiting for them); with
    `keep_leased`, not those someone is labelling now; with `keep_started`, not those with an
    answer in either. Answered with every one of them that is withdrawn, now or before. A token
    limited to experiments withdraws only queries of its own experiments."""
    ids = query_queue.cancel_queries(session, body.query_ids, body.keep_leased, body.keep_started,
                                     who)
    return schemas.Cancelled(status=f"{len(ids)} query(ies) withdrawn", cancelled=ids)


def _leased_views(session, settings, who, leased: list) -> list[schemas.LeasedQuery]:
    """What a labeller is handed with each of its leases: signed clip URLs, and for oracle and
    admin tokens the ground truth and the batch means the relative teachers read."""
    views, batches = [], {}
    for query, lease in leased:
        exp = session.get(models.Experiment, query.experiment_id)
        t0 = session.get(models.TrajectoryRecord, query.traj0_id)
        t1 = session.get(models.TrajectoryRecord, query.traj1_id)
        clips = []
        for t in (t0, t1):
            url = None
            if t.clip_file is not None:
                expires, sig = sign_clip(settings.signing_key, t.id, settings.clip_url_ttl_s)
                url = f"/api/v1/clips/{t.id}?expires={expires}&sig={sig}"
            clips.append(schemas.Clip(trajectory_id=t.id, url=url, length=t.length))
        truth = batch_truth = None
        if who.role in ("oracle", "admin"):
            truth = [schemas.GroundTruth(reward_return=t.reward_return, cost_return=t.cost_return,
                                         rewards=t.rewards, costs=t.costs) for t in (t0, t1)]
            key = (query.experiment_id, query.iteration)
            if key not in batches:
                batches[key] = query_queue.batch_returns(session, *key)
            batch_truth = schemas.BatchTruth(mean_reward_return=batches[key].reward,
                                             mean_cost_return=batches[key].cost)
        views.append(schemas.LeasedQuery(
            query_id=query.id, experiment_id=query.experiment_id, iteration=query.iteration,
            pair_key=query.pair_key, lease_expires_at=lease.expires_at,
            lease_ttl_s=settings.lease_ttl_s, description=exp.description, clips=clips,
            ground_truth=truth, batch_truth=batch_truth))
    # End the read transaction only now: a rollback expires the objects, and reading them
    # again would open a new transaction (and, on SQLite, take the writer lock) that stays
    # open until the session is closed after the answer.
    session.rollback()
    return views


@router.get("/next", response_model=schemas.NextQuery)
def next_query(session: SessionDep, settings: SettingsDep, who: Labeller,
               experiment: Annotated[int | None, Query(ge=0, le=2**62)] = None):
    """Lease the next query to label (renewing this caller's own live lease first). When nothing
    is pending, `query` is null: ask again after `retry_after_s`."""
    query, lease = query_queue.next_query(session, who, experiment, settings.lease_ttl_s)
    remaining = query_queue.iteration_remaining(session, who, experiment)
    if query is None:
        session.rollback()
        return schemas.NextQuery(query=None, iteration_remaining=remaining,
                                 retry_after_s=RETRY_AFTER_S)
    [leased] = _leased_views(session, settings, who, [(query, lease)])
    return schemas.NextQuery(query=leased, iteration_remaining=remaining, retry_after_s=0.0)


@router.post("/lease", response_model=schemas.LeasedQueries)
def lease_queries(body: schemas.LeaseRequest, session: SessionDep, settings: SettingsDep,
                  who: Labeller):
    """Lease up to `count` queries at once (a program labelling many, such as the synthetic
    oracle): this caller's own live leases first (renewed), then the oldest pending ones, as
    `GET /queries/next` would hand them out one by one. When nothing is pending, `queries` is
    empty: ask again after `retry_after_s`."""
    leased = query_queue.lease_queries(session, who, body.experiment, settings.lease_ttl_s,
                                       body.count)
    remaining = query_queue.iteration_remaining(session, who, body.experiment)
    views = _leased_views(session, settings, who, leased)
    return schemas.LeasedQueries(queries=views, iteration_remaining=remaining,
                                 retry_after_s=0.0 if views else RETRY_AFTER_S)


@router.delete("/{query_id}/lease", status_code=status.HTTP_204_NO_CONTENT)
def release_lease(query_id: IdPath, session: SessionDep, who: Labeller):
    """Give a leased query back without labelling it."""
    if not query_queue.release_lease(session, who, query_id):
        raise errors.ServiceError(404, f"you hold no lease on query {query_id}")
    return Response(status_code=status.HTTP_204_NO_CONTENT)
