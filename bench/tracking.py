"""Rollout error, the chaos envelope and the tracking verdict (METRICS.md §3), in one place.

    reference = rollout(scene, 180)                      # the scene's analytic method
    test = rollout(scene, 180, solver=my_solver)         # the solver under test
    verdict = tracks(reference, test, envelope(scene, 180, reference=reference))
    verdict.tracks, verdict.errors, verdict.limits

A rollout records the body positions at its checkpoints and the kinetic energy after every
step; everything here compares those records, so any solver (analytic, learned, hybrid) is
measured the same way.
"""
import dataclasses
from dataclasses import dataclass

import numpy as np

from engine.world import World

CHECKPOINTS = (30, 60, 120, 180)
# Initial positions moved by this much (m), each in a direction drawn from a fixed seed.
PERTURBATION = 1e-7
PERTURBATION_SEED = 0
# A rollout tracks when its error stays under max(ERROR_FLOOR, envelope) at every checkpoint ...
ERROR_FLOOR = 0.05
# ... and its kinetic energy after ENERGY_FROM_STEP never exceeds ENERGY_RATIO x the reference's peak.
ENERGY_FROM_STEP = 10
ENERGY_RATIO = 1.5


@dataclass(frozen=True)
class Trajectory:
    """Positions (n, 2) at each checkpoint step, and kinetic energy (J) after steps 1..steps."""

    positions: dict
    energy: np.ndarray

    @property
    def steps(self):
        return self.energy.shape[0]


@dataclass(frozen=True)
class Envelope:
    """Per checkpoint: the envelope (m) and its two parts (rounding, solver sensitivity)."""

    limit: dict
    rounding: dict
    solver: dict


@dataclass(frozen=True)
class Verdict:
    tracks: bool
    errors: dict          # checkpoint -> max body position error (m)
    limits: dict          # checkpoint -> max(ERROR_FLOOR, envelope)
    energy_peak: float    # the test rollout's peak kinetic energy after ENERGY_FROM_STEP
    energy_limit: float   # ENERGY_RATIO x the reference rollout's peak

    def failures(self):
        """Readable reasons the rollout does not track (empty when it does)."""
        out = [f"step {c}: error {self.errors[c]:.3g} m > {self.limits[c]:.3g} m"
               for c in self.errors if not self.errors[c] <= self.limits[c]]
        if not self.energy_peak <= self.energy_limit:
            out.append(f"kinetic energy {self.energy_peak:.4g} J > {self.energy_limit:.4g} J")
        return out


def kinetic_energy(world):
    """Translational plus rotational kinetic energy of the dynamic bodies (J)."""
    dynamic = world.inv_mass > 0.0
    mass = 1.0 / world.inv_mass[dynamic]
    inertia = 1.0 / world.inv_inertia[dynamic]
    v2 = (world.vel[dynamic] ** 2).sum(axis=1)
    return float(0.5 * (mass * v2).sum() + 0.5 * (inertia * world.angvel[dynamic] ** 2).sum())


def rollout(scene, steps, checkpoints=CHECKPOINTS, solver=None):
    """Run `scene` from its initial state for `steps` steps with `solver` (None: its method)."""
    return record(World(scene, solver=solver), steps, checkpoints)


def record(world, steps, checkpoints=CHECKPOINTS):
    """Step an existing world `steps` times, recording a Trajectory (checkpoints count from now)."""
    wanted = {c for c in checkpoints if c <= steps}
    positions = {}
    energy = np.empty(steps)
    for k in range(1, steps + 1):
        world.step()
        energy[k - 1] = kinetic_energy(world)
        if k in wanted:
            positions[k] = world.pos.copy()
    return Trajectory(positions, energy)


def rollout_error(reference, test):
    """checkpoint -> max over bodies of the distance between the two rollouts' positions (m)."""
    out = {}
    for c, ref in reference.positions.items():
        if c in test.positions:
            d = np.hypot(*(test.positions[c] - ref).T)
            # A non-finite position is an unbounded error, not a NaN that compares false.
            out[c] = float(d.max()) if np.isfinite(d).all() else float("inf")
    return out


def perturbed(scene, distance=PERTURBATION, seed=PERTURBATION_SEED):
    """The scene with each body's initial position moved by `distance` in a seeded direction."""
    theta = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, len(scene.bodies))
    bodies = tuple(
        dataclasses.replace(b, position=(b.position[0] + distance * np.cos(t),
                                         b.position[1] + distance * np.sin(t)))
        for b, t in zip(scene.bodies, theta)
    )
    return dataclasses.replace(scene, bodies=bodies)


def _fewer_iterations(scene):
    if scene.iterations < 1:
        raise ValueError("the scene has no iteration to take away")
    return dataclasses.replace(scene, iterations=scene.iterations - 1)


def _more_iterations(scene):
    return dataclasses.replace(scene, iterations=scene.iterations + 1)


def _substeps(scene):
    return scene.solver.substeps


