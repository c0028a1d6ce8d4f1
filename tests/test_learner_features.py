"""Contact-frame features and the teacher recording."""
import math

import numpy as np
import pytest

from engine import World, load_scene
from engine.catalog import scene_dict
from engine.scene import scene_from_dict
from learner.datagen import TeacherRecorder, record_launch
from learner.features import FeatureSpec


def _rotated(data, angle, shift):
    c, s = math.cos(angle), math.sin(angle)

    def rot(v):
        return [c * v[0] - s * v[1], s * v[0] + c * v[1]]

    out = dict(data)
    out["gravity"] = rot(data["gravity"])
    out["bodies"] = []
    for body in data["bodies"]:
        b = dict(body)
        p = rot(body["position"])
        b["position"] = [p[0] + shift[0], p[1] + shift[1]]
        b["velocity"] = rot(body["velocity"])
        b["rotation"] = body["rotation"] + angle
        out["bodies"].append(b)
    return scene_from_dict(out)


def test_features_do_not_change_when_the_whole_world_is_rotated_and_moved():
    data = scene_dict("bomb_box", {"x": -1.3, "rotation": 0.4, "spin": 1.0})
    # Start the box a little above the ground: exactly touching, rounding decides the contact.
    data["bodies"][1]["position"] = [0.0, 0.53]
    spec = FeatureSpec()
    plain = record_launch(scene_from_dict(data), 70, spec, 0)
    moved = record_launch(_rotated(data, 0.7, (3.0, -2.0)), 70, spec, 0)
    assert plain["features"].shape == moved["features"].shape and len(plain["features"]) > 50
    assert np.allclose(plain["features"], moved["features"], atol=1e-6)
    assert np.allclose(plain["p_ref"], moved["p_ref"], atol=1e-6)


def test_recording_the_teacher_leaves_the_analytic_trajectory_bit_for_bit():
    scene = load_scene("bomb_stack", {"x": 0.7})
    plain = World(scene)
    recorded = World(scene, solver=TeacherRecorder(FeatureSpec(k_iterations=3)))
    plain.step(60)
    recorded.step(60)
    assert np.array_equal(plain.pos, recorded.pos) and np.array_equal(plain.vel, recorded.vel)


def test_teacher_rows_are_the_impulses_after_all_iterations():
    rows = record_launch(load_scene("single_box"), 120, FeatureSpec(), 0)
    # Resting on the ground, the 200 kg box's two contacts carry m g dt / 2 each.
    late = rows["p_ref"][-1]
    assert np.isclose(late[0] + late[2], 200.0 * 10.0 / 60.0, rtol=0.02)
    assert np.all(rows["count"] == 2)
    # Neighbour features: one arbiter only, so nothing to aggregate.
    names = FeatureSpec().names
    assert np.all(rows["features"][:, names.index("nb2_count")] == 0)


def test_a_converged_teacher_labels_with_more_passes_and_keeps_the_trajectory():
    from engine.integrate import integrate_velocities
    from engine.solvers.box2d_lite import Box2DLiteSolver

    scene = load_scene("bomb_stack", {"x": 0.7})
    plain = World(scene)
    converged = TeacherRecorder(FeatureSpec(k_iterations=2), teacher_iterations=60)
    recorded = World(scene, solver=converged)
    for _ in range(25):
        plain.collide()
        plain.prestep()
        saved = plain.solve_state()
        Box2DLiteSolver(iterations=60).solve(plain)
        expected = np.stack((plain.arbiters.pn[:, 0], plain.arbiters.pt[:, 0], plain.arbiters.pn[:, 1],
                             plain.arbiters.pt[:, 1]), axis=1)
        plain.set_solve_state(saved)
        plain.solver.solve(plain)
        integrate_velocities(plain.bodies, plain.dt)
        plain.step_count += 1
        recorded.step()
        assert np.array_equal(plain.pos, recorded.pos)
        if expected.shape[0]:
            assert np.allclose(converged.rows[-1]["p_ref"], expected, rtol=0, atol=1e-12)
    # In the stack, 60 passes differ from the scene's 10 somewhere.
    own = TeacherRecorder(FeatureSpec(k_iterations=2))
    World(scene, solver=own).step(25)
    labels = np.concatenate([r["p_ref"] for r in converged.rows])
    own_labels = np.concatenate([r["p_ref"] for r in own.rows])
    assert labels.shape == own_labels.shape and labels.shape[0] > 20
    assert not np.allclose(labels, own_labels, rtol=1e-3, atol=1e-6)


