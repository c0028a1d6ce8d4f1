"""`hybrid-impulse bench start-study`: can a learned start pay for its call in the certified solve?

A study, not a product path: it trains a network to start the certified passes and counts what
it saves, beside what perfect starts would save (docs/notes/2026-12-25-learned-start.md).

Every launch walks the certified trajectory (the scene's certified solve from the warm start, as
a `"certify": true` world steps). At every step, per island of the contact graph (islands share
no dynamic body, so each certifies on its own):

  warm     the certified passes from the warm start (today's certified solve)
  K        K plain passes, then the certified passes: the state the network would see
  learned  K passes, the network's impulses for the island's arbiters (clamped to the friction
           cone and applied as the warm start applies impulses), then the certified passes
  oracle a the K-pass state moved a fraction `a` of the way to the converged answer (the
           certified passes from the K-pass state at a tenth of the certificate): how good a
           start must be to save a given share

The network (one MLP on learner/features.py's contact-frame features after the K passes, the
shipped feature spec otherwise) is trained on the training launches' islands that the K passes
leave uncertified, to the converged answer from the same K-pass state, with the loss of
learner/train.py in velocity units: log(1 + (|P - P*| / (m_eff v_c))^2), v_c the certificate's
velocity. Its cost is counted in arbiter-passes: the network call (features and forward, timed
here in the numba kernels the hybrid uses) over an island of n arbiters costs `call_cost` x n
arbiter-passes, `call_cost` measured in the run against the certified passes' own time.

    hybrid-impulse bench start-study                  # the study behind the notes
    hybrid-impulse bench start-study --quick          # a small run, a minute or two
"""
import os

# One thread for BLAS (before NumPy loads), as METRICS.md §4 times everything: the forward pass's
# matrix products would otherwise fight the other core.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import numpy as np  # noqa: E402

from engine import World  # noqa: E402
from engine.catalog import scene_dict  # noqa: E402
from engine.integrate import integrate_velocities  # noqa: E402
from engine.islands import island_roots  # noqa: E402
from engine.progress import progress  # noqa: E402
from engine.scene import scene_from_dict  # noqa: E402
from engine.solvers.certified import (CERTIFICATE, certificate_limits, certificate_scale, certified_passes,
                                      residuals)
from learner.features import FeatureSpec, feature_args, impulses  # noqa: E402
from learner.forward import PackedModel, forward_into  # noqa: E402
from learner.gate import clamp  # noqa: E402
from learner.impulses import apply_impulses  # noqa: E402
from learner.learned_step import cheap_passes, featurise  # noqa: E402
from learner.sweeps import grid_x, heldout_launches  # noqa: E402

CAP = 1000
LABEL_CERTIFICATE = 0.1  # the converged answer: certified passes to a tenth of the certificate
LABEL_CAP = 5000
ALPHAS = (0.5, 0.8, 0.9, 0.99)
# The shipped model's features (learner/default_models), at the study's K.
SPEC = dict(neighbours=True, rounds=2, compress="quarter32")
PHASES = {"bomb_pyramid": 60, "bomb_stack": 60}  # steps before this are the impact phase


@dataclass(frozen=True)
class Settings:
    k: int = 4
    hidden: tuple = (64, 64)
    epochs: int = 40
    train_stride: int = 2           # every k-th x of the 0.5 m grid for the bombed families
    steps: int = 180
    heldout: int = 4
    seed: int = 0

    @classmethod
    def quick(cls):
        return cls(hidden=(32, 32), epochs=4, train_stride=8, steps=90, heldout=1)


def training_launches(settings):
    xs = grid_x(0.5, stride=settings.train_stride)
    out = [("bomb_pyramid", scene_dict("bomb_pyramid", {"x": x}), settings.steps) for x in xs]
    out += [("bomb_stack", scene_dict("bomb_stack", {"x": x}), settings.steps) for x in xs]
    out += [("pyramid_11", scene_dict("pyramid_11"), 2 * settings.steps),
            ("tall_stack_16", scene_dict("tall_stack_16"), 2 * settings.steps)]
    return out


def heldout(settings):
    out = []
    for family, scene in (("scenario3", "bomb_pyramid"), ("scenario2", "bomb_stack")):
        out += [(scene, scene_dict(launch.scene, dict(launch.params)), settings.steps)
                for launch in heldout_launches(family, settings.heldout)]
    out += [("pyramid_11", scene_dict("pyramid_11"), 2 * settings.steps),
            ("tall_stack_20", scene_dict("tall_stack_20"), 2 * settings.steps)]
    return out