def _fewer_substeps(scene):
    if _substeps(scene) < 2:
        raise ValueError("the scene has no substep to take away")
    return dataclasses.replace(scene, solver=dataclasses.replace(scene.solver, substeps=_substeps(scene) - 1))


def _more_substeps(scene):
    return dataclasses.replace(scene, solver=dataclasses.replace(scene.solver, substeps=_substeps(scene) + 1))


# method -> the same scene with its solver one notch cheaper (METRICS.md §3: 9 iterations
# instead of 10; for soft-step, one substep fewer). A method registers its own here.
ONE_NOTCH_FEWER = {"box2d-lite": _fewer_iterations, "soft-step": _fewer_substeps}
# ... and one notch dearer (11 iterations), for the two-sided envelope (an option).
ONE_NOTCH_MORE = {"box2d-lite": _more_iterations, "soft-step": _more_substeps}


def one_notch_fewer(scene):
    try:
        return ONE_NOTCH_FEWER[scene.method](scene)
    except KeyError:
        raise ValueError(f"no 'one notch fewer' variant known for method {scene.method!r}") from None


def one_notch_more(scene):
    try:
        return ONE_NOTCH_MORE[scene.method](scene)
    except KeyError:
        raise ValueError(f"no 'one notch more' variant known for method {scene.method!r}") from None


def envelope(scene, steps=max(CHECKPOINTS), checkpoints=CHECKPOINTS, reference=None,
             seeds=(PERTURBATION_SEED,), two_sided=False):
    """The chaos envelope of `scene`'s analytic method at each checkpoint (METRICS.md §3).

    `reference` (the analytic rollout of `scene`, if already run) saves one rollout. `seeds`:
    the perturbation seeds whose rollouts bound the rounding part (the largest distance over
    them). METRICS.md's definition is one fixed seed, the default; on a chaotic scene one
    perturbed rollout is a single sample of how far rounding alone carries the engine, so
    the verdict flips with the seed, and several seeds give a better-posed envelope.
    `two_sided`: the solver part is the larger distance to one notch fewer and one notch
    more (9 and 11 iterations), so a solver's sensitivity is sampled on both sides of it.
    The defaults are METRICS.md's definition.
    """
    if isinstance(seeds, (int, np.integer)) or len(seeds) == 0:
        raise ValueError(f"seeds: must be a non-empty sequence of integers, got {seeds!r}")
    if reference is None:
        reference = rollout(scene, steps, checkpoints)
    rounding = None
    for seed in seeds:
        here = rollout_error(reference, rollout(perturbed(scene, seed=seed), steps, checkpoints))
        rounding = here if rounding is None else {c: max(rounding[c], here[c]) for c in here}
    solver = rollout_error(reference, rollout(one_notch_fewer(scene), steps, checkpoints))
    if two_sided:
        more = rollout_error(reference, rollout(one_notch_more(scene), steps, checkpoints))
        solver = {c: max(solver[c], more[c]) for c in solver}
    limit = {c: max(rounding[c], solver[c]) for c in rounding}
    return Envelope(limit, rounding, solver)


def tracks(reference, test, env):
    """Does `test` track `reference` within `env` (an Envelope)? METRICS.md §3's verdict."""
    errors = rollout_error(reference, test)
    missing = set(reference.positions) - set(errors)
    if missing:
        raise ValueError(f"test rollout lacks checkpoints {sorted(missing)}")
    limits = {c: max(ERROR_FLOOR, env.limit[c]) for c in errors}
    energy_limit = ENERGY_RATIO * float(reference.energy.max(initial=0.0))
    after = test.energy[ENERGY_FROM_STEP:]
    energy_peak = float(after.max()) if after.size else 0.0
    if not np.isfinite(after).all():
        energy_peak = float("inf")
    ok = all(errors[c] <= limits[c] for c in errors) and energy_peak <= energy_limit
    return Verdict(ok, errors, limits, energy_peak, energy_limit)


def copy_state(world, source):
    """Give `world` `source`'s state (bodies, arbiters with their warm starts, joints, step count):
    its next step starts from exactly the state `source.step()` would start from. The two worlds
    hold the same bodies; their methods and solvers may differ (teacher forcing, the zero-pass
    probe of `bench engine`)."""
    if source.sleep is not None or world.sleep is not None:
        raise ValueError("copy_state: scenes that sleep are not supported")
    for name in ("pos", "angle", "vel", "angvel"):
        getattr(world, name)[:] = getattr(source, name)
    world.set_flat_arbiters(source.flat_arbiters().copy())
    joints, src_joints = world.flat_joints(), source.flat_joints()
    if joints.shape == src_joints.shape:
        # In place: the same views stay valid, and no arrays are made per call.
        joints[:] = src_joints
    else:
        world.joints = source.joints  # the setter copies
    world.arbiter_awake = source.arbiter_awake.copy()
    world.joint_awake = source.joint_awake.copy()
    world.step_count = source.step_count