def _recorded_features(scene, steps, spec):
    recorder = TeacherRecorder(spec)
    World(scene, solver=recorder).step(steps)
    return recorder.rows


def test_round_two_features_extend_round_one_and_measure_the_load_a_contact_must_carry():
    one, two = FeatureSpec(k_iterations=3), FeatureSpec(k_iterations=3, rounds=2)
    assert two.size == one.size + 6 and two.names[:one.size] == one.names and two.key != one.key
    assert FeatureSpec.from_dict(one.to_dict()) == one and FeatureSpec.from_dict(two.to_dict()) == two
    assert FeatureSpec.from_dict({"k_iterations": 3, "neighbours": True}) == one  # older models
    scene = load_scene("vertical_stack")
    rows_one, rows_two = _recorded_features(scene, 120, one), _recorded_features(scene, 120, two)
    last_one, last_two = rows_one[-1], rows_two[-1]
    assert np.array_equal(last_two["features"][:, :one.size], last_one["features"])
    names = two.names
    f = last_two["features"]
    scale, pk = last_two["scale"], last_two["pk"]
    # At rest, the body above every contact is balanced: the impulse the contact would need to
    # supply for it equals (to the cheap passes' accuracy) what it does supply, Pn0 + Pn1.
    carried = pk[:, 0] + pk[:, 2]
    for side in ("nb1", "nb2"):
        need = np.sinh(f[:, names.index(f"{side}_need_n")]) * scale
        dynamic = f[:, names.index(f"{side}_count")] > 0
        checked = dynamic & (carried > 1.0)
        assert checked.sum() >= 3
        assert np.allclose(need[checked], carried[checked], rtol=0.1)
        assert np.all(np.abs(np.sinh(f[checked, names.index(f"{side}_need_t")]) * scale[checked])
                      < 0.1 * carried[checked])
    # Second hop: the bottom contact sees the load two bodies up; on the top box's side (no
    # other contact) the top contact sees nothing.
    hop = {side: np.sinh(f[:, names.index(f"{side}_hop2")]) * scale for side in ("nb1", "nb2")}
    alone = {side: f[:, names.index(f"{side}_count")] == 0 for side in ("nb1", "nb2")}
    bottom, top = np.argmax(carried), np.argmin(carried)
    assert max(hop["nb1"][bottom], hop["nb2"][bottom]) > 0.5 * carried[top]
    assert alone["nb1"][top] or alone["nb2"][top]
    for side in ("nb1", "nb2"):
        assert np.all(hop[side][alone[side]] == 0.0)


def test_round_two_features_do_not_change_when_the_whole_world_is_rotated_and_moved():
    data = scene_dict("bomb_stack", {"x": 0.7})
    spec = FeatureSpec(k_iterations=2, rounds=2)
    plain = record_launch(scene_from_dict(data), 40, spec, 0)
    moved = record_launch(_rotated(data, 0.7, (3.0, -2.0)), 40, spec, 0)
    assert plain["features"].shape == moved["features"].shape and len(plain["features"]) > 50
    assert np.allclose(plain["features"], moved["features"], atol=1e-5)


# The cheaper compressors, written out in NumPy: x / sqrt(1 + |x|) and x / (1 + |x|)^(3/4).
CHEAP_COMPRESSORS = {"sqrt": lambda x: x / np.sqrt(1.0 + np.abs(x)),
                     "quarter": lambda x: x / (1.0 + np.abs(x)) ** 0.75}


@pytest.mark.parametrize("compress", sorted(CHEAP_COMPRESSORS))
def test_a_cheaper_compressor_changes_only_how_the_impulse_ratios_are_squashed(compress):
    asinh, cheap = FeatureSpec(k_iterations=2, rounds=2), FeatureSpec(k_iterations=2, rounds=2, compress=compress)
    assert asinh.names == cheap.names and asinh.key != cheap.key
    assert FeatureSpec.from_dict(cheap.to_dict()) == cheap
    scene = load_scene("bomb_stack", {"x": 0.7})
    a, b = record_launch(scene, 40, asinh, 0), record_launch(scene, 40, cheap, 0)
    assert np.array_equal(a["p_ref"], b["p_ref"]) and np.array_equal(a["scale"], b["scale"])
    ratio = np.sinh(a["features"])
    squashed = CHEAP_COMPRESSORS[compress](ratio)
    names = asinh.names
    compressed = [i for i, name in enumerate(names)
                  if name.split("[")[0] in ("pk_n", "pk_t", "dpk_n", "dpk_t", "moved_n", "moved_t", "vn_imp",
                                            "vt_imp", "bias_imp", "nb1_p", "nb1_dp", "nb2_p", "nb2_dp", "nb1_need_n",
                                            "nb1_need_t", "nb1_hop2", "nb2_need_n", "nb2_need_t", "nb2_hop2")]
    plain = [i for i in range(len(names)) if i not in compressed]
    assert len(compressed) == 2 * 9 + 4 + 6
    assert np.allclose(b["features"][:, compressed], squashed[:, compressed], rtol=1e-9, atol=1e-9)
    assert np.array_equal(b["features"][:, plain], a["features"][:, plain])
    assert np.abs(b["features"][:, compressed]).max() > 3.0  # some ratios are large enough to tell apart



@pytest.mark.parametrize("mode", [0, 1, 2, 3])
def test_the_vectorised_compressor_is_the_scalar_one_bit_for_bit(mode):
    # features._extract divides and compresses a whole row of arbiters at once (_squash_rows):
    # the same operations as _squash on each element, so the same bits (quarter32 multiplies by
    # the scale's reciprocal).
    import numba

    from learner.features import _squash, _squash_rows

    @numba.njit
    def scalar(raw, scale, mode):
        out = np.empty_like(raw)
        for k in range(raw.shape[0]):
            for a in range(raw.shape[1]):
                x = raw[k, a] * (1.0 / scale[a]) if mode == 3 else raw[k, a] / scale[a]
                out[k, a] = _squash(x, mode)
        return out

    rng = np.random.default_rng(mode)
    raw = rng.standard_normal((7, 67)) * 10.0 ** rng.uniform(-6, 6, (7, 67))
    raw[0, :7] = (0.0, -0.0, 1e-300, -1e300, 3.0, np.nan, np.inf)
    scale = 10.0 ** rng.uniform(-3, 3, 67)
    expected = scalar(raw, scale, mode)
    _squash_rows(raw, 6, scale, mode)
    assert np.array_equal(raw[:6].view(np.int64), expected[:6].view(np.int64))
    assert np.isnan(raw[0, 5])
    if mode == 3:
        assert abs(raw[0, 3]) > 1e200  # no overflow to zero in float32
    assert not np.array_equal(raw[6], expected[6])  # only the rows asked for


def test_quarter32_is_quarter_to_float32_rounding():
    from learner.features import _squash

    import numba

    @numba.njit
    def both(x):
        out = np.empty((2, x.shape[0]))
        for i in range(x.shape[0]):
            out[0, i] = _squash(x[i], 2)
            out[1, i] = _squash(x[i], 3)
        return out

    x = np.concatenate([-np.logspace(-8, 12, 500), [0.0], np.logspace(-8, 12, 500)])
    quarter, quarter32 = both(x)
    assert np.allclose(quarter32, quarter, rtol=5e-7, atol=0.0)
    assert np.array_equal(np.sign(quarter32), np.sign(x))
    assert FeatureSpec(compress="quarter32").key.endswith("-quarter32-v1")
