"""The hybrid with the shipped default model on held-out bomb launches of scenarios 1-3 (METRICS.md §3).

Scenario 2 (the bomb into a stack of 10) is chaotic from the first contacts of the stack: its
envelope is the 9-iteration solver's own divergence. The K = 5 rounds-1 model sat on the
envelope of bomb_stack(x=-4.975) (1.005x at step 180, a strict xfail); the rounds-2 default
model tracks every held-out launch there (0.49 against an envelope of 5.12 at step 180,
docs/RESEARCH-NOTES.md section 7), so scenario 2 is held to tracking like the others.
"""
import functools

import pytest

from learner.defaults import default_model_dir
from bench.teacher_forcing import rollout_verdict
from learner.model import load_model
from learner.factory import make_solver
from learner.sweeps import heldout_launches

STEPS = 180
LAUNCHES = 3


@functools.lru_cache(maxsize=None)
def shipped():
    return load_model(default_model_dir("box2d-lite"))


@functools.lru_cache(maxsize=None)
def results(family):
    out = []
    for launch in heldout_launches(family, LAUNCHES):
        scene = launch.build()
        out.append((launch.label, None, rollout_verdict(scene, make_solver("hybrid", scene, shipped()), STEPS)))
    return out


@pytest.mark.parametrize("family", ["scenario1", "scenario2", "scenario3"])
def test_hybrid_rollouts_track_the_analytic_ones(family):
    for label, _, result in results(family):
        assert not result["exploded"], label
        assert result["tracks"], (label, result["checkpoints"])


@pytest.mark.parametrize("family", ["scenario1", "scenario2", "scenario3"])
def test_hybrid_rollouts_never_explode_and_stay_near_the_envelope(family):
    for label, _, result in results(family):
        assert not result["exploded"], label
        for mark in result["checkpoints"]:
            assert mark["error"] <= 1.5 * max(0.05, mark["envelope"]), (label, mark)


def test_the_gate_meets_its_target_precision_on_held_out_launches():
    from bench.teacher_forcing import merge_teacher_forced, summarise_teacher_forced, teacher_forced

    model = shipped()
    for family in ("scenario1", "scenario2", "scenario3"):
        total = {}
        for launch in heldout_launches(family, 2):
            scene = launch.build()
            merge_teacher_forced(total, teacher_forced(scene, {"hybrid": make_solver("hybrid", scene, model)}, 150))
        hybrid = summarise_teacher_forced(total)["hybrid"]["hybrid"]
        assert hybrid["accepted"] > 0, family
        assert hybrid["acceptance_precision"] >= model.target_precision, (family, hybrid)
