"""`bench graph-study`'s inputs: its extra launches and its contact-graph edges."""
import numpy as np

from bench import graph_study
from learner.sweeps import heldout_launches


def test_extra_launches_are_seeded_varied_and_never_held_out():
    first, again = graph_study.extra_launches(3, seed=0), graph_study.extra_launches(3, seed=0)
    assert first == again
    assert graph_study.extra_launches(3, seed=1) != first
    assert [l.scene for l in first] == ["bomb_box"] * 3 + ["bomb_stack"] * 3 + ["bomb_pyramid"] * 3
    held_out = {l for f in ("scenario1", "scenario2", "scenario3") for l in heldout_launches(f, 20)}
    assert not held_out & set(first)
    for launch in first:
        params = dict(launch.params)
        assert -5.0 <= params["x"] <= 5.0 and 0.8 <= params["speed"] <= 2.0
        bomb = launch.build().bodies[-1]
        assert bomb.angular_velocity == params["spin"] and bomb.rotation == params["rotation"]


def test_edges_join_arbiters_through_dynamic_bodies_only_and_carry_the_solver_order():
    # Arbiters 0 (ground 0, box 1), 1 (box 1, box 2) and 2 (ground 0, box 2): the ground links nothing.
    body1, body2 = np.array([0, 1, 0]), np.array([1, 2, 2])
    normal = np.array([[0.0, 1.0], [0.0, 1.0], [1.0, 0.0]])
    edges = graph_study._edges(body1, body2, normal, np.array([False, True, True]))
    pairs = sorted(zip(edges["src"].tolist(), edges["dst"].tolist()))
    assert pairs == [(0, 1), (1, 0), (1, 2), (2, 1)]
    for src, dst, feature in zip(edges["src"], edges["dst"], edges["edge"]):
        assert feature[4] == (1.0 if src < dst else -1.0)
    # Through box 1, arbiter 0 has it as body2 (+1) and arbiter 1 as body1 (-1).
    zero_to_one = edges["edge"][(edges["src"] == 0) & (edges["dst"] == 1)][0]
    assert tuple(zero_to_one[2:4]) == (1.0, -1.0) and zero_to_one[0] == -1.0
