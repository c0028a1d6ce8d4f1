"""Prometheus metrics for GET /metrics, kept in a registry of the app's own (prometheus-client).

Labels are only ever bounded sets (route templates, solver kinds, deferral reasons, job states,
the model version), never a world id. Each app has its own CollectorRegistry, so several apps in
one process (the tests) never share counts.
"""
import threading

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4

# The `_created` companion series double the output and no dashboard of this service reads them.
disable_created_metrics()

# Request latency buckets in seconds: a one-step request takes about a millisecond.
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)
CONTENT_TYPE = CONTENT_TYPE_PLAIN_0_0_4


class ServiceMetrics:
    """Every metric the service exposes at GET /metrics."""

    def __init__(self, prefix="hybrid_impulse"):
        p = prefix
        self.registry = registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter(f"{p}_http_requests_total", "HTTP requests by route template and status",
                                ("method", "route", "status"), registry=registry)
        self.latency = Histogram(f"{p}_http_request_duration_seconds", "HTTP request latency by route template",
                                 ("method", "route"), buckets=LATENCY_BUCKETS, registry=registry)
        self.steps = Counter(f"{p}_steps_total", "world steps by solver", ("solver",), registry=registry)
        self.arbiters = Counter(f"{p}_arbiter_solves_total", "arbiter (body pair) solves by solver", ("solver",),
                                registry=registry)
        self.learned = Counter(f"{p}_arbiters_learned_total", "arbiter solves answered by the model", ("solver",),
                               registry=registry)
        self.converged = Counter(f"{p}_arbiters_converged_total",
                                 "arbiter solves the cheap passes had converged (no network call)", ("solver",),
                                 registry=registry)
        self.deferred = Counter(f"{p}_arbiters_deferred_total", "arbiter solves deferred to the analytic solver",
                                ("solver", "reason"), registry=registry)
        self.worlds = Gauge(f"{p}_worlds", "live worlds", registry=registry)
        self.worlds_expired = Counter(f"{p}_worlds_expired_total", "worlds deleted after sitting idle",
                                      registry=registry)
        self.buffer_cases = Gauge(f"{p}_buffer_cases", "cases in the deferral buffer", registry=registry)
        self.buffer_budget = Gauge(f"{p}_buffer_cases_per_second",
                                   "each hybrid world's budget of buffer cases per simulated second", registry=registry)
        self.model = Gauge(f"{p}_active_model_info", "the active model version (value 1)", ("version",),
                           registry=registry)
        self.jobs = Gauge(f"{p}_training_jobs", "training jobs since start, by state", ("state",), registry=registry)
        self._scrape = threading.Lock()  # two scrapes at once must not interleave their gauge updates

    def observe_request(self, method, route, status, seconds):
        self.latency.labels(method, route).observe(seconds)
        self.requests.labels(method, route, str(status)).inc()

    def expired(self, count):
        self.worlds_expired.inc(count)

    def record_steps(self, solver, stats):
        """Count one step request's totals (a StepStats-shaped mapping)."""
        self.steps.labels(solver).inc(stats["steps"])
        self.arbiters.labels(solver).inc(stats["arbiters"])
        self.learned.labels(solver).inc(stats["learned"])
        self.converged.labels(solver).inc(stats.get("converged", 0))
        for reason, count in stats["deferral_reasons"].items():
            self.deferred.labels(solver, reason).inc(count)

    def render(self, *, worlds, buffer_cases=None, buffer_budget=None, model_version=None, jobs=None):
        """The exposition text, with the gauges set to the values the scrape passes in."""
        with self._scrape:
            self.worlds.set(worlds)
            if buffer_cases is not None:
                self.buffer_cases.set(buffer_cases)
            if buffer_budget is not None:
                self.buffer_budget.set(buffer_budget)
            self.model.clear()
            if model_version is not None:
                self.model.labels(model_version).set(1)
            if jobs is not None:
                for state, count in jobs.items():
                    self.jobs.labels(state).set(count)
            return generate_latest(self.registry)
