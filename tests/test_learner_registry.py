"""The model registry: versions, the active pointer, the shipped default, half-written versions."""
import pytest

from learner.defaults import default_model_dir, shipped_methods
from learner.registry import ModelRegistry
from learner_helpers import fresh_copy, tiny_model


def test_ensure_default_installs_and_activates_the_shipped_model(tmp_path):
    assert default_model_dir("box2d-lite") is not None, "the default model must ship"
    registry = ModelRegistry(tmp_path)
    assert registry.active_version() is None and registry.load() is None
    version = registry.ensure_default()
    assert version == registry.active_version()
    model = registry.load()
    assert model.method == "box2d-lite" and model.version == version
    versions = registry.versions()
    # Every shipped method's model is installed beside it (box2d-lite's is the active one).
    assert sorted(v["version"] for v in versions) == [f"v0000-{m}-default" for m in shipped_methods()]
    assert shipped_methods() == ["box2d-lite"]  # soft-step's learner was retired
    assert {"version", "created", "method", "metrics"} <= set(versions[0])
    # A second call on a non-empty registry changes nothing.
    assert registry.ensure_default() == version and len(registry.versions()) == len(versions)


def test_register_activate_and_roll_back(tmp_path):
    registry = ModelRegistry(tmp_path)
    first = registry.ensure_default()
    second = registry.register(fresh_copy(tiny_model()))
    assert registry.active_version() == first  # registering does not activate
    registry.activate(second)
    assert registry.load().version == second
    registry.activate(first)  # rollback
    assert registry.active_version() == first
    assert [v["version"] for v in registry.versions() if v["method"] == "box2d-lite"] == [first, second]
    # A fresh registry object on the same root sees the same state.
    assert ModelRegistry(tmp_path).active_version() == first


def test_unknown_versions_raise_key_error(tmp_path):
    registry = ModelRegistry(tmp_path)
    with pytest.raises(KeyError):
        registry.activate("v9999")
    with pytest.raises(KeyError):
        registry.load("v9999")


def test_a_half_written_version_is_invisible(tmp_path):
    registry = ModelRegistry(tmp_path)
    active = registry.ensure_default()
    # What a crash between writing and renaming leaves behind.
    leftover = registry.models / ".tmp-crashed"
    leftover.mkdir()
    (leftover / "model.json").write_text("{")
    assert sorted(v["version"] for v in registry.versions()) == [f"v0000-{m}-default" for m in shipped_methods()]
    with pytest.raises(KeyError):
        registry.activate(".tmp-crashed")
    registry.clean_staging()
    assert not leftover.exists()


def test_activate_with_expected_is_a_compare_and_set(tmp_path):
    registry = ModelRegistry(tmp_path)
    first = registry.ensure_default()
    model = tiny_model()
    second = registry.register(fresh_copy(model))
    third = registry.register(fresh_copy(model))
    assert registry.activate(second, expected=first) is True
    assert registry.activate(third, expected=first) is False  # someone moved it on meanwhile
    assert registry.active_version() == second


def test_a_kill_between_publishing_the_default_and_activating_it_heals_on_restart(tmp_path):
    registry = ModelRegistry(tmp_path)
    version = registry.ensure_default()
    (tmp_path / "ACTIVE").unlink()  # what a kill right after the publishing renames leaves
    assert ModelRegistry(tmp_path).active_version() is None
    restarted = ModelRegistry(tmp_path)
    assert restarted.ensure_default() == version and restarted.active_version() == version
    assert sorted(v["version"] for v in restarted.versions()) == [f"v0000-{m}-default" for m in shipped_methods()]


def test_staging_leftovers_are_cleaned_and_rejected_challengers_pruned(tmp_path):
    registry = ModelRegistry(tmp_path)
    active = registry.ensure_default()
    (registry.models / ".tmp-crashed").mkdir()
    (tmp_path / ".tmp-half-written-active").write_text("v0001")
    registry.clean_staging()
    assert not any(p.name.startswith(".tmp-") for p in [*registry.models.iterdir(), *tmp_path.iterdir()])
    rejected = []
    trained = tiny_model()
    for promoted in (False, False, True, False, False):
        model = fresh_copy(trained)
        model.info.update(origin="retrain", metrics={"retrain": {"promoted": promoted}})
        rejected.append((registry.register(model), promoted))
    kept_promoted = [v for v, p in rejected if p]
    operator_pick = rejected[0][0]
    registry.activate(operator_pick)  # a rejected challenger an operator chose is never pruned
    deleted = registry.prune_rejected(keep=1)
    left = {v["version"] for v in registry.versions()}
    assert set(deleted) == {rejected[1][0], rejected[3][0]}
    assert {operator_pick, rejected[4][0], active, *kept_promoted} <= left
    assert not left & set(deleted)
    assert not any(p.name.startswith(".tmp-") for p in registry.models.iterdir())


def test_a_method_never_falls_back_to_a_rejected_challenger(tmp_path):
    """With another method's model active, a scene of this method gets this method's newest
    model that was not rejected, and a lookup by K skips rejected ones too."""
    registry = ModelRegistry(tmp_path)
    registry.ensure_default()
    other = fresh_copy(tiny_model())
    other.info["method"] = "soft-step"
    soft = [registry.register(other)]
    trained = tiny_model()
    promoted = fresh_copy(trained)
    promoted.info.update(origin="retrain", metrics={"retrain": {"promoted": True}})
    good = registry.register(promoted)
    rejected = fresh_copy(trained)
    rejected.info.update(origin="retrain", metrics={"retrain": {"promoted": False}})
    registry.register(rejected)
    registry.activate(soft[0])
    assert registry.load_for_method("box2d-lite").version == good
    k = registry.load(good).spec.k_iterations
    assert registry.version_for_k("box2d-lite", k) == good
