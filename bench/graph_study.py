"""`hybrid-impulse bench graph-study`: can message passing over the contact graph predict the
10-pass impulses from few passes? A study, not a shipped model.

Records every `--every`-th step of the shipped recipe's training launches and of 4 held-out
launches per scenario, as graphs: the arbiters' features after K passes (learner/features.py),
edges between arbiters that share a dynamic body (with their normals' dot and cross products
and which side of each the body is), and the 10-pass impulses as labels. Then trains one network
of `--rounds` rounds of summed messages (0: the per-arbiter network alone) with METRICS.md's
tolerance loss, and prints the held-out prediction rate per scenario beside the K passes alone
and the network's rate on its own training launches (how well it fits, against how well it
generalises). `--extra N` adds N launches per scenario with a random bomb (x, rotation, spin,
speed); `--order` tells each message whether its sender comes first in the solver's order;
`--coupling` gives each edge the exact coupling of the two arbiters' contact slots through their
shared body (what a unit impulse at each sender slot does to each receiver slot's relative
velocity, as the impulse that would cancel it) and lets the messages multiply by it.
`--sweeps S` replaces the rounds by S sweeps along the solver's order, as a Gauss-Seidel pass
runs: each arbiter in turn updates from its neighbours, the earlier ones already updated in this
sweep and the later ones not yet (sweeps alternate forward and backward).

    hybrid-impulse bench graph-study --k 2 --rounds 6      # about 3 minutes on one core
    hybrid-impulse bench graph-study --k 2 --rounds 0      # the per-arbiter baseline
    hybrid-impulse bench graph-study --k 2 --extra 40 --hidden 128 --epochs 40   # about 20 minutes
    hybrid-impulse bench graph-study --k 2 --rounds 6 --coupling --order
    hybrid-impulse bench graph-study --k 2 --sweeps 2 --coupling
"""
import time

import numpy as np

from engine import World
from engine.solvers.box2d_lite import iterate
from engine.tolerance import tolerance
from learner.datagen import PRESETS
from learner.defaults import DEFAULT_FEATURES
from learner.features import FeatureSpec, feature_args, gravity_dt, impulses
from learner.gate import slot_mask
from learner.learned_step import cheap_passes, featurise
from learner.sweeps import BOMB_SCENES, Launch, heldout_launches, training_launches

EDGE_FEATURES = 5
# The coupling block per edge: 2 receiver slots x (normal, tangent) by 2 sender slots x the same.
COUPLING = 16
# The extra launches' seed stream, apart from the recipe's and the held-out one.
EXTRA_SEED = 2_000_029


class GraphRecorder:
    """The analytic solve, recording every `every`-th step's contact graph."""

    name = "graph-recorder"

    def __init__(self, spec, every, with_coupling=False):
        self.spec, self.every, self.graphs, self.with_coupling = spec, every, [], with_coupling

    def solve(self, world):
        arb, k = world.arbiters, self.spec.k_iterations
        take = arb.body1.shape[0] > 0 and world.step_count % self.every == 0
        warm, previous = cheap_passes(arb, world.joints, world.bodies, k, world.accumulate_impulses,
                                      world.arbiter_awake, world.joint_awake)
        if take:
            x, scale, m_eff = featurise(arb, world.bodies, warm, previous, feature_args(world, self.spec))
            graph = {"x": x.astype(np.float32), "pk": impulses(arb), "scale": scale, "m_eff": m_eff,
                     "count": arb.count.copy(), "g_dt": gravity_dt(world)}
            graph.update(_edges(arb.body1, arb.body2, arb.normal, world.inv_mass > 0))
            through = graph.pop("body")
            # Without --coupling the edges carry no block (its Python loops are the recording's
            # slowest part).
            graph["coupling"] = (coupling(arb, world.inv_mass, world.inv_inertia, graph["src"], graph["dst"], through)
                                 if self.with_coupling else np.zeros((through.shape[0], 0), np.float32))
        iterate(arb, world.joints, world.bodies, world.iterations - k, world.accumulate_impulses, world.arbiter_awake,
                world.joint_awake)
        if take:
            graph["p_ref"] = impulses(arb)
            self.graphs.append(graph)


