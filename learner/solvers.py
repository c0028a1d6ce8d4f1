"""The contact solvers a World can use besides the analytic one: learned, hybrid, warm-start
(docs/DESIGN.md, the learner's solvers)."""
import numpy as np

from engine.carried import carried_keys, carried_value
from engine.integrate import integrate_velocities
from engine.methods import analytic_solver
from engine.solvers.adaptive import AdaptiveSolver
from engine.solvers.certified import CERTIFICATE
from engine.solvers.passes import PLAIN
from learner import gate
from learner.case_budget import DEFAULT_PER_SECOND, CaseBudget
from learner.features import FeatureArgs, FeatureSpec
from learner.learned_step import hybrid_solve, hybrid_step, learned_solve, learned_step, offer_fields

KINDS = ("analytic", "learned", "hybrid", "warm-start")
# The method whose passes the feature pipeline runs; other methods get their own solvers.
FEATURE_METHOD = "box2d-lite"
# A kept answer as many arbiters (or fewer) from a deferred one as there are remaining passes is
# deferred too (-1; 2 at K = 8): each remaining pass carries the change one arbiter further.
NEAR_HOPS = -1
# An island whose network answers all fail the certificate this many steps in a row, while its
# arbiters barely change (learned_step.barely_changed), skips the network; it tries again every
# RETRY_EVERY steps.
SKIP_AFTER = 8
RETRY_EVERY = 30
# hybrid_solve's `cut` for a world without a buffer: offer nothing.
NO_OFFERS = (np.inf, 0)


_NO_REASONS = dict.fromkeys(gate.ALL_REASONS, 0)


def step_stats(n_arbiters, n_contacts, learned=0, converged=0, reasons=None):
    counts = _NO_REASONS.copy()
    for name, value in (reasons or {}).items():
        if name in counts:
            counts[name] = int(value)
    return {"arbiters": int(n_arbiters), "contacts": int(n_contacts), "learned": int(learned),
            "converged": int(converged), "deferred": sum(counts.values()), "deferral_reasons": counts}


def world_stats(world, **counts):
    arb = world.arbiters
    return step_stats(arb.body1.shape[0], arb.count.sum(), **counts)


def _check_model(model, method=FEATURE_METHOD):
    if model is None:
        raise ValueError("this solver needs a model")
    if model.method != method:
        raise ValueError(f"the model is for {model.method!r}, not {method!r}")


def check_members(model, members):
    members = model.learned_members if members is None else int(members)
    if not 1 <= members <= model.members:
        raise ValueError(f"members must be from 1 to {model.members}, got {members}")
    return members


class LearnedSolver:
    """Every arbiter's impulses from the model; for measurement, not for safety."""

    kind = name = "learned"
    passes_after = 0

    def __init__(self, scene, model, members=None):
        """`members`: how many of the ensemble's members to average (default: the model's
        `learned_members`, else all); the learned solver needs no spread, so fewer is cheaper."""
        _check_model(model)
        self.model, self.model_version, self.spec = model, model.version, model.spec
        self.members = check_members(model, members)
        self._features = FeatureArgs()

    def _iterations(self, world):
        return world.iterations

    def solve(self, world):
        awake = world.arbiter_awake
        learned_solve(world.arbiters, world.joints, world.bodies, self._iterations(world), world.accumulate_impulses,
                      awake, world.joint_awake, self._features.get(world, self.spec), self.model.packed.args(),
                      self.members, self.passes_after)
        return world_stats(world, learned=int(awake.sum()))

    def whole_step(self, world, method):
        store, contacts = learned_step(method.step_inputs(world), self._iterations(world),
                                        self._features.get(world, self.spec), self.model.packed.args(), self.members,
                                        self.passes_after)
        n = world.set_flat_arbiters(store)
        return step_stats(n, contacts, learned=n)


class WarmStartSolver(LearnedSolver):
    """The model's impulses as a warm start, then `iterations` analytic passes over every arbiter
    (K + iterations passes in all)."""

    kind = name = "warm-start"

    def __init__(self, scene, model, iterations=1, members=None):
        _check_model(model)
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
            raise ValueError(f"iterations: must be an integer >= 0, got {iterations!r}")
        super().__init__(scene, model, model.members if members is None else members)
        self.passes_after = int(iterations)

    def _iterations(self, world):
        return self.spec.k_iterations  # the cheap passes only; the passes after come instead


