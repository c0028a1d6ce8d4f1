"""The ensemble's forward pass (learner/forward.py), the one every solver and row measure uses."""
import numpy as np
import pytest

from learner.defaults import default_model_dir
from learner.forward import forward, tanh_inplace
from learner.model import load_model


def test_the_forward_pass_is_the_ensembles_math():
    model = load_model(default_model_dir("box2d-lite"))
    features = np.random.default_rng(0).normal(size=(37, model.x_mean.shape[0])) * 3
    activation = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0)}[model.info["architecture"]["activation"]]
    h = (features - model.x_mean) * model.x_inv_std
    for i, (w, b) in enumerate(zip(model.weights, model.biases)):
        h = np.matmul(h, w) + b[:, None, :]
        if i < len(model.weights) - 1:
            h = activation(h)
    np.testing.assert_allclose(forward(model.packed, features), h, rtol=0, atol=1e-12)
    np.testing.assert_allclose(forward(model.packed, features, 2), h[:2], rtol=0, atol=1e-12)


def test_tanh_inplace_is_within_an_ulp_of_numpys():
    x = np.concatenate([np.random.default_rng(1).normal(size=5000) * 4, np.linspace(-25, 25, 5001),
                        [0.0, -0.0, 1e-300, -1e-12, 19.99, 20.0, 700.0, -1e308, np.inf, -np.inf]])
    y = x.copy()
    tanh_inplace(y, np.empty(x.size, dtype=np.int64))
    np.testing.assert_allclose(y, np.tanh(x), rtol=0, atol=2.3e-16)
    assert np.signbit(y[x == 0.0]).tolist() == np.signbit(x[x == 0.0]).tolist()
    nan = np.array([np.nan])
    tanh_inplace(nan, np.empty(1, dtype=np.int64))
    assert np.isnan(nan[0])
