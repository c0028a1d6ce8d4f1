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


def test_the_sensitivity_rows_are_other_pass_counts_against_the_scene_own(curve, monkeypatch):
    steps = 90  # past the bomb's impact on the pyramid
    rates = k_curve.sensitivity("scenario3", 1, steps)
    scene = heldout_launches("scenario3", 1)[0].build()
    nine = summarise_teacher_forced(teacher_forced(scene, {"p": Box2DLiteSolver(iterations=9)}, steps))["p"]
    assert set(rates) == {str(n) for n in k_curve.SENSITIVITY_PASSES} and rates["9"] == nine["prediction_rate"]
    # A bombed pyramid's 10 passes are far from converged: one pass fewer, and convergence, move them.
    assert rates["100"] < rates["9"] < 1.0
    shown = curve["sensitivity"]["scenario2"]
    page = k_curve.markdown(curve, "hybrid-impulse bench k-curve --ks 8")
    assert "| scenario2 | " + " | ".join(f"{100 * shown[str(n)]:.1f} %" for n in (9, 11, 100)) + " |" in page
    monkeypatch.setattr(k_curve, "SENSITIVITY_PASSES", (10,))
    assert k_curve.sensitivity("scenario3", 1, steps) == {"10": 1.0}  # the reference against itself
