from __future__ import annotations

import csv
import io
import json
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request, Response, status
from fastapi.responses import StreamingResponse

from cbrlhf.labeling import errors, experiments, identity, reports, schemas
from cbrlhf.labeling.api.deps import Admin, Anyone, IdPath, RoleFirstRoute, SessionDep, SettingsDep, Trainer
from cbrlhf.labeling.launcher import JobLauncher

router = APIRouter(prefix="/experiments", tags=["experiments"], route_class=RoleFirstRoute)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=schemas.ExperimentPublic,
             responses={502: {"description": "The Ray job server did not take the launch."}})
def create_experiment(body: schemas.ExperimentCreate, request: Request, session: SessionDep,
                      settings: SettingsDep, who: Trainer):
    """An experiment; with `launch`, also submitted as a Ray job to the configured cluster
    (its status then follows the job: pending, running, finished or failed with the error).
    The job's token is a trainer's limited to this experiment. A trainer token limited to
    experiments creates none (403)."""
    experiments.may_create(who)
    if body.launch is not None and not settings.ray_address:
        raise errors.ServiceError(422, "this service has no Ray cluster to launch on; start it with "
                                     "CBRLHF_RAY_ADDRESS=http://<head>:8265")
    exp = experiments.create_experiment(session, body)
    if body.launch is not None:
        token = identity.create_account(session, schemas.AccountCreate(
            name=f"job-{exp.id}-{exp.name}"[:100], role="trainer", experiments=[exp.id])).token
        api_url = settings.public_url or str(request.base_url).rstrip("/")
        try:
            exp.job_id = launcher(request).submit(exp, body.launch, api_url, token,
                                                  settings.runs_dir)
            exp.status = "pending"
        except errors.ServiceError as exc:
            exp.status, exp.error = "failed", schemas.storable(exc.message)[:4000]
            session.add(exp)
            session.commit()
            raise
        session.add(exp)
        session.commit()
    return experiments.experiment_public(session, exp)


def launcher(request: Request) -> JobLauncher:
    state = request.app.state
    if getattr(state, "launcher", None) is None:
        state.launcher = JobLauncher(state.settings.ray_address)
    return state.launcher


def _followed(request: Request, session, exp):
    """The experiment with its status brought in line with its Ray job, if it has one."""
    if exp.job_id and request.app.state.settings.ray_address and launcher(request).reconcile(exp):
        session.add(exp)
        session.commit()
    return exp


@router.get("", response_model=list[schemas.ExperimentPublic])
def list_experiments(request: Request, session: SessionDep, who: Anyone):
    return [experiments.experiment_public(session, _followed(request, session, e))
            for e in experiments.list_experiments(session, who)]


@router.get("/{experiment_id}", response_model=schemas.ExperimentPublic)
def get_experiment(experiment_id: IdPath, request: Request, session: SessionDep, who: Anyone):
    exp = experiments.get_experiment(session, experiment_id, who)
    return experiments.experiment_public(session, _followed(request, session, exp))


@router.patch("/{experiment_id}", response_model=schemas.ExperimentPublic)
def update_experiment(experiment_id: IdPath, body: schemas.ExperimentUpdate, session: SessionDep,
                      who: Trainer):
    return experiments.experiment_public(
        session, experiments.update_experiment(session, experiment_id, body, who))


@router.post("/{experiment_id}/assignments", status_code=status.HTTP_204_NO_CONTENT)
def assign_annotator(experiment_id: IdPath, body: schemas.Assign, request: Request,
                     session: SessionDep, _: Admin):
    experiments.assign(session, experiment_id, body.account_id)
    request.app.state.principals.clear()
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post("/{experiment_id}/metrics", response_model=schemas.Status)
def post_metrics(experiment_id: IdPath, body: schemas.MetricBatch, session: SessionDep,
                 who: Trainer):
    experiments.check_scope(who, experiment_id)
    n = reports.post_metrics(session, experiment_id, body)
    return schemas.Status(status=f"stored {n} metric value(s)")


@router.get("/{experiment_id}/metrics", response_model=list[schemas.MetricPublic])
def get_metrics(experiment_id: IdPath, session: SessionDep, who: Trainer,
                since_iteration: Annotated[int, Query(ge=-1, le=2**31)] = -1,
                name: Annotated[list[str] | None, Query(max_length=100)] = None):
    experiments.check_scope(who, experiment_id)
    return reports.get_metrics(session, experiment_id, since_iteration, name)


@router.get("/{experiment_id}/agreement", response_model=schemas.Agreement)
def get_agreement(experiment_id: IdPath, session: SessionDep, who: Trainer):
    experiments.check_scope(who, experiment_id)
    return reports.agreement(session, experiment_id)


@router.get("/{experiment_id}/gold-scores", response_model=list[schemas.AnnotatorScore])
def get_gold_scores(experiment_id: IdPath, session: SessionDep, who: Trainer):
    """Each annotator's accuracy per question on the gold pairs mixed into its stream."""
    experiments.check_scope(who, experiment_id)
    return reports.gold_scores(session, experiment_id)


@router.get("/{experiment_id}/labels/export",
            responses={200: {"content": {"text/csv": {}, "application/x-ndjson": {}}}})
def export_labels(experiment_id: IdPath, session: SessionDep, who: Trainer,
                  format: Literal["csv", "jsonl"] = "csv"):
    """All labels of the experiment with provenance, as CSV or JSON Lines."""
    experiments.check_scope(who, experiment_id)
    rows = reports.export_rows(session, experiment_id)
    first = next(rows, None)  # raises 404 before the response starts

    def lines():
        if format == "jsonl":
            for row in ([first] if first else []):
                yield json.dumps(row) + "\n"
            for row in rows:
                yield json.dumps(row) + "\n"
            return
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=reports.EXPORT_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for row in ([first] if first else []):
            writer.writerow(reports.csv_safe(row))
        for row in rows:
            writer.writerow(reports.csv_safe(row))
            if buf.tell() > 1 << 16:
                yield buf.getvalue()
                buf.seek(0)
                buf.truncate()
        yield buf.getvalue()

    media = "application/x-ndjson" if format == "jsonl" else "text/csv"
    name = f"experiment-{experiment_id}-labels.{format}"
    return StreamingResponse(lines(), media_type=media,
                             headers={"Content-Disposition": f'attachment; filename="{name}"'})
