"""`bench k-curve` on the shipped model (K = 8, no training): the point it measures agrees with
teacher forcing's own numbers, and the point recorded into a model shows in the registry."""
import shutil

import pytest

from bench import k_curve
from bench.teacher_forcing import summarise_teacher_forced, teacher_forced
from engine.solvers.box2d_lite import Box2DLiteSolver
from learner.defaults import default_model_dir
from learner.model import load_model
from learner.registry import ModelRegistry
from learner.sweeps import heldout_launches


@pytest.fixture(scope="module")
def curve(tmp_path_factory):
    return k_curve.k_curve([8], tmp_path_factory.mktemp("k"), launches=1, steps=24, rollouts=1, repeats=1,
                           show_progress=False)


def test_the_point_is_the_teacher_forced_rates_of_the_passes_and_the_model(curve):
    (point,) = curve["points"]
    assert point["k"] == 8 and point["version"] == load_model(default_model_dir()).version
    s2 = point["families"]["scenario2"]
    scene = heldout_launches("scenario2", 1)[0].build()
    alone = summarise_teacher_forced(teacher_forced(scene, {"p": Box2DLiteSolver(iterations=8)}, 24))["p"]
    assert s2["passes_rate"] == alone["prediction_rate"]
    for family in k_curve.FAMILIES:
        f = point["families"][family]
        assert 0.0 <= f["passes_rate"] <= 1.0 and 0.0 <= f["model_rate"] <= 1.0 and 0.0 <= f["deferral"] <= 1.0
        assert f["rollouts"] == 1 and f["cost"]["analytic"] > 0
    page = k_curve.markdown(curve, "hybrid-impulse bench k-curve --ks 8")
    assert "| 8 | scenario2 |" in page and "k_curve.png" in page


def test_a_recorded_point_is_listed_with_the_model(curve, tmp_path):
    copy = tmp_path / "model"
    shutil.copytree(default_model_dir(), copy)
    k_curve.record_curve(copy, {"k": 8, "families": curve["points"][0]["families"]})
    assert load_model(copy).info["curve"]["k"] == 8
    registry = ModelRegistry(tmp_path / "registry")
    version = registry.register(load_model(copy))
    (listed,) = [v for v in registry.versions() if v["version"] == version]
    assert listed["k_iterations"] == 8 and listed["curve"]["families"]["scenario3"]["deferral"] is not None
