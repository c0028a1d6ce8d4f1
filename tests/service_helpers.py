"""Shared pieces of the service tests: an app on a temporary data directory, with the learner's doubles."""
from contextlib import contextmanager

from fastapi.testclient import TestClient

from learner_doubles import double_learner
from service.app import create_app
from service.settings import Settings


@contextmanager
def service_client(tmp_path, learner=None, **settings):
    """A TestClient (lifespan running) on an app whose learner is `learner` (default: the doubles)."""
    learner = learner if learner is not None else double_learner()
    app = create_app(Settings(data_dir=tmp_path, **settings), open_learner=lambda _settings: learner)
    with TestClient(app, raise_server_exceptions=False) as client:
        client.learner = learner
        yield client


def post_json(client, url, raw, **headers):
    """POST raw bytes as application/json (for bodies no JSON library would write)."""
    return client.post(url, content=raw, headers={"content-type": "application/json", **headers})
