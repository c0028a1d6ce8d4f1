"""What the routes share: settings, metrics, the worlds, the learner and the training jobs.

Built by the app's lifespan and handed to each route through the `service_state` dependency.
"""
from dataclasses import dataclass

import anyio
from fastapi import Request

from service.errors import ApiError


@dataclass
class ServiceState:
    settings: object
    metrics: object
    worlds: object  # WorldStore
    learner: object  # Learner, or None when it is unavailable
    learner_error: str | None  # why the learner is unavailable
    jobs: object  # TrainingJobs, or None without a learner
    step_limiter: anyio.CapacityLimiter

    async def in_worker(self, fn, *args):
        """Run blocking work (stepping, scene building, model loading) off the event loop.

        Not cancellable once started: a client that hangs up mid-step cannot leave a world
        half-stepped while its lock is released.
        """
        return await anyio.to_thread.run_sync(fn, *args, limiter=self.step_limiter)

    def require_learner(self):
        if self.learner is None:
            raise ApiError(503, self.learner_error or "the learner is not available", code="learner_unavailable")
        return self.learner


async def service_state(request: Request) -> ServiceState:
    return request.app.state.service
