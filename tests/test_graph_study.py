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


def _relative_velocity(world, arb, b, d):
    """(normal, tangent) relative velocity at slot d of arbiter b, as the solver measures it."""
    i, j = arb.body1[b], arb.body2[b]
    r1, r2 = arb.r1[b, d], arb.r2[b, d]
    dv = (world.vel[j] + world.angvel[j] * np.array([-r2[1], r2[0]])
          - world.vel[i] - world.angvel[i] * np.array([-r1[1], r1[0]]))
    n = arb.normal[b]
    return np.array([dv @ n, dv @ np.array([n[1], -n[0]])])


def test_coupling_is_what_an_impulse_at_the_sender_does_to_the_receiver():
    from engine import World, load_scene
    from engine.integrate import apply_impulse

    world = World(load_scene("pyramid_11"))
    world.step(60)  # its rows have landed on each other
    world.collide()
    world.prestep()
    arb = world.arbiters
    edges = graph_study._edges(arb.body1, arb.body2, arb.normal, world.inv_mass > 0)
    block = graph_study.coupling(arb, world.inv_mass, world.inv_inertia, edges["src"], edges["dst"], edges["body"])
    assert block.shape == (edges["src"].shape[0], graph_study.COUPLING) and np.abs(block).max() > 0.1
    checked = 0
    for e in range(0, edges["src"].shape[0], 7):
        a, b, shared = edges["src"][e], edges["dst"][e], edges["body"][e]
        if {arb.body1[a], arb.body2[a]} & {arb.body1[b], arb.body2[b]} != {shared}:
            continue  # two arbiters of one pair would also couple through its other body
        for c in range(arb.count[a]):
            for v in range(2):
                n = arb.normal[a]
                p = n if v == 0 else np.array([n[1], -n[0]])
                before = [_relative_velocity(world, arb, b, d) for d in range(arb.count[b])]
                saved = world.vel.copy(), world.angvel.copy()
                apply_impulse(world.bodies, arb.body1[a], arb.body2[a], p[0], p[1], *arb.r1[a, c], *arb.r2[a, c])
                for d in range(arb.count[b]):
                    change = _relative_velocity(world, arb, b, d) - before[d]
                    want = change * np.array([arb.mass_n[b, d], arb.mass_t[b, d]])
                    got = block[e, [4 * 2 * d + 2 * c + v, 4 * (2 * d + 1) + 2 * c + v]]
                    assert np.allclose(got, want, rtol=1e-4, atol=1e-6)
                    checked += 1
                world.vel[:], world.angvel[:] = saved
    assert checked > 20


def test_a_sweep_runs_along_the_solver_order_as_a_gauss_seidel_pass_does():
    import torch

    torch.manual_seed(0)
    # A chain 0 - 1 - 2 (arbiters sharing a body with their neighbours), one forward sweep.
    graph = {"x": np.random.default_rng(0).normal(size=(3, 5)).astype(np.float32),
             "src": np.array([0, 1, 1, 2]), "dst": np.array([1, 0, 2, 1]),
             "edge": np.ones((4, graph_study.EDGE_FEATURES), np.float32),
             "coupling": np.ones((4, graph_study.COUPLING), np.float32)}
    net = graph_study._network(torch, 5, 8, 1, 4, True)

    def out(x):
        edge = torch.as_tensor(np.concatenate([graph["edge"], graph["coupling"]], axis=1))
        with torch.no_grad():
            return net(torch.as_tensor(x), torch.as_tensor(graph["src"]), torch.as_tensor(graph["dst"]), edge,
                       graph_study._positions(torch, [graph])).numpy()

    base = out(graph["x"])
    first, last = graph["x"].copy(), graph["x"].copy()
    first[0] += 1.0
    last[2] += 1.0
    # Arbiter 2 comes after 1, which was updated from 0 in this sweep: 0 reaches 2 in one sweep.
    assert not np.allclose(out(first)[2], base[2])
    # Arbiter 0 came first and saw 1 before 1 saw 2: 2 does not reach 0.
    assert np.allclose(out(last)[0], base[0])
    # Two graphs joined in one batch sweep as each does alone.
    both = graph_study._positions(torch, [graph, graph])
    assert [n.tolist() for n, _, _ in both] == [[0, 3], [1, 4], [2, 5]]