def phase_of(family, step, steps):
    if family in PHASES:
        return "impact" if step < PHASES[family] else "after"
    return "settling" if step < steps // 2 else "rest"


def certified_world(data):
    data = dict(data)
    data["solver"] = {"method": "box2d-lite", "certify": True}
    world = World(scene_from_dict(data))
    world.separate_calls = True
    return world


def walk(data, steps, visit):
    """The certified trajectory of a scene; `visit(world, step, g_dt)` sees each step's state after
    collide and pre-step (the warm start applied) and must leave it as it found it."""
    world = certified_world(data)
    g_dt = float(certificate_scale(*world.gravity.tolist(), world.dt))
    for step in range(steps):
        world.collide()
        world.prestep()
        if world.arbiter_count:
            visit(world, step, g_dt)
        world.solver.solve(world)
        integrate_velocities(world.bodies, world.dt)
        world.step_count += 1


def _island_masks(world):
    arb = world.arbiters
    root = island_roots(arb.body1, arb.body2, world.inv_mass)
    return [root == r for r in np.unique(root)]


def _certify(world, mask, g_dt, cap=CAP, certificate=CERTIFICATE):
    passes, uncertified = certified_passes(world.arbiters, world.joints, world.bodies, mask, world.joint_awake, g_dt,
                                           cap, 0, certificate)
    return passes, uncertified


def k_state(world, k, fargs):
    """K plain passes over every arbiter from the warm start; (features, scale, m_eff, pk, ratio)."""
    arb = world.arbiters
    awake = np.ones(arb.body1.shape[0], np.bool_)
    warm, previous = cheap_passes(arb, world.joints, world.bodies, k, True, awake, world.joint_awake)
    features, scale, m_eff = featurise(arb, world.bodies, warm, previous, fargs)
    limit = certificate_limits(arb, world.inv_mass, fargs[1], CERTIFICATE)
    return features, scale, m_eff, impulses(arb), residuals(arb, awake, world.bodies) / limit


# ------------------------------------------------------------------ recording


def record(data, steps, spec):
    """Training rows of one launch: per arbiter of an island the K passes leave uncertified."""
    rows = []

    def visit(world, step, g_dt):
        before = world.solve_state()
        fargs = feature_args(world, spec)
        features, scale, m_eff, pk, ratio = k_state(world, spec.k_iterations, fargs)
        after_k = world.solve_state()
        arb = world.arbiters
        for mask in _island_masks(world):
            if ratio[mask].max() < 1.0:
                continue
            world.set_solve_state(after_k)
            _certify(world, mask, g_dt, LABEL_CAP, LABEL_CERTIFICATE * CERTIFICATE)
            label = impulses(arb)
            rows.append({"features": features[mask], "pk": pk[mask], "label": label[mask], "scale": scale[mask],
                         "m_eff": m_eff[mask], "count": arb.count[mask].copy(),
                         "friction": arb.friction[mask].copy()})
        world.set_solve_state(before)

    walk(data, steps, visit)
    return rows


def stack_rows(blocks):
    return {key: np.concatenate([b[key] for b in blocks]) for key in blocks[0]}


# ------------------------------------------------------------------ training


def slot_mask(count):
    mask = np.ones((count.shape[0], 4))
    mask[count == 1, 2:] = 0.0
    return mask


def train(rows, g_dt, settings):
    """A PackedModel: one MLP predicting (P* - P_K) / scale, trained on the velocity-unit loss."""
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(settings.seed)
    x = rows["features"]
    mean, std = x.mean(axis=0), x.std(axis=0)
    std = np.where(std > 1e-9, std, 1.0)
    tensor = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
    mask = slot_mask(rows["count"])
    features = tensor((x - mean) / std)
    target = tensor((rows["label"] - rows["pk"]) * mask / rows["scale"][:, None])
    # Tolerance scales to certificate velocities: an error of y s is |y| s / m_eff m/s.
    weight = tensor(rows["scale"] / (rows["m_eff"] * CERTIFICATE * 0.01 * g_dt))[:, None]
    mask_t = tensor(mask)
    layers, width = [], x.shape[1]
    for h in settings.hidden:
        layers += [torch.nn.Linear(width, h, dtype=torch.float64), torch.nn.ReLU()]
        width = h
    layers.append(torch.nn.Linear(width, 4, dtype=torch.float64))
    net = torch.nn.Sequential(*layers)
    with torch.no_grad():
        net[-1].weight.mul_(0.1)
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, max(1, settings.epochs))
    generator = torch.Generator().manual_seed(settings.seed)
    n = features.shape[0]
    for _ in range(settings.epochs):
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, 512):
            idx = order[start:start + 512]
            error = (net(features[idx]) - target[idx]) * mask_t[idx] * weight[idx]
            loss = torch.log1p((error * error).sum(dim=1)).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        schedule.step()
    linear = [m for m in net if isinstance(m, torch.nn.Linear)]
    weights = [m.weight.detach().numpy().T[None].copy() for m in linear]
    biases = [m.bias.detach().numpy()[None].copy() for m in linear]
    return PackedModel(weights, biases, mean, 1.0 / std, "relu")