def _edges(body1, body2, normal, dynamic):
    """Directed edges between arbiters sharing a dynamic body, and their edge features: the normals'
    dot and cross products, which side of each the body is, and whether the sender comes first in
    the solver's order (a pass sees the earlier arbiters' new impulses, the later ones' old)."""
    touching = {}
    for a in range(body1.shape[0]):
        for side, b in ((-1.0, body1[a]), (1.0, body2[a])):
            if dynamic[b]:
                touching.setdefault(int(b), []).append((a, side))
    src, dst, through, features = [], [], [], []
    for body, pairs in touching.items():
        for a, sa in pairs:
            for b, sb in pairs:
                if a != b:
                    through.append(body)
                    dot = normal[a] @ normal[b]
                    cross = normal[a, 0] * normal[b, 1] - normal[a, 1] * normal[b, 0]
                    src.append(a)
                    dst.append(b)
                    features.append((sa * sb * dot, sa * sb * cross, sa, sb, 1.0 if a < b else -1.0))
    return {"src": np.array(src, np.int64), "dst": np.array(dst, np.int64), "body": np.array(through, np.int64),
            "edge": np.array(features, np.float32).reshape(-1, EDGE_FEATURES)}


def _directions(normal):
    """(2, 2): the contact normal and tangent (t = (n.y, -n.x), the solver's)."""
    return np.array([normal, (normal[1], -normal[0])])


def coupling(arb, inv_mass, inv_inertia, src, dst, body):
    """(E, 16) float32 per edge: entry 4 * (2 d + u) + (2 c + v) is how much a unit impulse along
    direction v (normal, tangent) at the sender's slot c changes the receiver's relative velocity
    along u at its slot d, through the body they share, times the receiver's effective mass there:
    the impulse at the receiver that would cancel that change. Unused slots are zero."""
    out = np.zeros((src.shape[0], COUPLING), np.float32)
    for e, (a, b, i) in enumerate(zip(src, dst, body)):
        side_a = -1.0 if arb.body1[a] == i else 1.0  # an arbiter pushes its body1 by -P, body2 by +P
        side_b = -1.0 if arb.body1[b] == i else 1.0
        lever_a = arb.r1[a] if side_a < 0 else arb.r2[a]
        lever_b = arb.r1[b] if side_b < 0 else arb.r2[b]
        dirs_a, dirs_b = _directions(arb.normal[a]), _directions(arb.normal[b])
        for d in range(arb.count[b]):
            for u in range(2):
                mass = (arb.mass_n if u == 0 else arb.mass_t)[b, d]
                ru = lever_b[d, 0] * dirs_b[u, 1] - lever_b[d, 1] * dirs_b[u, 0]
                for c in range(arb.count[a]):
                    for v in range(2):
                        rv = lever_a[c, 0] * dirs_a[v, 1] - lever_a[c, 1] * dirs_a[v, 0]
                        gain = inv_mass[i] * (dirs_a[v] @ dirs_b[u]) + inv_inertia[i] * rv * ru
                        out[e, 4 * (2 * d + u) + 2 * c + v] = side_a * side_b * gain * mass
    return out


def record(launches, spec, every, steps, with_coupling=False):
    graphs = []
    for launch in launches:
        recorder = GraphRecorder(spec, every, with_coupling)
        World(launch.build(), solver=recorder).step(steps)
        for graph in recorder.graphs:
            graph["family"] = launch.family
        graphs += recorder.graphs
    return graphs


def extra_launches(count, seed):
    """`count` launches per seed-paper scenario with the bomb's x, rotation, spin and speed drawn at
    random: more varied training data than the x grid, never a held-out launch (those have no spin)."""
    launches = []
    for index, family in enumerate(("scenario1", "scenario2", "scenario3")):
        rng = np.random.default_rng([EXTRA_SEED + seed, index])
        for _ in range(count):
            params = {"x": rng.uniform(-5.0, 5.0), "rotation": rng.uniform(-np.pi, np.pi),
                      "spin": rng.uniform(-4.0, 4.0), "speed": rng.uniform(0.8, 2.0)}
            launches.append(Launch(family, BOMB_SCENES[family], tuple(sorted(params.items()))))
    return launches


