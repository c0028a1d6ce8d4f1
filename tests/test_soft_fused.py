"""The soft-step learned and hybrid steps in one compiled call (learner/soft_fused.py) against
the per-substep path they replace (the solvers' solve(), which SoftStepMethod calls per substep
when a solver has no run_substeps)."""
import functools

import numpy as np
import pytest

from engine import World
from engine.catalog import scene_dict
from engine.scene import scene_from_dict
from engine.hard_cases import SUITE, case_scene
from learner import soft_fused, soft_step
from learner.buffer import Cases
from learner.defaults import default_model_dir
from learner.model import load_model


class PerSubstepHybrid(soft_step.SoftStepHybridSolver):
    run_substeps = None  # the reference: solve() once per substep, in Python


class PerSubstepLearned(soft_step.SoftStepLearnedSolver):
    run_substeps = None


@functools.lru_cache(maxsize=None)
def shipped():
    return load_model(default_model_dir("soft-step"))


def scene_of(name, **options):
    by_label = {case.label: case for case in SUITE}
    if name in by_label:
        return case_scene(by_label[name], "soft-step")
    data = scene_dict(name)
    data["solver"] = {"method": "soft-step", **options}
    return scene_from_dict(data)


class Sink:
    """A buffer that keeps the batches (DeferralBuffer's near-duplicate keys round features to
    float16, and noise-sized features such as dpk ~ 1e-19 flip sign with an ulp)."""

    def __init__(self):
        self.batches = []

    def append(self, cases):
        self.batches.append(cases)
        return len(cases)


def assert_close_states(a, b, atol):
    for x, y in ((a.pos, b.pos), (a.angle, b.angle), (a.vel, b.vel), (a.angvel, b.angvel)):
        np.testing.assert_allclose(x, y, rtol=0, atol=atol)


# bomb_stack: the bomb lands and the gate accepts and defers in the same substeps; the two hard
# cases: a trained 20-box column, and a 100:1 mass ratio (three biased passes per substep).
@pytest.mark.parametrize("name,options", [("bomb_stack", {}), ("tall_stack_20", {}), ("heavy_on_light_100", {}),
                                          ("bomb_stack", {"adaptive": True})])
def test_the_fused_hybrid_steps_like_the_per_substep_hybrid(name, options):
    # (adaptive: the deferred and relax solves freeze converged arbiters on both paths)
    scene = scene_of(name, **options)
    buffers = [Sink(), Sink()]
    fused = World(scene, solver=soft_step.SoftStepHybridSolver(scene, shipped(), buffers[0], "s"))
    reference = World(scene, solver=PerSubstepHybrid(scene, shipped(), buffers[1], "s"))
    learned = 0
    for _ in range(300):
        stats = fused.step()
        assert stats == reference.step()  # the same decisions, hence the same counts
        learned += stats.get("learned", 0)
        np.testing.assert_array_equal(fused.solver.last_decisions, reference.solver.last_decisions)
    assert learned > 0, "the model should be used"
    # numba's libm and NumPy's SIMD loops differ by an ulp here and there; nothing grows from it.
    assert_close_states(fused, reference, atol=1e-9)
    assert fused.solver.totals == reference.solver.totals
    # One batch a step (the per-substep path concatenates its substeps' batches when it flushes).
    assert len(buffers[0].batches) == len(buffers[1].batches) > 0
    got, want = (Cases.concat(b.batches) for b in buffers)
    assert len(got) == len(want) and list(got.reason) == list(want.reason)
    np.testing.assert_array_equal(got.count, want.count)
    np.testing.assert_array_equal(got.friction, want.friction)
    assert (got.g_dt, got.scene, got.feature_spec, got.model_version) == (
        want.g_dt, want.scene, want.feature_spec, want.model_version)
    for field in ("pk", "label", "scale", "m_eff"):
        np.testing.assert_allclose(getattr(got, field), getattr(want, field), rtol=1e-9, atol=1e-9)
    # Features divide impulse and velocity differences by the tolerance scale: 1e-12 of state
    # difference shows as up to ~1e-9 there.
    np.testing.assert_allclose(got.features, want.features, rtol=0, atol=1e-7)
    if options.get("adaptive"):
        # ...and the option took effect: the deferred and relax solves froze something.
        plain = scene_of(name)
        without = World(plain, solver=soft_step.SoftStepHybridSolver(plain, shipped(), Sink(), "s"))
        without.step(300)
        assert not np.array_equal(without.pos, fused.pos)


