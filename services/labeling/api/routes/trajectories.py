from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, File, Query, Request, Response, UploadFile, status
from fastapi.responses import FileResponse

from cbrlhf.labeling import errors, experiments, models, schemas
from cbrlhf.labeling.api.deps import (
    Anyone,
    IdPath,
    RoleFirstRoute,
    SessionDep,
    SettingsDep,
    Trainer,
    optional_principal,
)
from cbrlhf.labeling.clips import clip_path, store_clip
from cbrlhf.labeling.core.security import verify_clip
from cbrlhf.labeling.errors import ServiceError
from cbrlhf.labeling.principal import Principal

router = APIRouter(tags=["trajectories and clips"], route_class=RoleFirstRoute)
PRIVATE_ROLES = ("admin", "trainer", "oracle")


@router.post("/trajectories", response_model=schemas.TrajectoryPrivate,
             status_code=status.HTTP_201_CREATED,
             responses={200: {"model": schemas.TrajectoryPrivate,
                              "description": "Already registered with this content."}})
def register_trajectory(body: schemas.TrajectoryCreate, session: SessionDep, response: Response,
                        who: Trainer):
    rec, created = experiments.register_trajectory(session, body, who)
    if not created:
        response.status_code = status.HTTP_200_OK
    return experiments.trajectory_view(rec, private=True)


@router.post("/trajectories/batch", response_model=list[schemas.TrajectoryPrivate],
             status_code=status.HTTP_201_CREATED)
def register_trajectories(body: schemas.TrajectoryBatch, session: SessionDep, who: Trainer):
    """Several trajectories in one request and one transaction (a feedback round's), each as
    `POST /trajectories` would register it: idempotent by (experiment, key), all or none."""
    rows = experiments.register_trajectories(session, body.trajectories, who)
    return [experiments.trajectory_view(rec, private=True) for rec, _created in rows]


@router.get("/trajectories/{trajectory_id}",
            response_model=schemas.TrajectoryPrivate | schemas.TrajectoryPublic)
def get_trajectory(trajectory_id: IdPath, session: SessionDep, who: Anyone):
    """Ground truth (returns, per-step values, seed) only for admin, trainer and oracle."""
    rec = experiments.get_trajectory(session, trajectory_id, who)
    return experiments.trajectory_view(rec, private=who.role in PRIVATE_ROLES)


@router.put("/trajectories/{trajectory_id}/clip", response_model=schemas.TrajectoryPrivate)
def upload_clip(trajectory_id: IdPath, request: Request, session: SessionDep, settings: SettingsDep,
                who: Trainer, file: Annotated[UploadFile, File(description="MP4 or WebM")]):
    """Upload (or replace) the clip of a trajectory, so rollout workers need no shared disk."""
    # (the body's size was checked before it was read: services/labeling/limits.py)
    rec = experiments.get_trajectory(session, trajectory_id, who)
    rel, media, size = store_clip(settings.clip_dir, rec.experiment_id, rec.id, file.file,
                                  settings.max_clip_bytes)
    rec.clip_file, rec.clip_type, rec.clip_bytes = rel, media, size
    session.add(rec)
    session.commit()
    return experiments.trajectory_view(rec, private=True)


@router.get("/clips/{trajectory_id}", response_class=FileResponse,
            responses={200: {"content": {"video/mp4": {}, "video/webm": {}}},
                       206: {"description": "Partial content (a Range request)."}})
def get_clip(trajectory_id: IdPath, session: SessionDep, settings: SettingsDep,
             who: Annotated[Principal | None, Depends(optional_principal)],
             expires: Annotated[int | None, Query(
                 ge=0, le=2**62, description="When the signature expires (Unix seconds).")] = None,
             sig: str | None = None):
    """The clip, with HTTP range requests. Authorised by a bearer token or by the signature in
    the URL that `GET /queries/next` hands out (browsers send no header with <video src>)."""
    rec = session.get(models.TrajectoryRecord, trajectory_id)
    signed = expires is not None and sig is not None and verify_clip(
        settings.signing_key, trajectory_id, expires, sig)
    if not signed:
        if who is None:
            raise ServiceError(401, "this needs `Authorization: Bearer <token>` or a signed clip "
                                    "URL from GET /api/v1/queries/next (it may have expired)")
        if rec is None or not who.may_see(rec.experiment_id):
            raise errors.not_found(f"clip {trajectory_id}")
    if rec is None:
        raise errors.not_found(f"clip {trajectory_id}")
    if rec.clip_file is None:
        raise ServiceError(404, f"trajectory {trajectory_id} has no clip yet")
    path = clip_path(settings.clip_dir, rec.clip_file)
    session.rollback()
    return FileResponse(path, media_type=rec.clip_type or "video/mp4",
                        headers={"Cache-Control": f"private, max-age={int(settings.clip_url_ttl_s)}"})