def predict(packed, features, pk, scale, count, friction):
    out = np.zeros((1, features.shape[0], 4))
    forward_into(np.ascontiguousarray(features), packed.args(), 1, out)
    return clamp(pk + out[0] * scale[:, None] * slot_mask(count), friction)


# ------------------------------------------------------------------ evaluation


def evaluate(data, family, steps, spec, packed):
    """Per island and step: its arbiters, the K passes' largest residual ratio, and the certified
    passes from each start."""
    out = []

    def visit(world, step, g_dt):
        before = world.solve_state()
        masks = _island_masks(world)
        warm = []
        for mask in masks:
            warm.append(_certify(world, mask, g_dt))
        world.set_solve_state(before)
        fargs = feature_args(world, spec)
        features, scale, m_eff, pk, ratio = k_state(world, spec.k_iterations, fargs)
        after_k = world.solve_state()
        arb = world.arbiters
        awake = np.ones(arb.body1.shape[0], np.bool_)
        predicted = predict(packed, features, pk, scale, arb.count, arb.friction)
        for mask, (warm_passes, warm_left) in zip(masks, warm):
            row = {"family": family, "phase": phase_of(family, step, steps), "arbiters": int(mask.sum()),
                   "ratio_k": float(ratio[mask].max()), "warm": warm_passes, "warm_uncertified": warm_left}
            world.set_solve_state(after_k)
            row["k"] = _certify(world, mask, g_dt)[0]
            star = None
            if row["ratio_k"] >= 1.0:
                world.set_solve_state(after_k)
                apply_impulses(arb, mask, predicted, world.bodies)
                row["learned"] = _certify(world, mask, g_dt)[0]
                world.set_solve_state(after_k)
                _certify(world, mask, g_dt, LABEL_CAP, LABEL_CERTIFICATE * CERTIFICATE)
                star = impulses(arb)
            for a in ALPHAS:
                if star is None:
                    row[f"oracle {a:g}"] = row["k"]
                    continue
                world.set_solve_state(after_k)
                apply_impulses(arb, mask & awake, clamp(pk + a * (star - pk), arb.friction), world.bodies)
                row[f"oracle {a:g}"] = _certify(world, mask, g_dt)[0]
            out.append(row)
        world.set_solve_state(before)

    walk(data, steps, visit)
    return out


def call_cost(spec, packed, data, repeats=50):
    """(network call, certified pass) in microseconds per arbiter, timed on one mid-impact state:
    the features and the forward pass (the numba kernels the hybrid's step calls) against one
    pass of the certified solve."""
    world = certified_world(data)
    world.step(45)
    world.collide()
    world.prestep()
    fargs = feature_args(world, spec)
    arb = world.arbiters
    n = arb.body1.shape[0]
    before = world.solve_state()
    k_state(world, spec.k_iterations, fargs)
    warm, previous = impulses(arb), impulses(arb)
    times = []
    out = np.zeros((1, n, 4))
    model = packed.args()
    for _ in range(repeats):
        start = time.perf_counter()
        features, scale, _ = featurise(arb, world.bodies, warm, previous, fargs)
        forward_into(features, model, 1, out)
        times.append(time.perf_counter() - start)
    world.set_solve_state(before)
    g_dt = float(certificate_scale(*world.gravity.tolist(), world.dt))
    passes_times = []
    awake = np.ones(n, np.bool_)
    for _ in range(repeats):
        world.set_solve_state(before)
        start = time.perf_counter()
        passes, _ = certified_passes(arb, world.joints, world.bodies, awake, world.joint_awake, g_dt, 20, 20)
        passes_times.append((time.perf_counter() - start) / passes)
    world.set_solve_state(before)
    return float(np.median(times)) * 1e6 / n, float(np.median(passes_times)) * 1e6 / n


