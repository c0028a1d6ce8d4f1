"""Test doubles for the learner's public API, so the service's tests do not depend on a trained model.

They follow the contract in the service brief (ModelRegistry, DeferralBuffer, make_solver,
retrain) closely enough to exercise every route; the physics stays real: the double solver is
the engine's own Box2D-Lite solver, reporting every arbiter as deferred.
"""
import threading
import time

from engine.solvers.box2d_lite import Box2DLiteSolver
from service.learning import Learner


class MemoryRegistry:
    def __init__(self, versions=("m1",), active="m1"):
        self._versions = {v: {"version": v, "created": 0.0, "method": "box2d-lite", "k_iterations": 8, "metrics": {}}
                          for v in versions}
        self._active = active

    def versions(self):
        return list(self._versions.values())

    def active_version(self):
        return self._active

    def load(self, version=None):
        version = version or self._active
        return None if version is None else {"model": version}

    def version_for_k(self, method, k):
        matching = [v for v, info in self._versions.items() if info["method"] == method and info["k_iterations"] == k]
        return (self._active if self._active in matching else matching[-1]) if matching else None

    def activate(self, version):
        if version not in self._versions:
            raise KeyError(version)
        self._active = version

    def register(self, version):
        self._versions[version] = {"version": version, "created": time.time(), "method": "box2d-lite",
                                   "k_iterations": 8, "metrics": {"prediction_rate": 0.5}}


class MemoryBuffer:
    def __init__(self):
        self.cases = []
        self._lock = threading.Lock()
        self.closed = False

    def append(self, cases):
        with self._lock:
            self.cases.extend(cases)
            return len(cases)

    def size(self):
        return len(self.cases)

    def summary(self):
        by_reason, by_scene = {}, {}
        for case in self.cases:
            by_reason[case["reason"]] = by_reason.get(case["reason"], 0) + 1
            by_scene[case["scene"]] = by_scene.get(case["scene"], 0) + 1
        return {"size": len(self.cases), "by_reason": by_reason, "by_scene": by_scene}

    def close(self):
        self.closed = True


class DeferringSolver:
    """The analytic solve, with the hybrid's statistics: every arbiter deferred as `reason`,
    its cases written to the buffer every `flush_steps` steps or on `flush()`."""

    def __init__(self, model, buffer, scene_label, reason, flush_steps):
        self.model_version = model["model"] if model else None
        self._analytic = Box2DLiteSolver()
        self._buffer, self._label, self._reason = buffer, scene_label, reason
        self._flush_steps, self._pending, self._steps = flush_steps, [], 0

    def flush(self):
        if self._pending and self._buffer is not None:
            self._buffer.append(self._pending)
        self._pending, self._steps = [], 0

    def reset(self, world):
        self.flush()

    def solve(self, world):
        self._analytic.solve(world)
        n = len(world.arbiters.count)
        self._pending += [{"scene": self._label, "reason": self._reason, "step": world.step_count}] * n
        self._steps += 1
        if self._steps >= self._flush_steps:
            self.flush()
        return {"arbiters": n, "contacts": world.contact_count, "learned": 0, "deferred": n,
                "deferral_reasons": {self._reason: n} if n else {}}


def make_solver(kind, scene, model=None, buffer=None, scene_label=None, flush_steps=1):
    if kind == "analytic":
        return None
    return DeferringSolver(model, buffer, scene_label, "no_model" if model is None else "uncertain", flush_steps)


class ControlledTraining:
    """retrain's double: blocks until `release()`, then registers and activates `m2` (or fails)."""

    def __init__(self, registry, outcome="succeeded"):
        self.registry = registry
        self.outcome = outcome
        self.started = threading.Event()
        self._release = threading.Event()

    def release(self):
        self._release.set()

    def __call__(self, seed, progress=None):
        progress(0.5, "halfway")
        self.started.set()
        self._release.wait(10)
        if self.outcome == "failed":
            raise RuntimeError("training diverged")
        if self.outcome == "succeeded":
            self.registry.register("m2")
            self.registry.activate("m2")
        return {"state": self.outcome, "metrics": {"prediction_rate": 0.5, "loss": float("nan")},
                "model_version": "m2"}


def double_learner(registry=None, training=None):
    registry = registry or MemoryRegistry()
    training = training or ControlledTraining(registry)
    return Learner(registry, MemoryBuffer(), make_solver, training)
