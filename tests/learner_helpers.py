"""Shared helpers of the learner tests: tiny datasets and models, scenes of unseen families."""
import copy
import functools

from engine.catalog import scene_dict
from engine.scene import scene_from_dict


@functools.lru_cache(maxsize=None)
def tiny_dataset(rounds=1, compress="asinh"):
    from learner.datagen import PRESETS, generate
    from learner.features import FeatureSpec

    return generate(PRESETS["tiny"], FeatureSpec(rounds=rounds, compress=compress), show_progress=False)


@functools.lru_cache(maxsize=None)
def tiny_model(seed=0, epochs=4, rounds=1, compress="asinh"):
    from learner.train import train_on_dataset

    model = train_on_dataset(tiny_dataset(rounds, compress), {"max_epochs": epochs, "members": 5, "hidden": [8, 8]},
                             seed=seed, show_progress=False)
    model.info["version"] = (f"tiny-{seed}-{epochs}" + ("" if rounds == 1 else f"-r{rounds}")
                             + ("" if compress == "asinh" else f"-{compress}"))
    return model


def fresh_copy(model):
    from learner.model import EnsembleModel

    return EnsembleModel(model.weights, model.biases, copy.deepcopy(model.info))


def grippy_launch(scene, x, friction=0.7):
    """A bomb scene launched at x with every body's friction changed: a family the default model
    never saw (it learned from friction 0.2)."""
    data = scene_dict(scene, {"x": x})
    for body in data["bodies"]:
        body["friction"] = friction
    data["name"] = f"grippy_{scene}_{x}"
    return scene_from_dict(data)
