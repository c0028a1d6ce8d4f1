"""The contact solvers a World can use: analytic (a thin wrapper), learned and hybrid.

Both model-driven solvers first run the model's K cheap analytic iterations, take the
contact-frame features of every arbiter in one numba pass, and evaluate the ensemble once
over all arbiters of the step.

- `learned` accepts every prediction (clamped to the admissible set) and runs no further
  contact iterations; joints still get the remaining iterations (joints are never modelled).
- `hybrid` accepts a prediction only where the gate (learner/gate.py) trusts it; the deferred
  arbiters get the remaining `iterations - K` analytic passes with the accepted impulses in
  place, so a step that defers everything is exactly the analytic step. Deferred cases, with
  the impulses those passes give as their label, go to the online-training buffer.
  `threshold` and `velocity_cap` override the gate's calibrated uncertainty threshold and its
  velocity cap (the report sweeps both).
- `warm-start` takes every prediction (clamped) as the starting point of `iterations` (1 or 2)
  further analytic passes over every arbiter: the model's K cheap iterations, the network, then
  those passes (K + iterations passes in all, never the scene's full count).

Every `solve` returns {"arbiters", "contacts", "learned", "deferred", "deferral_reasons"}.
"""
from pathlib import Path

import numpy as np

from engine.integrate import integrate_velocities
from engine.methods import analytic_solver
from engine.solvers.adaptive import NOT_ADAPTIVE, AdaptiveSolver, masked_passes
from engine.solvers.box2d_lite import iterate
from learner import fused, gate, one_call
from learner.buffer import Cases
from learner.features import FeatureSpec, cheap_iterations, extract, gravity_dt, impulses, tolerance
from learner.impulses import apply_impulses, penetrating, touching_deferred

KINDS = ("analytic", "learned", "hybrid", "warm-start")
# The method whose iterations the feature pipeline runs; other methods are deferred whole.
FEATURE_METHOD = "box2d-lite"


def step_stats(arb, learned=0, reasons=None):
    return counted_stats(arb.body1.shape[0], arb.count.sum(), learned, reasons)


def counted_stats(n_arbiters, n_contacts, learned=0, reasons=None):
    """step_stats from the counts (a one-call step holds its arbiters flat)."""
    reasons = {name: int((reasons or {}).get(name, 0)) for name in gate.ALL_REASONS}
    return {"arbiters": int(n_arbiters), "contacts": int(n_contacts),
            "learned": int(learned), "deferred": int(sum(reasons.values())), "deferral_reasons": reasons}


class AnalyticSolver:
    """The scene's analytic method, reporting the same statistics as the learned solvers."""

    kind = name = "analytic"
    model_version = None

    def __init__(self, scene):
        self.inner = analytic_solver(scene)

    def solve(self, world):
        self.inner.solve(world)
        return step_stats(world.arbiters)


class LearnedSolver:
    """Every arbiter's impulses from the model; for measurement, not for safety."""

    kind = name = "learned"

    def __init__(self, scene, model, members=None):
        """`members`: how many of the ensemble's members to average (default: the model's
        `learned_members`, else all); the learned solver needs no spread, so fewer is cheaper."""
        if model is None:
            raise ValueError("the learned solver needs a model")
        self.model = model
        self.model_version = model.version
        self.spec = model.spec
        members = model.learned_members if members is None else int(members)
        if not 1 <= members <= model.members:
            raise ValueError(f"members must be from 1 to {model.members}, got {members}")
        self.members = members
        self._model_args = one_call.ModelArgs()

    def solve(self, world):
        arb = world.arbiters
        n = arb.body1.shape[0]
        k = self.spec.k_iterations
        remaining = max(world.iterations - k, 0)
        none = np.zeros(n, dtype=np.bool_)
        awake = world.arbiter_awake
        if awake.any():
            # K passes, features, the members' mean, clamp and apply: one compiled call.
            fused.learned_step(world, self.model.packed, self.spec, gravity_dt(world), self.members)
        else:
            remaining = world.iterations
        # Joints only: no arbiter is in the mask.
        if world.joints.body1.shape[0]:
            iterate(arb, world.joints, world.vel, world.angvel, world.inv_mass, world.inv_inertia,
                    remaining, world.accumulate_impulses, none, world.joint_awake)
        return step_stats(arb, learned=int(awake.sum()))

    def one_call_step(self, world, method):
        """The whole step in one kernel call (learner/one_call.py), for Box2DLiteMethod.whole_step;
        the same results as collide, pre-step, solve and integrate."""
        if type(self) is not LearnedSolver:
            return False, None  # a subclass may solve differently
        args, _ = self._model_args.get(world, self.spec, self.model.packed)
        fl, it, contacts = one_call.learned_step(method.step_inputs(world), world.iterations, args, self.members)
        n = world.set_flat_arbiters(fl, it)
        world.arbiter_awake = np.ones(n, dtype=np.bool_)
        return True, counted_stats(n, contacts, learned=n)


