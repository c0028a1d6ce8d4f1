"""Settings from defaults, environment and flags; the Prometheus text format; the serve command's checks."""
import argparse
from pathlib import Path

import pytest

from service import settings as service_settings
from service.settings import Settings
from service.telemetry import ServiceMetrics
from service_helpers import metric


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


def test_exposition_keeps_names_labels_and_inclusive_buckets():
    m = ServiceMetrics()
    for seconds in (0.001, 0.5, 50.0):
        m.observe_request("GET", "/r", 200, seconds)
    m.record_steps("hybrid", {"steps": 3, "arbiters": 4, "learned": 1, "deferral_reasons": {'a"b\\c': 2}})
    text = m.render(worlds=2, buffer_cases=7, model_version="v1", jobs={"running": 1}).decode()
    assert metric(text, "hybrid_impulse_http_requests_total", method="GET", route="/r", status="200") == 3
    assert metric(text, "hybrid_impulse_http_request_duration_seconds_bucket", method="GET", route="/r", le="0.001") == 1
    assert metric(text, "hybrid_impulse_http_request_duration_seconds_bucket", method="GET", route="/r", le="+Inf") == 3
    assert metric(text, "hybrid_impulse_arbiters_deferred_total", solver="hybrid", reason='a"b\\c') == 2
    assert (metric(text, "hybrid_impulse_worlds"), metric(text, "hybrid_impulse_buffer_cases")) == (2, 7)
    assert metric(text, "hybrid_impulse_active_model_info", version="v1") == 1
    assert metric(text, "hybrid_impulse_training_jobs", state="running") == 1
    later = m.render(worlds=0, model_version=None).decode()
    assert metric(later, "hybrid_impulse_active_model_info", version="v1") is None  # no active model: no sample
    assert "_created" not in later


def test_every_metric_family_is_exposed():
    text = ServiceMetrics().render(worlds=0).decode()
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


def test_the_readme_table_lists_every_limit_with_its_flag_and_variable():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    table = readme.split("### Limits and budgets", 1)[1].split("\n\n`--host`", 1)[0]
    for name, (flag, _) in service_settings.FLAGS.items():
        if name in ("host", "port", "data_dir"):
            assert flag in readme
            continue
        row = next((line for line in table.splitlines() if f"`{flag}`" in line), None)
        assert row is not None, flag
        assert f"`HYBRID_IMPULSE_{name.upper()}`" in row, name
