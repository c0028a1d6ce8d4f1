"""Shared pieces of the service tests: an app on a temporary data directory, with the learner's doubles."""
from contextlib import contextmanager

from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from learner_doubles import double_learner
from service.app import create_app
from service.settings import Settings


@contextmanager
def service_client(tmp_path, learner=None, **settings):
    """A TestClient (lifespan running) on an app whose learner is `learner` (default: the doubles)."""
    learner = learner if learner is not None else double_learner()
    app = create_app(Settings(data_dir=tmp_path, **settings), open_learner=lambda _settings: learner)
    with TestClient(app, base_url="http://127.0.0.1", raise_server_exceptions=False) as client:
        client.learner = learner
        yield client


def post_json(client, url, raw, **headers):
    """POST raw bytes as application/json (for bodies no JSON library would write)."""
    return client.post(url, content=raw, headers={"content-type": "application/json", **headers})

# Every POST says it carries JSON, also with an empty body (the service refuses it otherwise).
JSON = {"content-type": "application/json"}


def metric(text, name, **labels):
    """The value of one sample in Prometheus text (None if absent); label order does not matter."""
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == name and sample.labels == {k: str(v) for k, v in labels.items()}:
                return sample.value
    return None
