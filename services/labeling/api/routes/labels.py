from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, status
from fastapi.responses import JSONResponse

from cbrlhf.labeling import experiments, labels, schemas
from cbrlhf.labeling.api.deps import (
    Anyone,
    IdPath,
    IdQuery,
    Labeller,
    RoleFirstRoute,
    SessionDep,
    Trainer,
    body_schema,
    json_body,
)

router = APIRouter(prefix="/labels", tags=["labels"], route_class=RoleFirstRoute)


# The body is read and validated here in one pass rather than declared as a parameter:
# the hottest route of the service, and FastAPI's generic body handling was a tenth of it.
@router.post("", response_model=schemas.LabelPublic, status_code=status.HTTP_201_CREATED,
             responses={200: {"model": schemas.LabelPublic,
                              "description": "A retry of a stored submission: nothing created."},
                        409: {"description": "Conflicts with a stored label or another lease."}},
             openapi_extra=body_schema(schemas.LabelCreate))
async def submit_label(request: Request, who: Labeller):
    """Answer a query. Committed before the answer is sent; safe to retry with the same
    `submission_id`."""
    body = json_body(schemas.LabelCreate, await request.body())
    label, created = await request.app.state.label_writer.submit(who, body)
    content = label if isinstance(label, dict) else label.model_dump(mode="json")
    return JSONResponse(content, status.HTTP_201_CREATED if created else status.HTTP_200_OK)


@router.get("", response_model=schemas.LabelPage)
def labels_since(session: SessionDep, who: Trainer, experiment: IdQuery,
                 since: Annotated[int, Query(ge=0, le=2**62)] = 0,
                 limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
                 include_gold: bool = False):
    """Labels of an experiment after the cursor `since`, in the order they were committed."""
    experiments.get_experiment(session, experiment, who)
    rows = labels.labels_since(session, experiment, since, limit, include_gold)
    cursor = rows[-1].seq if rows else since
    return schemas.LabelPage(labels=labels.label_views(session, rows), cursor=cursor)


@router.get("/{label_id}", response_model=schemas.LabelPublic)
def get_label(label_id: IdPath, session: SessionDep, who: Anyone):
    """A label; annotators and oracles may read only their own, and a token limited to
    experiments only those of its experiments."""
    return labels.label_views(session, [labels.get_label(session, label_id, who)])[0]
