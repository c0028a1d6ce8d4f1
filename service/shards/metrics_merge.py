"""One Prometheus exposition for the whole sharded service: every shard's own /metrics text (and
the ingress's) with a `shard` label added to each sample, the families merged by name, written
by the maintained client library (prometheus-client's parser and generate_latest)."""
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.metrics_core import Metric
from prometheus_client.parser import text_string_to_metric_families


class _Merged:
    """A collector yielding the merged families (what generate_latest writes out)."""

    def __init__(self, families):
        self.families = families

    def collect(self):
        return iter(self.families)


def merge(texts):
    """The exposition text of {shard label: its exposition text}, samples labelled `shard`."""
    families = {}
    for shard, text in texts.items():
        for family in text_string_to_metric_families(text):
            merged = families.get(family.name)
            if merged is None:
                merged = families[family.name] = Metric(family.name, family.documentation, family.type)
            for sample in family.samples:
                merged.add_sample(sample.name, {**sample.labels, "shard": shard}, sample.value, sample.timestamp)
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_Merged(list(families.values())))
    return generate_latest(registry)
