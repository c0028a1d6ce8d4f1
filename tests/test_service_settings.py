"""Settings from defaults, environment and flags; the Prometheus text format; the serve command's checks."""
import argparse
from pathlib import Path

import pytest

from service import settings as service_settings
from service.metrics import Counter, Histogram, ServiceMetrics
from service.settings import Settings


def _args(argv):
    parser = argparse.ArgumentParser()
    service_settings.add_arguments(parser)
    return parser.parse_args(argv)


def test_defaults_are_loopback_and_a_per_user_data_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    s = Settings.from_env({})
    assert s.host == "127.0.0.1" and s.port == 8000 and s.learner_token is None
    assert s.data_dir == tmp_path / "hybrid-impulse"
    assert s.buffer_path.parent == s.models_dir.parent == s.data_dir


def test_environment_then_flags(tmp_path):
    env = {"HYBRID_IMPULSE_MAX_WORLDS": "7", "HYBRID_IMPULSE_DATA_DIR": str(tmp_path),
           "HYBRID_IMPULSE_WORLD_TTL_S": "2.5", "HYBRID_IMPULSE_LEARNER_TOKEN": "t", "HYBRID_IMPULSE_PORT": ""}
    s = service_settings.from_args(_args(["--max-steps", "9", "--max-worlds", "3"]), env)
    assert (s.max_worlds, s.max_steps, s.world_ttl_s, s.data_dir, s.learner_token, s.port) == \
        (3, 9, 2.5, tmp_path, "t", 8000)
    assert service_settings.from_args(_args([]), env).max_worlds == 7


@pytest.mark.parametrize("env, message", [({"HYBRID_IMPULSE_MAX_WORLDS": "lots"}, "HYBRID_IMPULSE_MAX_WORLDS"),
                                          ({"HYBRID_IMPULSE_MAX_STEPS": "0"}, "max_steps"),
                                          ({"HYBRID_IMPULSE_WORLD_TTL_S": "-1"}, "world_ttl_s"),
                                          ({"HYBRID_IMPULSE_PORT": "70000"}, "port")])
def test_bad_settings_name_the_setting(env, message):
    with pytest.raises(ValueError, match=message):
        Settings.from_env(env)


def test_serve_refuses_bad_flags_before_starting(capsys):
    from cli.main import main

    assert main(["serve", "--max-worlds", "0", "--data-dir", "/nonexistent/never-created"]) == 2
    assert "max_worlds" in capsys.readouterr().err
    assert not Path("/nonexistent/never-created").exists()


def test_prometheus_text_format():
    c = Counter("x_total", "things", ("kind",))
    c.inc(kind='a"b\\c')
    c.inc(2, kind="plain")
    h = Histogram("lat_seconds", "latency", ("route",), buckets=(0.1, 1.0))
    for v in (0.05, 0.5, 5.0):
        h.observe(v, route="/r")
    lines = c.render() + h.render()
    assert lines[:2] == ["# HELP x_total things", "# TYPE x_total counter"]
    assert 'x_total{kind="a\\"b\\\\c"} 1' in lines and 'x_total{kind="plain"} 2' in lines
    assert 'lat_seconds_bucket{route="/r",le="0.1"} 1' in lines
    assert 'lat_seconds_bucket{route="/r",le="1"} 2' in lines
    assert 'lat_seconds_bucket{route="/r",le="+Inf"} 3' in lines
    assert 'lat_seconds_count{route="/r"} 3' in lines and 'lat_seconds_sum{route="/r"} 5.55' in lines
    with pytest.raises(ValueError):
        c.inc(wrong="label")


def test_histogram_bounds_are_inclusive_and_labels_exact():
    h = Histogram("lat_seconds", "latency", ("method", "route"), buckets=(0.1, 1.0))
    for v in (0.1, 1.0, 1.0000001):
        h.observe(v, method="GET", route="/r")
    lines = h.render()
    assert 'lat_seconds_bucket{method="GET",route="/r",le="0.1"} 1' in lines
    assert 'lat_seconds_bucket{method="GET",route="/r",le="1"} 2' in lines
    assert 'lat_seconds_bucket{method="GET",route="/r",le="+Inf"} 3' in lines
    for labels in ({"method": "GET"}, {"method": "GET", "path": "/r"}, {"method": "GET", "route": "/r", "x": 1}):
        with pytest.raises(ValueError):
            h.observe(0.5, **labels)


def test_every_metric_family_is_exposed():
    text = ServiceMetrics().render()
    for name in ("http_requests_total", "http_request_duration_seconds", "steps_total", "arbiter_solves_total",
                 "arbiters_learned_total", "arbiters_deferred_total", "worlds", "worlds_expired_total",
                 "buffer_cases", "active_model_info", "training_jobs"):
        assert f"# TYPE hybrid_impulse_{name} " in text


def test_child_process_training_reports_a_failure_and_leaves_the_data_alone(tmp_path):
    from service.learning import ChildProcessTraining

    # A models path that cannot be a directory: whatever the learner does, it must fail cleanly.
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    settings = Settings(data_dir=blocker)
    with pytest.raises(RuntimeError) as failure:
        ChildProcessTraining(settings)(seed=0)
    assert str(failure.value)  # the child's error, passed on as text
    assert blocker.read_text() == "not a directory"