def _network(torch, n_features, hidden, rounds, n_edge, with_coupling):
    """The study's network: `rounds` rounds of summed messages, or as many sweeps along the
    solver's order when forward is given the batch's positions (_positions)."""
    nn = torch.nn
    n_message = hidden + n_edge + (COUPLING + 4 if with_coupling else 0)

    class GraphNetwork(nn.Module):
        def __init__(self):
            super().__init__()
            self.encode = nn.Sequential(nn.Linear(n_features, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
            self.message = nn.ModuleList(nn.Sequential(nn.Linear(n_message, hidden), nn.ReLU()) for _ in range(rounds))
            self.update = nn.ModuleList(nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU()) for _ in range(rounds))
            # With the coupling, each round's sender also states an impulse change (its 4 slots),
            # which the edge's coupling block carries to the receiver's slots exactly.
            self.state = nn.ModuleList(nn.Linear(hidden, 4) for _ in range(rounds if with_coupling else 0))
            self.decode = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 4))
            with torch.no_grad():
                self.decode[-1].weight.mul_(0.1)  # start near the K passes' answer

        def forward(self, x, src, dst, edge, positions=None):
            basic, block, h = edge[:, :n_edge], edge[:, EDGE_FEATURES:], self.encode(x)
            for r in range(rounds):
                # A sweep alternates direction; a round takes every arbiter at once.
                steps = [None] if positions is None else positions if r % 2 == 0 else positions[::-1]
                for step in steps:
                    h = self._update(r, h, src, dst, basic, block, step)
            return self.decode(h)

        def _update(self, r, h, src, dst, basic, block, step):
            """Round r over every arbiter (step None), or one position of sweep r: its arbiters
            update from the edges into them, reading the other arbiters as they are now."""
            if step is None:
                mine, senders, slot = h, src, dst
            else:
                nodes, edges, slot = step
                mine, senders, basic, block = h[nodes], src[edges], basic[edges], block[edges]
            sender = h[senders]
            inputs = [sender, basic]
            if with_coupling:
                told = self.state[r](sender).unsqueeze(2)
                inputs += [block, torch.bmm(block.view(-1, 4, 4), told).squeeze(2)]
            summed = torch.zeros_like(mine).index_add_(0, slot, self.message[r](torch.cat(inputs, 1)))
            new = mine + self.update[r](torch.cat([mine, summed], 1))
            return new if step is None else h.index_copy(0, nodes, new)

    return GraphNetwork()


def _positions(torch, graphs):
    """Per position i of the solver's order, over a batch joined as _batch joins it: the nodes
    at that position in every graph long enough, the edges into them, and each edge's receiver
    as an index into those nodes."""
    offsets = np.cumsum([0] + [g["x"].shape[0] for g in graphs[:-1]])
    dst = np.concatenate([g["dst"] for g in graphs])
    local = dst.copy()
    dst = dst + np.repeat(offsets, [g["dst"].shape[0] for g in graphs])
    steps = []
    for i in range(max(g["x"].shape[0] for g in graphs)):
        nodes = np.array([o + i for g, o in zip(graphs, offsets) if g["x"].shape[0] > i], np.int64)
        edges = np.flatnonzero(local == i)
        slot = np.searchsorted(nodes, dst[edges])
        steps.append((torch.as_tensor(nodes), torch.as_tensor(edges), torch.as_tensor(slot)))
    return steps


def _batch(torch, graphs, mean, std):
    """Graphs joined into one, as tensors: x, src, dst, edge, target, scale, 1 / tolerance, mask."""
    offsets = np.cumsum([0] + [g["x"].shape[0] for g in graphs[:-1]])
    join = np.concatenate

    def tensor(values, dtype=torch.float32):
        return torch.as_tensor(join(values), dtype=dtype)

    return (tensor([(g["x"] - mean) / std for g in graphs]),
            tensor([g["src"] + o for g, o in zip(graphs, offsets)], torch.int64),
            tensor([g["dst"] + o for g, o in zip(graphs, offsets)], torch.int64),
            tensor([np.concatenate([g["edge"], g["coupling"]], axis=1) for g in graphs]),
            tensor([(g["p_ref"] - g["pk"]) / g["scale"][:, None] for g in graphs]),
            tensor([g["scale"] for g in graphs]),
            tensor([1.0 / _tolerance(g) for g in graphs]),
            tensor([slot_mask(g["count"]) for g in graphs]))


def _tolerance(g):
    return tolerance(np.sqrt((g["p_ref"] ** 2).sum(axis=1)), g["m_eff"], g["g_dt"])


def rates(torch, net, graphs, mean, std, sweeps=0):
    """{family: (model rate, K passes' rate)} by METRICS.md §1."""
    hits = {}
    with torch.no_grad():
        for g in graphs:
            x, src, dst, edge, _, _, _, mask = _batch(torch, [g], mean, std)
            positions = _positions(torch, [g]) if sweeps else None
            p = (g["pk"] + net(x, src, dst, edge, positions).numpy() * g["scale"][:, None]) * mask.numpy()
            tol = _tolerance(g)
            ok = np.sqrt(((p - g["p_ref"]) ** 2).sum(axis=1)) <= tol
            ok_passes = np.sqrt(((g["pk"] - g["p_ref"]) ** 2).sum(axis=1)) <= tol
            h = hits.setdefault(g["family"], np.zeros(3))
            h += (ok.sum(), ok_passes.sum(), ok.shape[0])
    return {family: (h[0] / h[2], h[1] / h[2]) for family, h in hits.items()}