def apply_accepted(world, codes, accept, predicted, fallback, inadmissible):
    """Apply the accepted predictions; any that `inadmissible(accept)` flags go back to
    `fallback` (the impulses before) and are recoded INADMISSIBLE. Returns the final accept."""
    if not accept.any():
        return accept
    arb = world.arbiters
    apply_impulses(arb, accept, predicted, world.vel, world.angvel, world.inv_mass, world.inv_inertia)
    bad = inadmissible(accept)
    if bad.any():
        apply_impulses(arb, bad, fallback, world.vel, world.angvel, world.inv_mass, world.inv_inertia)
        codes[bad] = gate.INADMISSIBLE
        accept = accept & ~bad
    return accept


def reason_counts(codes, awake):
    """{reason name: count} over the awake arbiters' gate codes."""
    tally = np.bincount(codes[awake], minlength=len(gate.REASONS) + 1)
    return {name: int(tally[code]) for code, name in gate.REASONS.items()}


class HybridSolver:
    """Learned where the gate trusts the model, analytic everywhere else."""

    kind = name = "hybrid"

    def __init__(self, scene, model=None, buffer=None, scene_label=None, flush_steps=1, threshold=None,
                 velocity_cap=None):
        """`flush_steps`: deferred cases are appended to the buffer every this many steps (each
        append is one durable transaction); call flush() to write what is pending.
        `threshold`, `velocity_cap`: the gate's uncertainty threshold and velocity cap (m/s)
        (None: the model's calibrated ones)."""
        for name, value in (("threshold", threshold), ("velocity_cap", velocity_cap)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not value >= 0):
                raise ValueError(f"{name}: must be a number >= 0, got {value!r}")
        self.threshold = None if threshold is None else float(threshold)
        self.velocity_cap = None if velocity_cap is None else float(velocity_cap)
        self.model = model
        self.model_version = model.version if model is not None else None
        self.spec = model.spec if model is not None else FeatureSpec()
        self.buffer = buffer
        self.scene_label = scene_label if scene_label is not None else scene.name
        self.analytic = analytic_solver(scene)
        # With the scene's adaptive iterations the deferred arbiters' remaining passes freeze
        # as the analytic solve's would; the K cheap passes stay plain (the model's features).
        self._adaptive = self.analytic if isinstance(self.analytic, AdaptiveSolver) else None
        self.last_decisions = None  # per-arbiter gate codes of the last step, for measurement
        self._scene_checked = None
        self._scene_ok = False
        self.flush_steps = max(1, int(flush_steps))
        self._pending = []
        self._unflushed_steps = 0
        self._model_args = one_call.ModelArgs()

    def flush(self):
        """Append the pending deferred cases to the buffer; returns how many were stored."""
        if not self._pending or self.buffer is None:
            self._pending = []
            return 0
        batch = Cases.concat(self._pending)
        # On a failed commit (buffer.BufferUnavailable) the cases stay pending for the next flush.
        stored = self.buffer.append(batch)
        self._pending = []
        self._unflushed_steps = 0
        return stored

    def reset(self, world):
        self.flush()

    def _whole_world_reason(self, world):
        if self.model is None:
            return "no_model"
        if world.scene.method != self.model.method:
            return "method_mismatch"
        if self._scene_checked is not world.scene:
            # The scene never changes under a world: check its constants once.
            self._scene_ok = self.model.scene_in_domain(world)
            self._scene_checked = world.scene
        return None if self._scene_ok else "out_of_domain"

    def solve(self, world):
        arb = world.arbiters
        n = arb.body1.shape[0]
        # Sleeping arbiters (scenes with "sleep") are neither modelled nor solved.
        awake = world.arbiter_awake
        n_awake = int(awake.sum())
        reason = self._whole_world_reason(world)
        can_featurise = world.scene.method == FEATURE_METHOD and world.accumulate_impulses
        if n_awake == 0 or (reason is not None and (self.buffer is None or not can_featurise)):
            # Nothing to model, or nothing to learn from: the plain analytic step.
            inner = self.analytic.solve(world) or {}
            self.last_decisions = np.full(n, gate.OUT_OF_DOMAIN, dtype=np.int64)
            return self._frozen_stats(step_stats(arb, reasons={reason: n_awake} if n_awake else None),
                                      inner.get("frozen", 0))

        k = min(self.spec.k_iterations, world.iterations)
        g_dt = gravity_dt(world)
        if reason is None:
            # K passes, features, ensemble and the gate's checks: one compiled call.
            features, scale, m_eff, pk, codes, predicted = fused.hybrid_decide(
                world, self.model, self.model.packed, g_dt, self.threshold, self.velocity_cap)
        else:
            warm, previous = cheap_iterations(world, k)
            features, scale, m_eff = extract(world, warm, previous, self.spec, g_dt)
            pk = impulses(arb)
        if reason is None:
            accept = (codes == gate.ACCEPTED) & awake
            if self.model.defer_neighbours and accept.any():
                near = touching_deferred(arb, accept, world.inv_mass)
                codes[near] = gate.UNCERTAIN
                accept &= ~near
            tol = tolerance(predicted, m_eff, g_dt)
            accept = apply_accepted(world, codes, accept, predicted, pk,
                                    lambda mask: penetrating(arb, mask, tol, world.vel, world.angvel))
            counts = reason_counts(codes, awake)
        else:
            codes = np.full(n, gate.OUT_OF_DOMAIN, dtype=np.int64)
            accept = np.zeros(n, dtype=np.bool_)
            counts = {reason: n_awake}

        deferred = ~accept & awake
        _, frozen = masked_passes(arb, world.joints, world.vel, world.angvel, world.inv_mass, world.inv_inertia,
                                  world.iterations - k, world.accumulate_impulses, deferred, world.joint_awake,
                                  self._pass_args(world, k))
        self.last_decisions = codes
        if self.buffer is not None and can_featurise and deferred.any():
            self._collect(world, deferred, codes, reason, features, pk, impulses(arb), scale, m_eff, arb.count,
                          arb.friction, g_dt)
        self._count_step()
        return self._frozen_stats(step_stats(arb, learned=int(accept.sum()), reasons=counts), frozen)

    def _pass_args(self, world, done):
        """masked_passes' `adaptive` argument for the deferred passes, after `done` cheap ones."""
        return NOT_ADAPTIVE if self._adaptive is None else self._adaptive.pass_args(world, done)

    def _frozen_stats(self, stats, frozen):
        # Adaptive scenes also report the deferred arbiters frozen before the last pass.
        if self._adaptive is not None:
            stats["frozen"] = int(frozen)
        return stats

    def _collect(self, world, deferred, codes, reason, features, pk, label, scale, m_eff, count, friction, g_dt):
        """Queue the deferred arbiters' cases, labelled with the impulses the analytic passes gave."""
        if reason is None:
            names = REASON_NAMES[codes[deferred]]
        else:
            names = np.full(int(deferred.sum()), reason, dtype=object)
        self._pending.append(Cases(
            features=features[deferred], pk=pk[deferred], label=label[deferred],
            scale=scale[deferred], m_eff=m_eff[deferred], count=count[deferred].copy(),
            friction=friction[deferred].copy(), reason=names, g_dt=g_dt,
            method=world.scene.method, feature_spec=self.spec.key, scene=self.scene_label,
            model_version=self.model_version))

    def _count_step(self):
        # Flush every flush_steps steps that left cases pending.
        if self._pending:
            self._unflushed_steps += 1
            if self._unflushed_steps >= self.flush_steps:
                self.flush()

    def one_call_step(self, world, method):
        """The modelled step in one kernel call (learner/one_call.py), for Box2DLiteMethod.whole_step;
        the same results, decisions and buffer cases as collide, pre-step, solve and integrate.
        (False, None) when the gate has a whole-world reason to defer (the separate solve)."""
        if type(self) is not HybridSolver or self._whole_world_reason(world) is not None:
            return False, None
        model = self.model
        threshold = model.threshold if self.threshold is None else self.threshold
        cap = model.velocity_cap if self.velocity_cap is None else self.velocity_cap
        args, g_dt = self._model_args.get(world, self.spec, model.packed)
        k = min(self.spec.k_iterations, world.iterations)
        (fl, it, contacts, solved, codes, learned, tally, features, scale, m_eff, pk, label, count,
         friction, frozen) = one_call.hybrid_step(
            method.step_inputs(world), world.iterations, args, model.packed.members, model.domain_lo,
            model.domain_hi, float(threshold), float(cap), model.defer_neighbours, N_CODES,
            self._pass_args(world, k))
        n = world.set_flat_arbiters(fl, it)
        world.arbiter_awake = np.ones(n, dtype=np.bool_)
        if not solved:
            # No arbiters: the separate solve's own case (joints only), then integrate.
            stats = self.solve(world)
            integrate_velocities(world.pos, world.angle, world.vel, world.angvel, world.dt)
            return True, stats
        self.last_decisions = codes
        if self.buffer is not None and world.accumulate_impulses and learned < n:
            deferred = codes != gate.ACCEPTED
            self._collect(world, deferred, codes, None, features, pk, label, scale, m_eff, count, friction, g_dt)
        self._count_step()
        reasons = {name: int(tally[code]) for code, name in gate.REASONS.items()}
        return True, self._frozen_stats(counted_stats(n, contacts, learned=learned, reasons=reasons), frozen)


