"""The learner's commands, end to end on a tiny sweep: datagen -> train -> evaluate."""
import json

import pytest

from learner.registry import ModelRegistry
from cli.main import main


def test_datagen_train_evaluate(tmp_path, capsys):
    data = tmp_path / "data"
    assert main(["datagen", "--preset", "tiny", "--steps", "60", "--out", str(data)]) == 0
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["recipe"]["steps"] == 60
    assert manifest["features"] == {"k_iterations": 2, "neighbours": True, "rounds": 1, "compress": "asinh"}
    assert manifest["rows"] > 0 and all("family" in launch for launch in manifest["launches"])

    config = json.dumps({"max_epochs": 2, "hidden": [6]})
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "model"), "--config", config]) == 0
    out = capsys.readouterr().out
    assert "loss curve" in out and "gate threshold" in out
    registry = tmp_path / "registry"
    assert main(["train", "--data", str(data), "--registry", str(registry), "--activate", "--config", config]) == 0
    assert ModelRegistry(registry).active_version() is not None

    report = tmp_path / "eval.json"
    assert main(["evaluate", "--model", str(tmp_path / "model"), "--families", "scenario1", "--launches", "1",
                 "--rollouts", "1", "--steps", "40", "--repeats", "1", "--out", str(report)]) == 0
    result = json.loads(report.read_text())
    family = result["families"]["scenario1"]
    assert {"warm_start", "learned", "hybrid"} <= set(family["teacher_forced"])
    assert family["teacher_forced"]["warm_start"]["prediction_rate"] is not None
    assert "hybrid" in family["teacher_forced"]["hybrid"] and family["rollouts"]
    assert result["speed"]["pyramid_11"]["analytic"] > 0
    assert "warm_start" in capsys.readouterr().out


def test_datagen_records_the_features_it_is_asked_for(tmp_path):
    """The shipped model's feature spec is reachable from the command line (the notes' K and
    compressor experiments are datagen -> train with these flags)."""
    data = tmp_path / "data"
    assert main(["datagen", "--preset", "tiny", "--steps", "30", "--k", "8", "--rounds", "2",
                 "--compress", "quarter32", "--out", str(data)]) == 0
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["features"] == {"k_iterations": 8, "neighbours": True, "rounds": 2, "compress": "quarter32"}
    from learner.dataset import load_dataset
    from learner.features import FeatureSpec

    features = load_dataset(data)["features"]
    assert features.shape == (manifest["rows"], len(FeatureSpec(8, True, 2, "quarter32").names))
    assert manifest["rows"] > 0


def test_bad_arguments_are_refused(tmp_path, capsys):
    assert main(["datagen", "--preset", "tiny", "--k", "-1", "--out", str(tmp_path / "d")]) == 2
    with pytest.raises(SystemExit) as exc:  # argparse: exit 2, naming the field and the choices
        main(["datagen", "--preset", "tiny", "--compress", "zip", "--out", str(tmp_path / "d")])
    assert exc.value.code == 2 and "--compress" in capsys.readouterr().err
    assert main(["train", "--config", "{not json"]) == 2
    assert main(["train", "--config", '{"nope": 1}']) == 2
    assert main(["evaluate", "--model", str(tmp_path / "missing")]) == 2


def test_a_launch_without_contacts_records_no_rows():
    """A box still in free fall has no arbiter: the launch yields empty, well-shaped rows."""
    from engine.catalog import build_scene
    from learner.datagen import record_launch
    from learner.features import FeatureSpec

    rows = record_launch(build_scene("single_box"), 5, FeatureSpec(), 3)
    assert rows["features"].shape == (0, FeatureSpec().size) and rows["launch"].shape == (0,)
