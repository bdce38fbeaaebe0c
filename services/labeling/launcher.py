"""Experiments launched from the service run as Ray jobs (Ray's Job Submission API): the job
is `cbrlhf run` against this service, and the experiment's status follows the job."""

from __future__ import annotations

import shlex
import time

from cbrlhf.labeling import schemas
from cbrlhf.labeling.errors import ServiceError
from cbrlhf.labeling.models import Experiment, utcnow

JOB_STATUS = {"PENDING": "pending", "RUNNING": "running", "SUCCEEDED": "finished",
              "FAILED": "failed", "STOPPED": "failed"}


def command_line(exp: Experiment, launch: schemas.Launch, api_url: str, runs_dir: str) -> str:
    return shlex.join(["cbrlhf", "run", "--api", api_url, "--env", exp.env, "--algorithm",
                       exp.algorithm, "--out", f"{runs_dir}/{exp.name}", *launch.to_args()])


class JobLauncher:
    def __init__(self, address: str):
        self.address = address
        self._client = None
        self._cache: dict[str, tuple[float, str, str | None]] = {}

    @property
    def client(self):
        if self._client is None:
            from ray.job_submission import JobSubmissionClient

            try:
                self._client = JobSubmissionClient(self.address)
            except Exception as exc:  # noqa: BLE001 - unreachable or not a job server
                raise ServiceError(502, f"the Ray job server at {self.address} does not answer "
                                        f"({type(exc).__name__}); is the head's dashboard on?") from None
        return self._client

    def submit(self, exp: Experiment, launch: schemas.Launch, api_url: str, token: str,
               runs_dir: str) -> str:
        entrypoint = command_line(exp, launch, api_url, runs_dir)
        job_id = f"cbrlhf-{exp.id}-{int(time.time())}"
        deadline = time.monotonic() + 60
        while True:
            try:
                return self.client.submit_job(
                    entrypoint=entrypoint, submission_id=job_id,
                    runtime_env={"env_vars": {"CBRLHF_TOKEN": token}},  # not on the command line
                    metadata={"experiment": str(exp.id), "name": exp.name})
            except ServiceError:
                raise
            except Exception as exc:  # noqa: BLE001
                message = str(exc).strip().splitlines()[-1][:300]
                # a head that just started has no job agent yet: Ray says to try again
                if "try again" in message and time.monotonic() < deadline:
                    time.sleep(1.0)
                    continue
                raise ServiceError(502, f"the Ray job server at {self.address} did not take the "
                                        f"job: {message}") from None

    def status(self, job_id: str) -> tuple[str, str | None]:
        """(Ray job status, its message), remembered for 2 s."""
        hit = self._cache.get(job_id)
        if hit is not None and hit[0] > time.monotonic():
            return hit[1], hit[2]
        info = self.client.get_job_info(job_id)
        status = str(getattr(info.status, "value", info.status))
        self._cache[job_id] = (time.monotonic() + 2.0, status, info.message)
        return status, info.message

    def reconcile(self, exp: Experiment) -> bool:
        """Bring the experiment's status in line with its job; True if it changed."""
        if exp.job_id is None or exp.status in ("finished", "failed"):
            return False
        try:
            status, message = self.status(exp.job_id)
        except Exception:  # noqa: BLE001 - the cluster may be away; keep what we know
            return False
        mapped = JOB_STATUS.get(status)
        if mapped is None or mapped == exp.status:
            return False
        if mapped == "running" and exp.status != "pending":
            return False  # the trainer reports running itself
        exp.status = mapped
        if mapped == "failed":
            # text from outside: what the database cannot store is replaced, not a 500
            exp.error = schemas.storable(message or f"the Ray job {exp.job_id} ended {status}")[:4000]
        exp.updated_at = utcnow()
        return True
