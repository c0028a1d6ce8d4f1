"""Training jobs: one at a time, run by a background worker, their states kept for the API
(docs/DESIGN.md, the service)."""
import logging
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from typing import get_args

from pydantic_core import to_jsonable_python

from service.errors import ApiError
from service.schemas import Job, JobState

log = logging.getLogger("hybrid_impulse.service")

FINISHED = ("succeeded", "rejected", "superseded", "failed")


class JobAlreadyRunning(ApiError):
    def __init__(self, job_id):
        super().__init__(409, f"training job {job_id} is still running; GET /v1/learner/jobs/{job_id}",
                         code="job_running")
        self.job_id = job_id


class TrainingJobs:
    def __init__(self, train, max_jobs=100):
        self._train = train  # train(seed, progress) -> {"state", "metrics", "model_version"}
        self.max_jobs = max_jobs
        self._jobs = {}  # in submission order
        self._lock = threading.Lock()
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="training")

    def submit(self, seed):
        """Queue a job; JobAlreadyRunning if one is queued or running."""
        with self._lock:
            for job in self._jobs.values():
                if job.state in ("queued", "running"):
                    raise JobAlreadyRunning(job.job_id)
            finished = [j.job_id for j in self._jobs.values() if j.state in FINISHED]
            for job_id in finished[:max(0, len(finished) - self.max_jobs + 1)]:  # room for the new one
                del self._jobs[job_id]
            job = Job(job_id=uuid.uuid4().hex, state="queued", seed=seed, created=time.time())
            self._jobs[job.job_id] = job
        self._worker.submit(self._run, job)
        return job

    def _run(self, job):
        job.state, job.started = "running", time.time()

        def progress(fraction, message):
            job.progress, job.stage = fraction, message

        try:
            result = self._train(job.seed, progress)
            state = result.get("state")
            if state not in ("succeeded", "rejected", "superseded"):
                raise RuntimeError(f"retrain returned state {state!r}")
            # Metrics as JSON can carry them: non-finite floats become null, numpy scalars numbers.
            job.metrics = to_jsonable_python(result.get("metrics") or {}, inf_nan_mode="null",
                                             fallback=lambda v: v.item() if hasattr(v, "item") else str(v))
            job.model_version = result.get("model_version")
            job.progress, job.stage, job.state = 1.0, None, state
        except Exception as exc:  # the job fails; the service and its model carry on
            log.exception("training job %s failed", job.job_id)
            job.error, job.state = f"{type(exc).__name__}: {exc}", "failed"
        finally:
            job.finished = time.time()

    def get(self, job_id):
        with self._lock:
            return self._jobs.get(job_id)

    def jobs(self):
        with self._lock:
            return list(self._jobs.values())

    def counts_by_state(self):
        counts = dict.fromkeys(get_args(JobState), 0)
        for job in self.jobs():
            counts[job.state] += 1
        return counts

    def shutdown(self):
        self._worker.shutdown(wait=False, cancel_futures=True)
