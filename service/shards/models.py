"""The ingress's handle on the learner, in the place of one process's `service.learning.Learner` (the
same learner routes use it): the model registry in the data directory, where activation is a
compare-and-set; retraining as a Ray task off the shards; every promoted or activated version
pushed to every shard (the supervisor's `sync_models`); the buffer's summary.
"""
import logging
import os
import threading
from pathlib import Path

import ray
from ray.exceptions import RayError, RayTaskError
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from service.learning import ModelUnusable
from service.threads import limit_blas_threads, set_torch_threads

log = logging.getLogger("hybrid_impulse.service")


def retrain_task(models_dir, buffer_location, max_cases, seed, threads):
    """learner.retrain.retrain on the registry and buffer, in a Ray worker process of its own; its
    result notes where it ran."""
    limit_blas_threads(threads)
    set_torch_threads(threads)
    from learner.buffer_location import open_buffer
    from learner.registry import ModelRegistry
    from learner.retrain import retrain

    buffer = open_buffer(buffer_location, max_cases)
    try:
        result = retrain(ModelRegistry(Path(models_dir)), buffer, seed=seed)
    finally:
        buffer.close()
    result["metrics"] = {**(result.get("metrics") or {}),
                         "ray_task": {"pid": os.getpid(), "node_id": ray.get_runtime_context().get_node_id()}}
    return result


class ShardedLearner:
    def __init__(self, settings, task=retrain_task):
        """`task(models_dir, buffer_location, max_cases, seed, threads)`: the retraining, run as a
        Ray task (tests give a quick one)."""
        from learner.registry import ModelRegistry

        self.settings = settings
        self.registry = ModelRegistry(settings.models_dir)
        self.registry.clean_staging()
        self.registry.ensure_default()
        self.supervisor = None  # set once the shards run
        self._task = ray.remote(task)
        self._running = None
        self._files = {}
        self._buffer = None
        self._buffer_lock = threading.Lock()
        self.model_version = self.registry.active_version()
        self.model_error = None

    # ------------------------------------------------------------------ versions

    def active_version(self):
        self.model_version = self.registry.active_version()
        return self.model_version

    def files_of(self, version):
        if version not in self._files:  # versions never change: read once
            self._files[version] = self.registry.files_of(version)
        return self._files[version]

    def versions(self):
        return self.registry.versions(), self.registry.active_version()

    def activate(self, version):
        """Make `version` active (KeyError, ModelUnusable as one process) and push it to every shard."""
        if version not in {v["version"] for v in self.registry.versions()}:
            raise KeyError(version)
        try:
            self.registry.activate(version)
        except ValueError as exc:  # learner.registry.UnusableModel
            raise ModelUnusable(str(exc)) from None
        self._push()
        return version

    def _push(self):
        if self.supervisor is not None and not self.supervisor.sync_models():
            log.warning("not every shard took model %s yet; the supervisor keeps pushing it", self.model_version)

    # ------------------------------------------------------------------ retraining

    def train(self, seed, progress=None):
        """Retrain as a Ray task on this node (the registry's), blocking; a promoted model is pushed."""
        if progress is not None:
            progress(0.0, "retraining (a Ray task)")
        s = self.settings
        here = ray.get_runtime_context().get_node_id()
        ref = self._task.options(num_cpus=1, max_retries=0,
                                 scheduling_strategy=NodeAffinitySchedulingStrategy(here, soft=False)).remote(
            str(s.models_dir), s.buffer_location, s.buffer_max_cases, seed, s.torch_threads)
        self._running = ref
        try:
            result = ray.get(ref)
        except RayTaskError as exc:
            raise RuntimeError(str(exc.cause if exc.cause is not None else exc)) from None
        finally:
            self._running = None
        if result.get("state") == "succeeded":
            self.active_version()
            self._push()
        try:
            self.registry.prune_rejected(s.max_rejected_models)
        except OSError as exc:
            log.warning("could not prune rejected models: %s", exc)
        return result

    def stop(self):
        if self._running is not None:
            try:
                ray.cancel(self._running, force=True)
            except RayError:
                pass

    # ------------------------------------------------------------------ the buffer

    def buffer_budget(self):
        from learner.case_budget import DEFAULT_PER_SECOND

        per_second = self.settings.buffer_cases_per_second
        return DEFAULT_PER_SECOND if per_second is None else per_second

    def _opened_buffer(self):
        from learner.buffer_location import open_buffer

        with self._buffer_lock:
            if self._buffer is None:
                self._buffer = open_buffer(self.settings.buffer_location, self.settings.buffer_max_cases)
            return self._buffer

    @property
    def buffer(self):
        return self._opened_buffer()

    def buffer_summary(self):
        from learner.case_budget import POLICY

        summary = self._opened_buffer().summary()
        summary["cases_per_second"] = self.buffer_budget()
        summary["policy"] = POLICY
        return summary

    def close(self):
        self.stop()
        if self._buffer is not None:
            self._buffer.close()