class WarmStartSolver:
    """The model's impulses as a warm start, then `iterations` analytic passes over every arbiter.

    The K cheap iterations and the prediction are the learned solver's; the passes then pull
    every prediction towards the analytic solution (each pass clamps, so the result is always
    admissible). Joints get the K cheap passes and these.
    """

    kind = name = "warm-start"

    def __init__(self, scene, model, iterations=1):
        if model is None:
            raise ValueError("the warm-start solver needs a model")
        if model.method != FEATURE_METHOD:
            raise ValueError(f"the warm-start solver runs {FEATURE_METHOD} passes; the model is for {model.method!r}")
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
            raise ValueError(f"iterations: must be an integer >= 0, got {iterations!r}")
        self.model = model
        self.model_version = model.version
        self.spec = model.spec
        self.iterations = int(iterations)
        self._model_args = one_call.ModelArgs()

    def solve(self, world):
        arb = world.arbiters
        awake = world.arbiter_awake
        if awake.any():
            warm, previous = cheap_iterations(world, self.spec.k_iterations)
            features, scale, _ = extract(world, warm, previous, self.spec)
            mean, _ = gate.predict(self.model, features, impulses(arb), scale, arb.count)
            apply_impulses(arb, awake, gate.clamp(mean, arb.friction), world.vel, world.angvel,
                           world.inv_mass, world.inv_inertia)
        iterate(arb, world.joints, world.vel, world.angvel, world.inv_mass, world.inv_inertia,
                self.iterations, world.accumulate_impulses, awake, world.joint_awake)
        return step_stats(arb, learned=int(awake.sum()))

    def one_call_step(self, world, method):
        """The step in two kernel calls around the NumPy ensemble (learner/one_call.py), for
        Box2DLiteMethod.whole_step; the same results as the separate calls."""
        if type(self) is not WarmStartSolver:
            return False, None
        s = method.step_inputs(world)
        # The ensemble runs in NumPy (model.forward): the kernels need only the feature spec.
        args, _ = self._model_args.get(world, self.spec, None)
        fl, it, features, scale, pk, count, friction = one_call.warm_start_features(s, args)
        n = world.set_flat_arbiters(fl, it)
        world.arbiter_awake = np.ones(n, dtype=np.bool_)
        predicted = pk
        if n:
            predicted = gate.clamp(gate.predict_mean(self.model, features, pk, scale, count), friction)
        one_call.warm_start_finish(s, fl, it, predicted, self.iterations)
        return True, counted_stats(n, count.sum(), learned=n)


