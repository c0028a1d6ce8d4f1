"""A StepRun's totals: the same numbers as counting each step by hand."""
from engine import World, load_scene
from service.world_store import StepRun


def test_analytic_totals_are_the_per_step_sums():
    by_hand = World(load_scene("pyramid_11"))
    arbiters = contacts = 0
    for _ in range(40):
        by_hand.step()
        arbiters += len(by_hand.arbiters.count)
        contacts += int(by_hand.arbiters.count.sum())
    world = World(load_scene("pyramid_11"))
    run = StepRun(world, 40)  # no budgets
    while not run.finished:
        run.advance()
        run.flush()
    stats = run.stats()
    assert (stats["arbiters"], stats["contacts"]) == (arbiters, contacts)
    assert contacts > arbiters > 0
    assert stats["steps"] == 40 and stats["learned"] == stats["deferred"] == 0
    assert world.state() == by_hand.state()
