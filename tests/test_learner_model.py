"""The ensemble: NumPy inference equals the torch network, training is reproducible, the gate calibrates."""
import numpy as np
import torch

from learner import gate
from learner.dataset import load_dataset
from learner.model import load_model
from learner.train import TorchEnsemble, calibrate_gate, dataset_rows, train_on_dataset
from learner_helpers import fresh_copy, tiny_dataset, tiny_model


def test_numpy_forward_matches_the_torch_network():
    model = tiny_model()
    net = TorchEnsemble(model.spec.size, [8, 8], model.members, "tanh", torch.Generator().manual_seed(0))
    with torch.no_grad():
        for i, (w, b) in enumerate(zip(model.weights, model.biases)):
            net.weights[i].copy_(torch.as_tensor(w))
            net.biases[i].copy_(torch.as_tensor(b))
    x = tiny_dataset()["features"][:50]
    z = (x - model.x_mean) * model.x_inv_std
    expected = net(torch.as_tensor(z)[None].expand(model.members, -1, -1)).detach().numpy()
    assert np.allclose(model.forward(x), expected, atol=1e-12)


def test_training_is_reproducible_from_the_seed():
    config = {"max_epochs": 2, "hidden": [6], "members": 5}
    a = train_on_dataset(tiny_dataset(), config, seed=3, show_progress=False)
    b = train_on_dataset(tiny_dataset(), config, seed=3, show_progress=False)
    c = train_on_dataset(tiny_dataset(), config, seed=4, show_progress=False)
    assert all(np.array_equal(x, y) for x, y in zip(a.weights, b.weights))
    assert not all(np.array_equal(x, y) for x, y in zip(a.weights, c.weights))
    assert a.members == 5


def test_training_improves_on_the_k_iteration_answer_and_stops_early():
    model = tiny_model()
    curve = model.info["training"]["curve"]
    assert curve[-1]["val"] < curve[0]["val"]  # epoch 0: the untrained net, about the K-iteration answer
    stalled = train_on_dataset(tiny_dataset(), {"max_epochs": 30, "patience": 2, "lr": 0.0, "hidden": [4]},
                               seed=0, show_progress=False)
    assert stalled.info["training"]["stopped_early"] and len(stalled.info["training"]["curve"]) == 3


def test_calibrated_gate_reaches_its_target_on_the_validation_rows():
    model = tiny_model()
    data = tiny_dataset()
    rows = dataset_rows(data, data.rows("val"))
    for target in (0.95, 0.99):
        model.info["gate"]["target_precision"] = target
        calibrate_gate(model, rows)
        codes, predicted, _ = gate.decide(model, rows["features"], rows["pk"], rows["scale"], rows["m_eff"],
                                          rows["count"], rows["friction"], rows["g_dt"])
        tol = np.sqrt(((predicted - rows["p_ref"]) ** 2).sum(1))
        ok = tol <= 0.05 * np.sqrt((rows["p_ref"] ** 2).sum(1)) + 0.01 * rows["m_eff"] * rows["g_dt"]
        accepted = codes == gate.ACCEPTED
        assert accepted.any()
        assert ok[accepted].mean() >= target


def test_calibrate_picks_the_largest_threshold_meeting_the_target():
    u = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    ok = np.array([True, True, True, False, False])
    threshold, fraction, precision = gate.calibrate(u, ok, np.ones(5, bool), 0.75)
    assert threshold == 0.4 and fraction == 0.8 and precision == 0.75


def test_model_and_dataset_round_trip_through_disk(tmp_path):
    model = tiny_model()
    model.save(tmp_path, "m")
    again = load_model(tmp_path / "m")
    x = tiny_dataset()["features"][:20]
    # Weights are stored as float32 (a small shipped model); predictions agree to that precision.
    assert np.allclose(again.forward(x), model.forward(x), atol=1e-4)
    assert again.threshold == model.threshold and again.spec == model.spec
    tiny_dataset().save(tmp_path / "d")
    data = load_dataset(tmp_path / "d")
    assert len(data) == len(tiny_dataset()) and data.manifest["recipe"]["steps"] == 90


def test_launch_split_is_by_launch():
    data = tiny_dataset()
    train, val, test = (set(data["launch"][data.rows(s)].tolist()) for s in ("train", "val", "test"))
    assert train and val and test
    assert not (train & val) and not (train & test) and not (val & test)


def test_weights_that_do_not_chain_are_refused_at_load(tmp_path):
    """A model directory whose layers the kernels would read out of bounds (a layer that does not
    take the last one's outputs, a short bias, too few features, a non-finite weight) does not
    load: the registry then passes it over as unusable instead of failing mid-step."""
    import pytest

    from learner.registry import ModelRegistry, UnusableModel

    good = tiny_model()
    good.save(tmp_path, "good")
    assert load_model(tmp_path / "good").members == good.members
    w, b = good.weights, good.biases
    broken = {
        "layer does not chain": ([w[0], w[1][:, :-1], w[2]], b),
        "short bias": (w, [b[0], b[1][:, :-1], b[2]]),
        "too few features": ([w[0][:, :-1], w[1], w[2]], b),
        "not four outputs": ([w[0], w[1], w[2][:, :, :3]], [b[0], b[1], b[2][:, :3]]),
        "non-finite weight": ([w[0], np.where(w[1] == w[1].flat[0], np.nan, w[1]), w[2]], b),
    }
    for name, (weights, biases) in broken.items():
        model = fresh_copy(good)
        model.weights, model.biases = weights, biases
        model.write_files(tmp_path / "good")
        with pytest.raises(ValueError):
            load_model(tmp_path / "good")
    registry = ModelRegistry(tmp_path / "registry")
    version = registry.register(good)
    model = fresh_copy(good)
    model.weights = [w[0], w[1][:, :-1], w[2]]
    model.write_files(registry.path(version))
    with pytest.raises(UnusableModel):
        registry.load(version)
