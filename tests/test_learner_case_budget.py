"""The world's buffer budget (learner/case_budget.py): per simulated second, best first, merged."""
import numpy as np
import pytest

from engine import World, load_scene
from learner.buffer import DeferralBuffer
from learner.case_budget import CaseBudget, best_offers
from learner.factory import make_solver
from learner_helpers import fresh_copy, tiny_model

META = (0.1635, "box2d-lite", "spec", "scene", "v1", None)


def step_arrays(features):
    n = features.shape[0]
    return (features, np.zeros((n, 4)), np.ones((n, 4)), np.ones(n), np.ones(n), np.full(n, 2),
            np.full(n, 0.2), np.full(n, 4))  # gate code 4: uncertified


def offer(budget, features, priority):
    """A step that deferred every row offers what best_offers picks within the budget's cut."""
    priority = np.asarray(priority, dtype=float)
    rows = best_offers(np.ones(priority.shape[0], np.bool_), priority, *budget.cut())
    budget.offer(tuple(a[rows] for a in step_arrays(features)), priority[rows], META)


def test_a_second_keeps_its_budget_best_first():
    budget = CaseBudget(3, 1 / 4)  # four steps a simulated second
    rng = np.random.default_rng(0)
    priorities = []
    for _ in range(4):
        p = rng.uniform(0, 10, 5)
        priorities.append(p)
        features = np.column_stack([p, rng.normal(size=(5, 5))])  # column 0 names the case
        offer(budget, features, p)
        due = budget.end_step()
    assert due
    cases = budget.take()
    assert len(cases) == 3 and cases.scene == "scene" and cases.g_dt == META[0]
    assert set(cases.reason) == {"uncertified"}
    assert np.allclose(np.sort(cases.features[:, 0]), np.sort(np.concatenate(priorities))[-3:], rtol=1e-3)
    assert budget.take() is None


def test_out_of_domain_cases_come_first():
    budget = CaseBudget(2, 1.0)
    features = np.arange(12.0).reshape(4, 3)
    offer(budget, features, [1.0, np.inf, 5.0, np.inf])
    budget.end_step()
    cases = budget.take()
    assert np.array_equal(np.sort(cases.features[:, 0]), [3.0, 9.0])


def test_near_duplicates_merge_and_a_repeating_state_adds_nothing_more():
    budget = CaseBudget(10, 1.0)
    row = np.array([[1.0, 2.0, 3.0]])
    offer(budget, np.vstack([row, row + 1e-6, row * 2]), [3.0, 2.0, 1.0])
    budget.end_step()
    assert len(budget.take()) == 2  # the first two round to the same key
    offer(budget, np.vstack([row, row * 2]), [3.0, 3.0])  # the same state again, a second later
    budget.end_step()
    assert budget.take() is None


def test_a_failed_write_is_offered_again_first():
    budget = CaseBudget(2, 1.0)
    offer(budget, np.eye(3), [1.0, 2.0, 3.0])
    budget.end_step()
    first = budget.take()
    budget.keep(first)
    assert budget.pending() == 2
    again = budget.take()
    assert np.array_equal(again.features, first.features)


def test_a_zero_budget_keeps_nothing_and_bad_budgets_are_refused():
    budget = CaseBudget(0, 1.0)
    offer(budget, np.eye(3), [1.0, 2.0, 3.0])
    budget.end_step()
    assert budget.take() is None
    for bad in (-1, 1.5, True, "3"):
        with pytest.raises(ValueError, match="cases_per_second"):
            CaseBudget(bad, 1.0)


def test_a_resting_pyramid_adds_almost_nothing_after_its_first_second(tmp_path):
    model = fresh_copy(tiny_model())
    scene = load_scene("pyramid_11")
    buffer = DeferralBuffer(tmp_path / "b.sqlite3")
    solver = make_solver("hybrid", scene, model, buffer, "pyramid")
    world = World(scene, solver=solver)
    world.step(300)  # settled
    solver.flush()
    settled = buffer.size()
    world.step(300)
    solver.flush()
    assert buffer.size() - settled <= 0.05 * max(settled, 1) + 5
    assert settled <= 5 * solver.budget.per_second
