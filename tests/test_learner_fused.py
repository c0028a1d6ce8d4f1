"""The fused kernels (learner/fused.py) compute what the NumPy path computes."""
import numpy as np
import pytest

from engine import World, load_scene
from learner import fused, gate
from learner.features import cheap_iterations, extract, gravity_dt, impulses
from learner.impulses import apply_impulses
from learner_helpers import fresh_copy, tiny_model


def prepared_world(steps=30, scene="pyramid_11", params=None):
    world = World(load_scene(scene, params))
    world.step(steps)
    world.collide()
    world.prestep()
    return world


@pytest.mark.parametrize("activation", ["tanh", "relu", "softsign"])
def test_fused_forward_equals_the_numpy_forward(activation):
    model = fresh_copy(tiny_model())
    model.info["architecture"]["activation"] = activation
    model.activation = __import__("learner.model", fromlist=["ACTIVATIONS"]).ACTIVATIONS[activation]
    world = prepared_world()
    warm, previous = cheap_iterations(world, model.spec.k_iterations)
    features, _, _ = extract(world, warm, previous, model.spec)
    assert features.shape[0] > 5
    expected = model.forward(features)
    assert np.allclose(fused.forward(model.packed, features), expected, atol=1e-12)
    assert np.allclose(fused.forward(model.packed, features, 2), expected[:2], atol=1e-12)


@pytest.mark.parametrize("members,rounds,compress", [(1, 1, "asinh"), (5, 1, "asinh"), (5, 2, "asinh"),
                                                    (5, 2, "sqrt"), (1, 2, "quarter"), (5, 2, "quarter32")])
def test_the_fused_learned_step_equals_the_numpy_learned_step(members, rounds, compress):
    model = tiny_model(rounds=rounds, compress=compress)
    assert model.spec.rounds == rounds and model.spec.compress == compress
    a, b = prepared_world(), prepared_world()
    warm, previous = cheap_iterations(a, model.spec.k_iterations)
    features, scale, _ = extract(a, warm, previous, model.spec)
    out = model.forward(features)[:members] * gate.slot_mask(a.arbiters.count)[None]
    mean = impulses(a.arbiters) + scale[:, None] * out.mean(axis=0)
    apply_impulses(a.arbiters, a.arbiter_awake, gate.clamp(mean, a.arbiters.friction), a.vel, a.angvel,
                   a.inv_mass, a.inv_inertia)
    fused.learned_step(b, model.packed, model.spec, gravity_dt(b), members)
    assert np.allclose(a.vel, b.vel, atol=1e-12) and np.allclose(a.angvel, b.angvel, atol=1e-12)
    assert np.allclose(a.arbiters.pn, b.arbiters.pn, atol=1e-12)
    assert not np.allclose(b.arbiters.pn, warm[:, [0, 2]])  # something was predicted


@pytest.mark.parametrize("rounds", [1, 2])
def test_the_fused_gate_equals_gate_decide(rounds):
    model = tiny_model(rounds=rounds)
    # The tiny model knows scenarios 1 and 2: a stack just before the bomb hits, where it accepts some and defers some.
    a, b = (prepared_world(15, "bomb_stack", {"x": 0.4}) for _ in range(2))
    g_dt = gravity_dt(a)
    warm, previous = cheap_iterations(a, model.spec.k_iterations)
    features, scale, m_eff = extract(a, warm, previous, model.spec)
    pk = impulses(a.arbiters)
    if rounds == 2:
        # The tiny round-2 model is unsure everywhere here: put its threshold at the median
        # uncertainty so that the comparison covers both decisions.
        model = fresh_copy(model)
        _, _, u = gate.decide(model, features, pk, scale, m_eff, a.arbiters.count, a.arbiters.friction, g_dt,
                              threshold=np.inf)
        model.info["gate"].update(threshold=float(np.median(u[np.isfinite(u)])), velocity_cap=None)
    codes, predicted, _ = gate.decide(model, features, pk, scale, m_eff, a.arbiters.count, a.arbiters.friction, g_dt)
    f2, s2, m2, pk2, codes2, predicted2 = fused.hybrid_decide(b, model, model.packed, g_dt)
    assert np.array_equal(codes, codes2) and np.allclose(predicted, predicted2, atol=1e-12)
    assert np.allclose(features, f2) and np.allclose(pk, pk2) and np.allclose(scale, s2)
    assert (codes == gate.ACCEPTED).any() and (codes != gate.ACCEPTED).any()


def test_the_kernel_bench_times_every_part_and_checks_its_arguments():
    from learner import kernel_bench

    med, n = kernel_bench.measure(tiny_model(rounds=2, compress="quarter"), steps=30, calls=2, repeats=1)
    assert n > 5 and list(med) == list(kernel_bench.ROWS)
    assert all(np.isfinite(us) for us in med.values())
    with pytest.raises(SystemExit):
        kernel_bench.main(["--calls", "0"])