def add_arguments(parser):
    parser.add_argument("--k", type=int, default=2, help="analytic passes before the features (default 2)")
    parser.add_argument("--rounds", type=int, default=6, help="message rounds (0: per-arbiter only; default 6)")
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--every", type=int, default=3, help="record every n-th step (default 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--order", action="store_true",
                        help="tell each message whether its sender comes first in the solver's order")
    parser.add_argument("--coupling", action="store_true",
                        help="give each edge the exact coupling of the two arbiters' slots, and messages that use it")
    parser.add_argument("--sweeps", type=int, default=0,
                        help="sweeps along the solver's order instead of rounds (default 0: rounds)")
    parser.add_argument("--extra", type=int, default=0,
                        help="random-bomb launches per scenario added to the training set (default 0)")


def run(args):
    if not 0 <= args.k <= 10 or args.rounds < 0 or args.hidden < 1 or args.epochs < 1 or args.every < 1 \
            or args.extra < 0 or args.sweeps < 0:
        print("error: --k from 0 to 10, --rounds, --sweeps and --extra >= 0, --hidden, --epochs and --every >= 1")
        return 2
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    spec = FeatureSpec.from_dict({**DEFAULT_FEATURES, "k_iterations": args.k})
    recipe = PRESETS["default"]
    launches = []
    for family, options in recipe["families"].items():
        launches += training_launches(family, stride=options.get("stride", 1), count=options.get("count", 0),
                                      seed=recipe["seed"])
    launches += extra_launches(args.extra, args.seed)
    train = record(launches, spec, args.every, recipe["steps"], args.coupling)
    test = record([l for f in ("scenario1", "scenario2", "scenario3") for l in heldout_launches(f, 4, args.seed)],
                  spec, args.every, recipe["steps"], args.coupling)
    x = np.concatenate([g["x"] for g in train])
    mean, std = x.mean(axis=0), x.std(axis=0)
    std[std < 1e-9] = 1.0
    reach = f"{args.sweeps} sweeps" if args.sweeps else f"{args.rounds} rounds"
    print(f"K = {args.k}, {reach}: {len(train)} training graphs ({x.shape[0]} arbiters), {len(test)} held-out graphs")
    n_edge = EDGE_FEATURES if args.order else EDGE_FEATURES - 1
    net = _network(torch, x.shape[1], args.hidden, args.sweeps or args.rounds, n_edge, args.coupling)
    # Sweeps step through the longest graph of a batch: batches of graphs of like size.
    by_size = sorted(range(len(train)), key=lambda j: train[j]["x"].shape[0]) if args.sweeps else None
    per_batch = x.shape[0] / -(-len(train) // 16)  # arbiters in a batch, on average
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, args.epochs)
    rng = np.random.default_rng(args.seed)
    for epoch in range(1, args.epochs + 1):
        started, total = time.time(), 0.0
        if by_size is None:
            order = rng.permutation(len(train))
            batches = [order[i:i + 16] for i in range(0, len(order), 16)]
        else:
            batches = [by_size[i:i + 16] for i in range(0, len(by_size), 16)]
            batches = [batches[i] for i in rng.permutation(len(batches))]
        for chosen in batches:
            graphs = [train[j] for j in chosen]
            x_b, src, dst, edge, target, scale, inv_tol, mask = _batch(torch, graphs, mean, std)
            positions = _positions(torch, graphs) if args.sweeps else None
            diff = (net(x_b, src, dst, edge, positions) - target) * mask * scale[:, None]
            per_arbiter = torch.log1p((diff * diff).sum(dim=1) * inv_tol * inv_tol)
            # Like-sized batches hold from 16 to 2000 arbiters: weigh each arbiter the same.
            loss = per_arbiter.mean() if by_size is None else per_arbiter.sum() / per_batch
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += loss.item()
        schedule.step()
        print(f"  epoch {epoch:3d}  loss {total / len(batches):.4f}  {time.time() - started:.0f} s", flush=True)
    fitted = rates(torch, net, train, mean, std, args.sweeps)
    for family, (model, passes) in sorted(rates(torch, net, test, mean, std, args.sweeps).items()):
        print(f"  {family}: network {100 * model:5.1f} %   {args.k} passes alone {100 * passes:5.1f} %   "
              f"(training launches: network {100 * fitted[family][0]:5.1f} %)")
    return 0
