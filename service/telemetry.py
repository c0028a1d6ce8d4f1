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
        self.registry = CollectorRegistry(auto_describe=True)

        def metric(kind, name, text, labels=(), **options):
            return kind(f"{prefix}_{name}", text, labels, registry=self.registry, **options)

        self.requests = metric(Counter, "http_requests_total", "HTTP requests by route template and status",
                               ("method", "route", "status"))
        self.latency = metric(Histogram, "http_request_duration_seconds", "HTTP request latency by route template",
                              ("method", "route"), buckets=LATENCY_BUCKETS)
        self.steps = metric(Counter, "steps_total", "world steps by solver", ("solver",))
        self.arbiters = metric(Counter, "arbiter_solves_total", "arbiter (body pair) solves by solver", ("solver",))
        self.learned = metric(Counter, "arbiters_learned_total", "arbiter solves answered by the model", ("solver",))
        self.converged = metric(Counter, "arbiters_converged_total",
                                "arbiter solves the cheap passes had converged (no network call)", ("solver",))
        self.deferred = metric(Counter, "arbiters_deferred_total", "arbiter solves deferred to the analytic solver",
                               ("solver", "reason"))
        self.passes = metric(Counter, "contact_passes_total", "contact passes run by certified worlds' steps",
                             ("solver",))
        self.uncertified = metric(Counter, "arbiters_uncertified_total",
                                  "arbiters certified worlds' steps left uncertified at the pass cap", ("solver",))
        self.worlds = metric(Gauge, "worlds", "live worlds")
        self.worlds_expired = metric(Counter, "worlds_expired_total", "worlds deleted after sitting idle")
        self.buffer_cases = metric(Gauge, "buffer_cases", "cases in the deferral buffer")
        self.buffer_budget = metric(Gauge, "buffer_cases_per_second",
                                    "each hybrid world's budget of buffer cases per simulated second")
        self.model = metric(Gauge, "active_model_info", "the active model version (value 1)", ("version",))
        self.jobs = metric(Gauge, "training_jobs", "training jobs since start, by state", ("state",))
        self._scrape = threading.Lock()  # two scrapes at once must not interleave their gauge updates
        self._children = {}  # (metric, labels) -> its child: `labels()` takes a lock and builds a key each call
        self._step_children = {}  # solver -> [(stats key, its counter's child)]
        self._deferred_children = {}  # solver -> {deferral reason: its counter's child}

    def _child(self, metric, *labels):
        """The metric's child for these labels (a bounded set, never cleared), looked up once."""
        child = self._children.get((metric, labels))
        if child is None:
            child = self._children[metric, labels] = metric.labels(*labels)
        return child

    def _add(self, metric, count, *labels):
        """Count `count` on the child (which exists from then on, at 0 if `count` is 0)."""
        child = self._child(metric, *labels)
        if count:
            child.inc(count)

    def observe_request(self, method, route, status, seconds):
        self._child(self.latency, method, route).observe(seconds)
        self._child(self.requests, method, route, str(status)).inc()

    def record_steps(self, solver, stats):
        """Count one step request's totals (a StepStats-shaped mapping): every series of the
        solver exists from its first request on (at 0), and only counts that are not 0 touch one."""
        children = self._step_children.get(solver)
        if children is None:
            children = self._step_children[solver] = [
                (key, self._child(metric, solver)) for key, metric in
                (("steps", self.steps), ("arbiters", self.arbiters), ("learned", self.learned),
                 ("converged", self.converged))]
        for key, child in children:
            count = stats.get(key, 0)
            if count:
                child.inc(count)
        deferred = self._deferred_children.setdefault(solver, {})
        for reason, count in stats["deferral_reasons"].items():
            child = deferred.get(reason)
            if child is None:
                child = deferred[reason] = self._child(self.deferred, solver, reason)
            if count:
                child.inc(count)
        if stats.get("passes") is not None:
            self._add(self.passes, stats["passes"], solver)
            self._add(self.uncertified, stats.get("uncertified") or 0, solver)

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
