"""Prometheus metrics in the text exposition format (version 0.0.4), written by hand.

Three kinds are enough here: counters, gauges and histograms, each a family of samples keyed
by label values. Labels are only ever bounded sets (route templates, solver kinds, deferral
reasons, job states, the model version), never a world id.
"""
import bisect
import math
import threading

# Request latency buckets in seconds: a one-step request takes about a millisecond.
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)


def _escape(value):
    return str(value).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(names, values, extra=()):
    pairs = [f'{n}="{_escape(v)}"' for n, v in (*zip(names, values), *extra)]
    return "{" + ",".join(pairs) + "}" if pairs else ""


def _number(value):
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    return repr(float(value)) if not float(value).is_integer() else str(int(value))


class _Family:
    kind = ""

    def __init__(self, name, help_text, labelnames=()):
        self.name = name
        self.help = help_text
        self.labelnames = tuple(labelnames)
        # A family without labels has exactly one sample, shown as 0 before anything happens.
        self._values = {} if self.labelnames else {(): 0}
        self._lock = threading.Lock()

    def _key(self, labels):
        # Runs several times per request: as many labels as names, each of them present, is the
        # same check as comparing the two sets, without building them.
        try:
            if len(labels) == len(self.labelnames):
                return tuple([str(labels[n]) for n in self.labelnames])
        except KeyError:
            pass
        raise ValueError(f"{self.name}: labels must be {self.labelnames}, got {tuple(labels)}")

    def render(self):
        lines = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} {self.kind}"]
        with self._lock:
            items = sorted(self._values.items())
        for key, value in items:
            lines.extend(self._samples(key, value))
        return lines

    def _samples(self, key, value):
        return [f"{self.name}{_labels(self.labelnames, key)} {_number(value)}"]


class Counter(_Family):
    kind = "counter"

    def inc(self, amount=1, **labels):
        key = self._key(labels)
        with self._lock:
            self._values[key] = self._values.get(key, 0) + amount


class Gauge(_Family):
    kind = "gauge"

    def set(self, value, **labels):
        key = self._key(labels)
        with self._lock:
            self._values[key] = value

    def replace(self, values):
        """Set the whole family at once: {label-value tuple: value}; labels not given disappear."""
        with self._lock:
            self._values = {tuple(map(str, k)): v for k, v in values.items()}


class Histogram(_Family):
    kind = "histogram"

    def __init__(self, name, help_text, labelnames=(), buckets=LATENCY_BUCKETS):
        super().__init__(name, help_text, labelnames)
        self._values = {}  # samples appear with the first observation
        self.buckets = tuple(buckets)

    def observe(self, value, **labels):
        key = self._key(labels)
        # The one bucket the value falls in (the last slot: above every bound); the cumulative
        # counts Prometheus wants are added up when rendering, not on every request.
        slot = bisect.bisect_left(self.buckets, value)
        with self._lock:
            counts = self._values.get(key)
            if counts is None:
                # one count per bucket and one above them all, then the sum
                counts = self._values[key] = [0] * (len(self.buckets) + 1) + [0.0]
            counts[slot] += 1
            counts[-1] += value

    def _samples(self, key, counts):
        out = []
        cumulative = 0
        for bound, count in zip((*self.buckets, math.inf), counts[:-1]):
            cumulative += count
            out.append(f"{self.name}_bucket{_labels(self.labelnames, key, [('le', _number(bound))])} {cumulative}")
        out.append(f"{self.name}_sum{_labels(self.labelnames, key)} {_number(counts[-1])}")
        out.append(f"{self.name}_count{_labels(self.labelnames, key)} {cumulative}")
        return out


class ServiceMetrics:
    """Every metric the service exposes at GET /metrics."""

    def __init__(self, prefix="hybrid_impulse"):
        p = prefix
        self.requests = Counter(f"{p}_http_requests_total", "HTTP requests by route template and status",
                                ("method", "route", "status"))
        self.latency = Histogram(f"{p}_http_request_duration_seconds", "HTTP request latency by route template",
                                 ("method", "route"))
        self.steps = Counter(f"{p}_steps_total", "world steps by solver", ("solver",))
        self.arbiters = Counter(f"{p}_arbiter_solves_total", "arbiter (body pair) solves by solver", ("solver",))
        self.learned = Counter(f"{p}_arbiters_learned_total", "arbiter solves answered by the model", ("solver",))
        self.deferred = Counter(f"{p}_arbiters_deferred_total", "arbiter solves deferred to the analytic solver",
                                ("solver", "reason"))
        self.worlds = Gauge(f"{p}_worlds", "live worlds")
        self.worlds_expired = Counter(f"{p}_worlds_expired_total", "worlds deleted after sitting idle")
        self.buffer_cases = Gauge(f"{p}_buffer_cases", "cases in the deferral buffer")
        self.model = Gauge(f"{p}_active_model_info", "the active model version (value 1)", ("version",))
        self.jobs = Gauge(f"{p}_training_jobs", "training jobs since start, by state", ("state",))
        self._families = [self.requests, self.latency, self.steps, self.arbiters, self.learned, self.deferred,
                          self.worlds, self.worlds_expired, self.buffer_cases, self.model, self.jobs]

    def record_steps(self, solver, stats):
        """Count one step request's totals (a StepStats-shaped mapping)."""
        self.steps.inc(stats["steps"], solver=solver)
        self.arbiters.inc(stats["arbiters"], solver=solver)
        self.learned.inc(stats["learned"], solver=solver)
        for reason, count in stats["deferral_reasons"].items():
            self.deferred.inc(count, solver=solver, reason=reason)

    def render(self):
        lines = []
        for family in self._families:
            lines.extend(family.render())
        return "\n".join(lines) + "\n"