@pytest.mark.parametrize("name", ["bomb_box", "tall_stack_20"])
def test_the_fused_learned_solver_steps_like_the_per_substep_one(name):
    scene = scene_of(name)
    fused = World(scene, solver=soft_step.SoftStepLearnedSolver(scene, shipped()))
    reference = World(scene, solver=PerSubstepLearned(scene, shipped()))
    for _ in range(300):
        assert fused.step() == reference.step()
    assert_close_states(fused, reference, atol=1e-9)


def test_the_features_kernel_matches_soft_features():
    scene = scene_of("bomb_stack")
    spec = soft_step.SoftFeatureSpec()
    checked = []

    class Probe(PerSubstepHybrid):
        def solve(self, world):
            arb, method = world.arbiters, world.method
            if world.arbiter_awake.any():
                want = soft_step.soft_features(world, spec, world.arbiter_awake)
                before = (world.vel.copy(), world.angvel.copy(), arb.pn.copy(), arb.pt.copy())
                got = soft_fused.soft_features_kernel(
                    arb, method.stage, world.vel, world.angvel, world.inv_mass, world.inv_inertia,
                    method.use_bias, method.passes, method.block_solve, world.arbiter_awake,
                    *soft_step._feature_args(world, spec))
                # The kernel reads the world and changes nothing.
                for x, y in zip(before, (world.vel, world.angvel, arb.pn, arb.pt)):
                    np.testing.assert_array_equal(x, y)
                for x, y in zip(got, want):
                    np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-13)
                checked.append(arb.body1.shape[0])
            return super().solve(world)

    World(scene, solver=Probe(scene, shipped())).step(60)
    assert len(checked) > 100 and max(checked) > 3


def test_the_forward_pass_matches_the_model():
    model = shipped()
    packed = model.packed
    features = np.random.default_rng(0).normal(size=(37, model.x_mean.shape[0])) * 3
    out = np.zeros((packed.members, 37, 4))
    soft_fused._forward(features, packed.x_mean, packed.x_inv_std, packed.weights, packed.biases,
                        packed.activation, packed.members, out)
    np.testing.assert_allclose(out, model.forward(features), rtol=0, atol=1e-14)


def test_tanh_inplace_is_within_an_ulp_of_numpys():
    x = np.concatenate([np.random.default_rng(1).normal(size=5000) * 4, np.linspace(-25, 25, 5001),
                        [0.0, -0.0, 1e-300, -1e-12, 19.99, 20.0, 700.0, -1e308, np.inf, -np.inf]])
    y = x.copy()
    soft_fused.tanh_inplace(y, np.empty(x.size, dtype=np.int64))
    np.testing.assert_allclose(y, np.tanh(x), rtol=0, atol=2.3e-16)
    assert np.signbit(y[x == 0.0]).tolist() == np.signbit(x[x == 0.0]).tolist()
    nan = np.array([np.nan])
    soft_fused.tanh_inplace(nan, np.empty(1, dtype=np.int64))
    assert np.isnan(nan[0])


def test_out_of_the_models_domain_the_fused_hybrid_still_collects_the_same_cases():
    scene = scene_of("bomb_stack", substeps=5)  # other soft-step options: the whole world defers
    buffers = [Sink(), Sink()]
    fused = World(scene, solver=soft_step.SoftStepHybridSolver(scene, shipped(), buffers[0], "s"))
    reference = World(scene, solver=PerSubstepHybrid(scene, shipped(), buffers[1], "s"))
    for _ in range(120):
        stats = fused.step()
        assert stats == reference.step() and stats.get("learned", 0) == 0
    # Nothing learned, so the analytic solve throughout: bit for bit.
    for x, y in ((fused.pos, reference.pos), (fused.vel, reference.vel), (fused.angvel, reference.angvel)):
        np.testing.assert_array_equal(x, y)
    got, want = (Cases.concat(b.batches) for b in buffers)
    assert len(got) == len(want) > 0 and set(got.reason) == {"out_of_domain"}
    np.testing.assert_array_equal(got.label, want.label)
    np.testing.assert_allclose(got.features, want.features, rtol=0, atol=1e-12)
