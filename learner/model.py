"""The model: an ensemble of small MLPs, its metadata, and its directory on disk (docs/DESIGN.md,
the learned solve); nothing here imports torch."""
import json
from pathlib import Path

import numpy as np

from learner.atomic import publish_dir, staging_dir
from learner.features import FeatureSpec
from learner.forward import PackedModel, forward

FORMAT = "hybrid-impulse-model/1"


class EnsembleModel:
    """A loaded model: weights plus the metadata in model.json (`info`)."""

    def __init__(self, weights, biases, info):
        self.weights = [np.ascontiguousarray(w, dtype=np.float64) for w in weights]
        self.biases = [np.ascontiguousarray(b, dtype=np.float64) for b in biases]
        self.info = info
        self.spec = FeatureSpec.from_dict(info["features"])
        std = info["standardisation"]
        self.x_mean = np.asarray(std["mean"], dtype=np.float64)
        self.x_inv_std = 1.0 / np.asarray(std["std"], dtype=np.float64)
        domain = info["domain"]
        self.domain_lo = np.asarray(domain["lo"], dtype=np.float64)
        self.domain_hi = np.asarray(domain["hi"], dtype=np.float64)
        self._check_shapes()
        self.packed = PackedModel(self.weights, self.biases, self.x_mean, self.x_inv_std,
                                  info["architecture"]["activation"])

    def _check_shapes(self):
        """Refuse weights the kernels would read out of bounds or fail on mid-step: every layer
        (members, in, out) with its bias (members, out), each layer's input the last one's
        output, the first taking as many features as the standardisation and the domain box hold
        (for box2d-lite, the feature spec's count) and the last giving 4 corrections."""
        if not self.weights or len(self.weights) != len(self.biases):
            raise ValueError("a model needs as many bias vectors as weight layers, at least one")
        first = self.weights[0]
        if first.ndim != 3:
            raise ValueError(f"layer 0: weights of shape {first.shape}, not (members, in, out)")
        members, inputs = first.shape[0], first.shape[1]
        if self.info.get("method") == "box2d-lite" and inputs != self.spec.size:
            raise ValueError(f"layer 0 takes {inputs} features, the feature spec makes {self.spec.size}")
        for name, array in (("standardisation mean", self.x_mean), ("standardisation std", self.x_inv_std),
                            ("domain lo", self.domain_lo), ("domain hi", self.domain_hi)):
            if array.shape != (inputs,):
                raise ValueError(f"{name} has shape {array.shape}, layer 0 takes {inputs} features")
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if w.ndim != 3 or w.shape[:2] != (members, inputs) or b.shape != (members, w.shape[2]):
                raise ValueError(f"layer {i}: weights {w.shape} and bias {b.shape} do not follow "
                                 f"({members} members, {inputs} inputs)")
            if not (np.isfinite(w).all() and np.isfinite(b).all()):
                raise ValueError(f"layer {i}: weights are not all finite")
            inputs = w.shape[2]
        if inputs != 4 or members < 1:
            raise ValueError(f"the last layer gives {inputs} outputs for {members} members; 4 and at least 1 needed")

    # ------------------------------------------------------------------ metadata

    @property
    def version(self):
        return self.info.get("version")

    @property
    def method(self):
        return self.info["method"]

    @property
    def members(self):
        return self.weights[0].shape[0]

    @property
    def threshold(self):
        return float(self.info["gate"]["threshold"])

    @property
    def velocity_cap(self):
        """Largest ensemble spread, as a velocity (m/s), the gate accepts (None: no cap)."""
        cap = self.info["gate"].get("velocity_cap")
        return np.inf if cap is None else float(cap)

    @property
    def defer_neighbours(self):
        """Whether an arbiter next to a deferred one (sharing a dynamic body) is deferred too."""
        return bool(self.info["gate"].get("defer_neighbours", False))

    @property
    def learned_members(self):
        """How many members the learned solver averages (all unless the model says fewer)."""
        return int(self.info.get("learned_members") or self.members)

    @property
    def target_precision(self):
        return float(self.info["gate"]["target_precision"])

    def scene_in_domain(self, world):
        """The scene-wide part of the domain: the time step and gravity trained on."""
        domain = self.info["domain"]
        return (abs(world.dt - domain["dt"]) <= 1e-12 * max(1.0, domain["dt"])
                and np.allclose(world.gravity, domain["gravity"], rtol=1e-9, atol=1e-12)
                and world.iterations == domain["iterations"]
                and world.accumulate_impulses and world.warm_starting)

    # ------------------------------------------------------------------- forward

    def forward(self, features):
        """(members, N, 4) corrections in tolerance scales for features (N, F)."""
        return forward(self.packed, features)

    # -------------------------------------------------------------------- on disk

    def save(self, parent, name):
        """Write the model as parent/name atomically; returns the directory."""
        target = Path(parent) / name
        with staging_dir(parent) as tmp:
            self.write_files(tmp)
            publish_dir(tmp, target)
        return target

    def write_files(self, directory):
        directory = Path(directory)
        arrays = {}
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            arrays[f"w{i}"] = w.astype(np.float32) if self.info.get("float32") else w
            arrays[f"b{i}"] = b.astype(np.float32) if self.info.get("float32") else b
        np.savez_compressed(directory / "weights.npz", **arrays)
        (directory / "model.json").write_text(json.dumps(self.info, indent=1, sort_keys=True))


def load_model(directory):
    """The model in a directory written by EnsembleModel.save (or a shipped default)."""
    directory = Path(directory)
    info = json.loads((directory / "model.json").read_text())
    if info.get("format") != FORMAT:
        raise ValueError(f"{directory}: not a {FORMAT} model directory")
    with np.load(directory / "weights.npz") as data:
        layers = len([k for k in data.files if k.startswith("w")])
        weights = [data[f"w{i}"] for i in range(layers)]
        biases = [data[f"b{i}"] for i in range(layers)]
    return EnsembleModel(weights, biases, info)
