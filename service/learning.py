"""The service's handle on the learner: model registry, deferral buffer, active model, solvers.

Everything here calls the learner's public API (learner.registry, learner.buffer, learner.factory,
learner.retrain); the service itself trains nothing and solves nothing.
"""
import ctypes
import logging
import multiprocessing
import signal
import threading
from pathlib import Path

from service.threads import limit_blas_threads, set_torch_threads

log = logging.getLogger("hybrid_impulse.service")

# The service flushes a hybrid world's deferred cases every this many steps and at the end of a
# step request, between steps (service.routes.worlds): acknowledged cases are durable, and a
# failed write (which the solver reports only at flush) never interrupts a step half way.
FLUSH_STEPS = 60


class LearnerUnavailable(RuntimeError):
    """The learner package (or part of it) is not installed: only analytic worlds are served."""


class ModelUnusable(Exception):
    """The version asked for cannot be loaded (its files are damaged); nothing was changed."""


class Learner:
    """The registry and buffer under the data directory, and the model new worlds get."""

    def __init__(self, registry, buffer, make_solver, train, keep_rejected=None, cases_per_second=None):
        self.registry = registry
        self.buffer = buffer
        self._make_solver = make_solver
        self._train = train  # train(seed, progress) -> retrain's result dict
        self._keep_rejected = keep_rejected  # rejected challengers kept on disk (None: all)
        self.cases_per_second = cases_per_second  # each hybrid world's buffer budget (None: the learner's)
        self._lock = threading.Lock()
        self.model = None
        self.model_version = None
        self.model_error = None  # why the active version is not loaded (readiness says it)
        self.reload_model()

    def reload_model(self):
        """Load the registry's active model; worlds created from now on use it. An active version
        that cannot be loaded leaves no model (hybrid worlds defer everything) and says why."""
        with self._lock:
            version = self.registry.active_version()
            try:
                model = self.registry.load(version) if version is not None else None
                error = None
            except ValueError as exc:  # learner.registry.UnusableModel
                log.warning("serving without a learned model: %s", exc)
                model, error = None, f"the active {exc}"
            self.model, self.model_version = model, version if model is not None else None
            self.model_error = error
        return self.model_version

    def use_version(self, version, files=None):
        """A shard: new worlds get model `version` (the ingress pushes the one it activated),
        installed from `files` (ModelRegistry.files_of) first where this registry lacks it.
        KeyError for a version it neither has nor is given, ModelUnusable if it cannot be loaded."""
        if files is not None:
            self.registry.install(version, files)
        with self._lock:
            try:
                model = self.registry.load(version)
            except ValueError as exc:  # learner.registry.UnusableModel
                raise ModelUnusable(str(exc)) from None
            self.model, self.model_version, self.model_error = model, version, None
        return version

    def model_for_k(self, method, k):
        """The registered model of `method` with K = k (the active one if it qualifies), or None."""
        version = self.registry.version_for_k(method, k)
        return self.registry.load(version) if version is not None else None

    def make_solver(self, kind, scene, scene_label, model=None):
        """A solver for a new world: `model`, or else the active model (or this method's own)."""
        if model is None:
            model = self.model
            if model is not None and getattr(model, "method", scene.method) != scene.method:
                # The active model learned from another method: use this method's own, if any
                # (a soft-step world gets the soft-step model; none means `method_mismatch`).
                model = self.registry.load_for_method(scene.method) or model
        return self._solver(kind, scene, scene_label, model)

    def solver_of_version(self, kind, scene, scene_label, version):
        """A solver for a world restored from a snapshot: with model `version` exactly, or none
        (None, as the original had); KeyError if the registry has no such version."""
        model = None
        if version is not None:
            if version not in {v["version"] for v in self.registry.versions()}:
                raise KeyError(version)
            model = self.registry.load(version)
        return self._solver(kind, scene, scene_label, model)

    def _solver(self, kind, scene, scene_label, model):
        options = {}
        if kind == "hybrid" and self.cases_per_second is not None:
            options["cases_per_second"] = self.cases_per_second
        return self._make_solver(kind, scene, model=model, buffer=self.buffer, scene_label=scene_label, **options)

    def versions(self):
        return self.registry.versions(), self.registry.active_version()

    def activate(self, version):
        """Make `version` active and load it; KeyError if the registry has no such version,
        ModelUnusable (and the active version unchanged) if it cannot be loaded."""
        known = {v["version"] for v in self.registry.versions()}
        if version not in known:  # checked here too, so no name reaches the registry's paths unvetted
            raise KeyError(version)
        try:
            self.registry.activate(version)
        except ValueError as exc:  # learner.registry.UnusableModel
            raise ModelUnusable(str(exc)) from None
        self.reload_model()
        return version

    def train(self, seed, progress=None):
        """Retrain (blocking); `progress(fraction, message)` hears how far it got."""
        result = self._train(seed, progress)
        if result.get("state") == "succeeded":
            self.reload_model()
        prune = getattr(self.registry, "prune_rejected", None)
        if prune is not None and self._keep_rejected is not None:
            try:
                prune(self._keep_rejected)
            except OSError as exc:  # a full or read-only disk: the job's result stands
                log.warning("could not prune rejected models: %s", exc)
        return result

    def buffer_budget(self):
        """Each hybrid world's buffer budget, cases per simulated second."""
        from learner.case_budget import DEFAULT_PER_SECOND

        return DEFAULT_PER_SECOND if self.cases_per_second is None else self.cases_per_second

    def buffer_summary(self):
        from learner.case_budget import POLICY

        summary = self.buffer.summary()
        summary["cases_per_second"] = self.buffer_budget()
        summary["policy"] = POLICY
        return summary

    def close(self):
        stop = getattr(self._train, "stop", None)
        if stop is not None:
            stop()  # a fit still running ends with the server
        self.buffer.close()