# ------------------------------------------------------------------ tables


def summarise(rows, cost, gates=(1.0, 10.0, 100.0)):
    """Per family and phase: mean arbiter-passes per step of each start, and of the learned start
    behind each gate (asked where the K passes leave a largest residual ratio >= the gate; its
    call counted at `cost` arbiter-passes per arbiter)."""
    groups = {}
    for r in rows:
        groups.setdefault((r["family"], r["phase"]), []).append(r)
        groups.setdefault((r["family"], "all"), []).append(r)
    table = []
    for (family, phase), group in groups.items():
        n = np.array([r["arbiters"] for r in group], float)

        def work(key, k_passes=0):
            return float(sum(r["arbiters"] * (r[key] + k_passes) for r in group))

        k = group[0].get("k_passes", 0)
        entry = {"family": family, "phase": phase, "islands": len(group), "arbiters": float(n.sum()),
                 "warm": work("warm"), "K": work("k", k)}
        for a in ALPHAS:
            entry[f"oracle {a:g}"] = work(f"oracle {a:g}", k)
        entry["learned start, no call cost"] = float(sum(
            r["arbiters"] * (k + (r["learned"] if "learned" in r else r["k"])) for r in group))
        for gate in gates:
            total = 0.0
            for r in group:
                asked = "learned" in r and r["ratio_k"] >= gate
                total += r["arbiters"] * (k + (r["learned"] + cost if asked else r["k"]))
            entry[f"learned, gate {gate:g}"] = total
        table.append(entry)
    return table


def cell(entry, key):
    """Arbiter-passes per arbiter of one start, and its ratio to the warm start's."""
    return f"{entry[key] / entry['arbiters']:.1f} ({entry[key] / entry['warm']:.2f}x)"


def add_arguments(parser):
    parser.add_argument("--quick", action="store_true", help="a small run (a minute or two)")
    parser.add_argument("--k", type=int, help="plain passes before the network (default 4)")
    parser.add_argument("--epochs", type=int, help="training epochs (default 40)")
    parser.add_argument("--json", help="also write the rows and tables to this file")


def run(args):
    settings = Settings.quick() if args.quick else Settings()
    if args.k is not None or args.epochs is not None:
        settings = Settings(**{**settings.__dict__, **{k: v for k, v in (("k", args.k), ("epochs", args.epochs))
                                                      if v is not None}})
    spec = FeatureSpec(k_iterations=settings.k, **SPEC)
    started = time.time()
    blocks = []
    for _, data, steps in progress(training_launches(settings), desc="record"):
        blocks += record(data, steps, spec)
    rows = stack_rows(blocks)
    g_dt = float(certificate_scale(0.0, -10.0, 1.0 / 60.0))
    packed = train(rows, g_dt, settings)
    network_us, pass_us = call_cost(spec, packed, scene_dict("bomb_pyramid", {"x": 0.9}))
    cost = network_us / pass_us
    results = []
    for family, data, steps in progress(heldout(settings), desc="evaluate"):
        for r in evaluate(data, family, steps, spec, packed):
            r["k_passes"] = settings.k
            results.append(r)
    table = summarise(results, cost)
    print(f"trained on {rows['features'].shape[0]} arbiters of uncertified islands; network call "
          f"{network_us:.3f} us/arbiter, certified pass {pass_us:.3f} us/arbiter: a call costs {cost:.1f} passes "
          f"({time.time() - started:.0f} s)")
    keys = ["K"] + [f"oracle {a:g}" for a in ALPHAS] + [k for k in table[0] if k.startswith("learned")]
    width = max(len(k) for k in keys) + 2
    print(f"{'family':<15}{'phase':<10}{'islands':>8}{'warm':>10}" + "".join(f"{k:>{width}}" for k in keys))
    for e in sorted(table, key=lambda e: (e["family"], e["phase"])):
        print(f"{e['family']:<15}{e['phase']:<10}{e['islands']:>8}{e['warm'] / e['arbiters']:>10.1f}"
              + "".join(f"{cell(e, k):>{width}}" for k in keys))
    print("(arbiter-passes per arbiter, i.e. passes per step weighted by island size; the ratio is against the "
          "warm start's certified solve; K and the learned starts include the K passes, the learned start its call)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"settings": settings.__dict__, "call_cost": cost, "table": table, "rows": results}, f)
    return 0