class HybridSolver:
    """Certified answers where they exist, analytic passes everywhere else (docs/DESIGN.md, the hybrid)."""

    kind = name = "hybrid"

    def __init__(self, scene, model=None, buffer=None, scene_label=None, threshold=None, velocity_cap=None,
                 certificate=CERTIFICATE, cases_per_second=DEFAULT_PER_SECOND, hops=NEAR_HOPS):
        """The cases of each simulated second go to the buffer's writer thread when the second
        ends; flush() hands over what is due and waits until all is durable (the service calls
        it before it answers). A failed write surfaces at flush(), never inside a step.
        `threshold`, `velocity_cap`: the ensemble checks (None: the model's calibrated ones;
        infinity switches one off).
        `certificate`: the certificate's tolerance, in units of METRICS.md's absolute part;
        `hops`: how far from a deferred arbiter a kept answer is deferred too (NEAR_HOPS; -1:
        as many arbiters as there are remaining passes).
        `cases_per_second`: the world's buffer budget per simulated second."""
        for name, value in (("threshold", threshold), ("velocity_cap", velocity_cap), ("certificate", certificate)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not value >= 0):
                raise ValueError(f"{name}: must be a number >= 0, got {value!r}")
        self.threshold = None if threshold is None else float(threshold)
        self.velocity_cap = None if velocity_cap is None else float(velocity_cap)
        self.certificate = float(certificate)
        if hops != int(hops) or hops < -1:
            raise ValueError(f"hops: must be a whole number >= -1, got {hops!r}")
        self.hops = int(hops)
        self.model = model
        self.model_version = model.version if model is not None else None
        self.spec = model.spec if model is not None else FeatureSpec()
        self.buffer = buffer
        self.scene_label = scene_label if scene_label is not None else scene.name
        self.analytic = analytic_solver(scene)
        # With the scene's adaptive iterations the deferred arbiters' remaining passes freeze
        # as the analytic solve's would; the K cheap passes stay plain (the model's features).
        self._adaptive = self.analytic if isinstance(self.analytic, AdaptiveSolver) else None
        self.budget = CaseBudget(cases_per_second, scene.dt)
        self._writes = []  # (batch, Future) handed to the buffer's writer, not yet confirmed
        self.last_decisions = None  # per-arbiter gate codes of the last step, for measurement
        self.totals = {"solves": 0, "learned": 0, "converged": 0, "reasons": {name: 0 for name in gate.ALL_REASONS}}
        self._scene_checked = None
        self._scene_ok = False
        self._features = FeatureArgs()
        self._islands = None
        self._meta = None
        self._gates = {}

    # ---------------------------------------------------------------- buffer

    def flush(self):
        """Write every case due and wait until all this world's writes are durable; returns how
        many new rows were stored. Cases of a failed write (buffer.BufferUnavailable) stay
        pending for the next flush, and the first error is raised."""
        if self.buffer is None:
            self.budget.take()
            return 0
        self._submit()
        writes, self._writes = self._writes, []
        stored, error = 0, None
        for batch, future in writes:
            try:
                stored += future.result()
            except Exception as exc:  # noqa: BLE001 (kept and raised below)
                self.budget.keep(batch)
                error = error or exc
        if error is not None:
            raise error
        return stored

    def _submit(self):
        """Hand the cases due to the buffer's writer thread (no waiting)."""
        batch = self.budget.take()
        if batch is not None:
            self._writes.append((batch, self.buffer.submit(batch)))

    def pending_cases(self):
        return self.budget.pending() + sum(len(batch) for batch, _ in self._writes)

    def reset(self, world):
        self.flush()
        self._islands = None

    # ------------------------------------------------------------------ gate

    def _whole_world_reason(self, world):
        # A certified scene has no learned start worth its call (docs/notes/2026-12-25-learned-start.md):
        # its hybrid is the certified solve, every arbiter deferred.
        if self.model is None or getattr(world.scene.solver, "certify", False):
            return "no_model"
        if world.scene.method != self.model.method or world.scene.method != FEATURE_METHOD:
            return "method_mismatch"
        if self._scene_checked is not world.scene:
            # The scene never changes under a world: check its constants once.
            self._scene_ok = self.model.scene_in_domain(world)
            self._scene_checked = world.scene
        return None if self._scene_ok else "out_of_domain"

    def _limits(self):
        """(uncertainty threshold, velocity cap): the solver's overrides, else the model's."""
        model = self.model
        return (float(model.threshold if self.threshold is None else self.threshold),
                float(model.velocity_cap if self.velocity_cap is None else self.velocity_cap))

    def _gate(self, use_model):
        """hybrid_solve's `gate` argument (built once per setting)."""
        if use_model not in self._gates:
            model = self.model
            self._gates[use_model] = (use_model, model.packed.members, model.domain_lo, model.domain_hi,
                                      *self._limits(), self.certificate, self.hops, SKIP_AFTER, RETRY_EVERY)
        return self._gates[use_model]

    def _island_state(self, world):
        if self._islands is None or self._islands[0].shape[0] != world.n_bodies:
            self._islands = (np.zeros(world.n_bodies, np.int64), np.zeros(world.n_bodies, np.int64))
        return self._islands

    def _pass_args(self, world):
        """masked_passes' `adaptive` argument for the deferred passes, after the K cheap ones."""
        if self._adaptive is None:
            return PLAIN
        return self._adaptive.pass_plan(world, min(self.spec.k_iterations, world.iterations))

    def _plain(self, world, reason):
        """The analytic solve, every awake arbiter deferred for `reason`."""
        inner = self.analytic.solve(world) or {}
        n = world.arbiters.body1.shape[0]
        n_awake = int(world.arbiter_awake.sum())
        self.last_decisions = np.full(n, gate.OUT_OF_DOMAIN, dtype=np.int64)
        self._count(n_awake, 0, 0, {reason: n_awake})
        stats = world_stats(world, reasons={reason: n_awake} if n_awake else None)
        # The certified solve's counts ride along (passes run, arbiters left uncertified).
        stats.update({key: inner[key] for key in ("passes", "uncertified") if key in inner})
        return self._with_frozen(stats, inner.get("frozen", 0))

    def solve(self, world):
        reason = self._whole_world_reason(world)
        if reason in ("no_model", "method_mismatch") or not world.accumulate_impulses:
            return self._plain(world, reason or "out_of_domain")
        result = hybrid_solve(world.arbiters, world.joints, world.bodies, world.iterations, True, world.arbiter_awake,
                              world.joint_awake, self._features.get(world, self.spec), self.model.packed.args(),
                              self._gate(reason is None), self._island_state(world), self._pass_args(world),
                              self._cut())
        return self._finish(world, world.contact_count, reason, *result)

    def whole_step(self, world, method):
        reason = self._whole_world_reason(world)
        if reason in ("no_model", "method_mismatch") or not world.accumulate_impulses:
            method.collide_phase(world)
            stats = self._plain(world, reason or "out_of_domain")
            integrate_velocities(world.bodies, world.dt)
            return stats
        store, contacts, *result = hybrid_step(
            method.step_inputs(world), world.iterations, self._features.get(world, self.spec),
            self.model.packed.args(), self._gate(reason is None), self._island_state(world),
            self._pass_args(world), self._cut())
        world.set_flat_arbiters(store)
        return self._finish(world, contacts, reason, *result)

    def _cut(self):
        """hybrid_solve's `cut`: nothing is offered without a buffer."""
        return self.budget.cut() if self.buffer is not None else NO_OFFERS

    def _finish(self, world, contacts, reason, codes, tally, offers, frozen):
        """Statistics, decisions and buffer cases of a hybrid step (hybrid_solve's results; `tally`
        counts the awake arbiters' codes)."""
        self.last_decisions = codes
        tally = tally.tolist()
        learned, converged = tally[gate.ACCEPTED], tally[gate.CONVERGED]
        reasons = {name: tally[code] for code, name in gate.REASONS.items()}
        if reason is not None:
            # Outside the model's scene-wide domain the network never ran: one reason for all.
            reasons = {reason: sum(reasons.values())}
        self._count(sum(tally), learned, converged, reasons)
        if self.buffer is not None and offers.shape[0]:
            arrays, priority = offer_fields(offers)
            self.budget.offer(arrays, priority, self._case_meta(world, reason))
        self._end_step()
        return self._with_frozen(step_stats(codes.shape[0], contacts, learned=learned, converged=converged,
                                            reasons=reasons), frozen)

    def _case_meta(self, world, reason=None):
        """The Cases metadata of this world's deferred cases (budget.offer's `meta`)."""
        g_dt = self._features.get(world, self.spec)[1]
        if self._meta is None or self._meta[0] != g_dt or self._meta[5] != reason:
            self._meta = (g_dt, world.scene.method, self.spec.key, self.scene_label, self.model_version, reason)
        return self._meta

    def _end_step(self):
        if self.budget.end_step() and self.buffer is not None:
            self._submit()

    def _count(self, solves, learned, converged, reasons):
        totals = self.totals
        totals["solves"] += solves
        totals["learned"] += learned
        totals["converged"] += converged
        for name, value in reasons.items():
            totals["reasons"][name] += value

    def _with_frozen(self, stats, frozen):
        # Adaptive scenes also report the deferred arbiters frozen before the last pass.
        if self._adaptive is not None:
            stats["frozen"] = int(frozen)
        return stats

    # ------------------------------------------------------------ carried state (engine/carried.py)

    def carried_state(self):
        """What the next step reads of this solver: each island's skip streak and arbiter count,
        per body (empty before the first step)."""
        empty = np.zeros(0, np.int64)
        streak, size = self._islands if self._islands is not None else (empty, empty)
        return {"island_streak": streak.copy(), "island_size": size.copy()}

    def restore_carried_state(self, state):
        """Put back carried_state's arrays, each checked first (SnapshotError names the key)."""
        carried_keys(state, ("island_streak", "island_size"))
        streak = carried_value(state, "island_streak", np.int64, (None,), minimum=0)
        size = carried_value(state, "island_size", np.int64, streak.shape, minimum=0)
        self._islands = (streak.copy(), size.copy()) if streak.shape[0] else None