# Gate code -> reason name (code 0, accepted, never reaches the buffer).
REASON_NAMES = np.array([""] + [gate.REASONS[c] for c in sorted(gate.REASONS)], dtype=object)
N_CODES = len(REASON_NAMES)


def make_solver(kind, scene, model=None, buffer=None, scene_label=None, **options):
    """A solver for World(scene, solver=...), or None for "analytic" (the world's own).

    `model` may be a ModelRegistry: the registry's model for the scene's method is used. A
    soft-step scene gets the soft-step solvers (learner/soft_step.py).

    `options` go to the solver: the hybrid's flush_steps (e.g. 30 to batch buffer writes; then
    call its flush() when a request is done) and threshold / velocity_cap (to move its gate), the
    learned solver's members, the warm-start solver's iterations (e.g. 2)."""
    if kind == "analytic":
        return None
    if hasattr(model, "load_for_method"):  # a ModelRegistry: its model for the scene's method
        model = model.load_for_method(scene.method)
    if scene.method == "soft-step" and kind in ("learned", "hybrid"):
        from learner import soft_step  # noqa: PLC0415 (it imports this module)

        if kind == "learned":
            return soft_step.SoftStepLearnedSolver(scene, model)
        return soft_step.SoftStepHybridSolver(scene, model, buffer=buffer, scene_label=scene_label, **options)
    if kind == "learned":
        return LearnedSolver(scene, model, **options)
    if kind == "hybrid":
        return HybridSolver(scene, model, buffer=buffer, scene_label=scene_label, **options)
    if kind == "warm-start":
        return WarmStartSolver(scene, model, **options)
    raise ValueError(f"unknown solver kind {kind!r} (known: {', '.join(KINDS)})")


def solver_for_cli(kind, scene, model_path=None):
    """For `hybrid-impulse replay --solver learned|hybrid`: the model at model_path or the shipped one."""
    from learner.defaults import default_model_dir
    from learner.model import load_model

    path = Path(model_path) if model_path else default_model_dir(scene.method)
    model = load_model(path) if path is not None and path.exists() else None
    if kind == "learned" and model is None:
        raise SystemExit(f"no model for method {scene.method!r}" + (f" at {path}" if path else ""))
    return make_solver(kind, scene, model=model)