def open_learner(settings):
    """The learner on `settings.data_dir`: install the shipped model on first start, load the active one."""
    try:  # the learner is optional: without it the service serves analytic worlds
        from learner.buffer_location import open_buffer
        from learner.registry import ModelRegistry
        from learner.factory import make_solver
        import learner.retrain  # noqa: F401  (fail now, not at the first training request)
    except ImportError as exc:
        raise LearnerUnavailable(f"the learner is not installed ({exc})") from exc
    try:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        registry = ModelRegistry(settings.models_dir)
        registry.clean_staging()  # staging left by a process killed mid-write (none runs yet)
        registry.ensure_default()
        buffer = open_buffer(settings.buffer_location, settings.buffer_max_cases)
    except ImportError as exc:  # a --buffer-url without psycopg installed
        raise LearnerUnavailable(f"the PostgreSQL buffer needs psycopg ({exc}): pip install 'psycopg[binary]'") \
            from None
    except OSError as exc:  # includes learner.buffer.BufferUnavailable
        if settings.buffer_url is not None:
            raise LearnerUnavailable(str(exc)) from None
        raise LearnerUnavailable(f"the data directory {settings.data_dir} cannot hold the learner's files: {exc}") \
            from None
    return Learner(registry, buffer, make_solver, ChildProcessTraining(settings),
                   keep_rejected=settings.max_rejected_models, cases_per_second=settings.buffer_cases_per_second)


# ---------------------------------------------------------------- retraining in a child process


class ChildProcessTraining:
    """`train(seed)`: learner.retrain.retrain in a fresh process on the same data directory.

    A process of its own keeps the fit from holding the stepping threads' GIL, and lets the
    server end it (`stop`) when it shuts down; the registry's atomic writes mean a process
    ended mid-fit leaves the active model as it was.
    """

    def __init__(self, settings):
        self.settings = settings
        self._process = None

    def __call__(self, seed, progress=None):
        context = multiprocessing.get_context("spawn")  # no forked copies of the server's threads and locks
        receive, send = context.Pipe(duplex=False)
        s = self.settings
        process = context.Process(target=_retrain_child, name="retrain",
                                  args=(send, str(s.models_dir), s.buffer_location, s.buffer_max_cases,
                                        seed, s.torch_threads))
        process.start()
        send.close()
        self._process = process
        try:
            while True:
                outcome, value = receive.recv()
                if outcome != "progress":
                    break
                if progress is not None:
                    progress(*value)
        except EOFError:
            process.join()
            raise RuntimeError(f"the training process ended without a result (exit code {process.exitcode})") from None
        finally:
            receive.close()
            self._process = None
        process.join()
        if outcome != "ok":
            raise RuntimeError(value)
        return value

    def stop(self):
        process = self._process
        if process is not None and process.is_alive():
            process.terminate()


def _retrain_child(send, models_dir, buffer_location, max_cases, seed, threads):
    _die_with_parent()
    try:
        limit_blas_threads(threads)
        set_torch_threads(threads)
        # Only now: BLAS reads its thread count when NumPy (imported by the learner) loads.
        from learner.buffer_location import open_buffer
        from learner.registry import ModelRegistry
        from learner.retrain import retrain

        buffer = open_buffer(buffer_location, max_cases)
        try:
            def progress(fraction, message):
                send.send(("progress", (float(fraction), str(message))))

            result = retrain(ModelRegistry(Path(models_dir)), buffer, seed=seed, progress=progress)
        finally:
            buffer.close()
        send.send(("ok", result))
    except Exception as exc:  # reported to the job, which fails; nothing was activated
        send.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        send.close()


def _die_with_parent():
    """If the server is killed, the training process goes too (Linux), rather than activating a
    model for a service that no longer knows about the job."""
    try:
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass
