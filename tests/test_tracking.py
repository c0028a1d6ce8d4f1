"""The rollout error, chaos envelope and tracking verdict of METRICS.md §3."""
import dataclasses

import numpy as np
import pytest

from engine.options import SoftStepOptions
from engine import load_scene
from engine.solvers.box2d_lite import Box2DLiteSolver
from bench.tracking import (CHECKPOINTS, ERROR_FLOOR, Trajectory, envelope, one_notch_fewer,
                             perturbed, rollout, rollout_error, tracks)


@pytest.fixture(scope="module")
def bomb_box():
    scene = load_scene("bomb_box", {"x": -2.5})
    reference = rollout(scene, 180)
    return scene, reference, envelope(scene, 180, reference=reference)


def test_the_analytic_rollout_tracks_itself(bomb_box):
    scene, reference, env = bomb_box
    verdict = tracks(reference, rollout(scene, 180), env)
    assert verdict.tracks and verdict.failures() == []
    assert set(verdict.errors) == set(CHECKPOINTS) and all(e == 0.0 for e in verdict.errors.values())


def test_the_envelope_is_the_larger_of_its_two_parts(bomb_box):
    scene, reference, env = bomb_box
    nine = rollout(dataclasses.replace(scene, iterations=9), 180)
    assert env.solver == rollout_error(reference, nine)
    for c in CHECKPOINTS:
        assert env.limit[c] == max(env.rounding[c], env.solver[c])
    # Nine iterations instead of ten make a visible difference once the bomb has hit.
    assert env.solver[180] > 1e-3


def test_one_iteration_tracks_nothing(bomb_box):
    scene, reference, env = bomb_box
    verdict = tracks(reference, rollout(scene, 180, solver=Box2DLiteSolver(1)), env)
    assert not verdict.tracks
    assert verdict.failures()


def test_an_energy_blow_up_does_not_track(bomb_box):
    _, reference, env = bomb_box
    hot = Trajectory(reference.positions, reference.energy.copy())
    hot.energy[50] = 1.6 * reference.energy.max()
    verdict = tracks(reference, hot, env)
    assert not verdict.tracks and "kinetic energy" in verdict.failures()[0]


def test_a_non_finite_rollout_has_unbounded_error(bomb_box):
    _, reference, env = bomb_box
    positions = {c: p.copy() for c, p in reference.positions.items()}
    positions[120][1, 0] = np.nan
    verdict = tracks(reference, Trajectory(positions, reference.energy), env)
    assert verdict.errors[120] == np.inf and not verdict.tracks


def test_perturbation_moves_every_body_by_the_distance():
    scene = load_scene("pyramid_11")
    moved = perturbed(scene)
    shift = np.array([b.position for b in moved.bodies]) - np.array([b.position for b in scene.bodies])
    assert np.allclose(np.hypot(*shift.T), 1e-7, rtol=1e-6)
    assert perturbed(scene) == moved  # a fixed seed


def test_floor_applies_below_a_tiny_envelope():
    scene = load_scene("single_box")
    reference = rollout(scene, 60, checkpoints=(30, 60))
    env = envelope(scene, 60, checkpoints=(30, 60), reference=reference)
    verdict = tracks(reference, reference, env)
    assert verdict.limits == {30: ERROR_FLOOR, 60: ERROR_FLOOR}
    assert one_notch_fewer(scene).iterations == scene.iterations - 1


def test_several_seeds_and_both_notches_widen_the_envelope(bomb_box):
    """The better-posed option: the rounding part is the worst over the seeds, the solver part
    the worse of one iteration fewer and one more; the defaults are METRICS.md's envelope."""
    scene, reference, env = bomb_box
    assert envelope(scene, 180, reference=reference, seeds=(0,)) == env
    wide = envelope(scene, 180, reference=reference, seeds=(0, 1, 2), two_sided=True)
    eleven = rollout_error(reference, rollout(dataclasses.replace(scene, iterations=11), 180))
    seeds = [rollout_error(reference, rollout(perturbed(scene, seed=s), 180)) for s in (0, 1, 2)]
    for c in CHECKPOINTS:
        assert wide.rounding[c] == max(e[c] for e in seeds) >= env.rounding[c]
        assert wide.solver[c] == max(env.solver[c], eleven[c])
        assert wide.limit[c] == max(wide.rounding[c], wide.solver[c]) >= env.limit[c]
    # The seeds differ, so the rounding part is a worst case, not one sample.
    assert len({e[180] for e in seeds}) == 3


@pytest.mark.parametrize("seeds", [(), 3])
def test_seeds_must_be_a_non_empty_sequence(bomb_box, seeds):
    scene, reference, _ = bomb_box
    with pytest.raises(ValueError):
        envelope(scene, 180, reference=reference, seeds=seeds)


def test_soft_step_one_notch_is_one_substep():
    """METRICS.md §3: for soft-step the solver part of the envelope is one substep fewer."""
    from engine.catalog import scene_dict
    from engine.scene import scene_from_dict

    data = scene_dict("bomb_box")
    data["solver"] = {"method": "soft-step", "substeps": 16}
    scene = scene_from_dict(data)
    assert one_notch_fewer(scene).solver.substeps == 15
    assert one_notch_fewer(scene).solver.method == "soft-step"

    data["solver"] = {"method": "soft-step"}  # the method's default
    assert one_notch_fewer(scene_from_dict(data)).solver.substeps == SoftStepOptions().substeps - 1
    data["solver"] = {"method": "soft-step", "substeps": 1}
    with pytest.raises(ValueError):
        one_notch_fewer(scene_from_dict(data))
