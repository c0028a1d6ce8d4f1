"""The learned and hybrid solvers over `soft-step`, each running the whole substep loop in one
kernel call (docs/DESIGN.md, soft-step)."""
import numpy as np

from engine.solvers import soft_step
from learner import gate
from learner.case_budget import DEFAULT_PER_SECOND, best_offers
from learner.soft_features import METHOD, SoftFeatureSpec, feature_args, gravity_h, spec_of, teacher_options
from learner.soft_kernels import hybrid_substeps, learned_substeps
from learner.solvers import HybridSolver, check_members, step_stats


def substep_totals(world, learned=0, reasons=None):
    """A step's statistics, counted in arbiter solves (one per arbiter per substep)."""
    arb, substeps = world.arbiters, world.method.substeps
    return step_stats(substeps * arb.body1.shape[0], substeps * arb.count.sum(), learned=learned, reasons=reasons)


class SoftStepLearnedSolver:
    """Every awake arbiter's substep impulses from the model, clamped; for measurement only."""

    kind = name = "learned"

    def __init__(self, scene, model, members=None):
        """`members`: how many of the ensemble's members to average (default: the model's
        `learned_members`, else all), as for box2d-lite's learned solver."""
        if model is None or model.method != METHOD:
            raise ValueError("the learned solver over soft-step needs a soft-step model")
        self.model, self.model_version, self.spec = model, model.version, spec_of(model)
        self.members = check_members(model, members)

    def run_substeps(self, world, relax_passes):
        learned_substeps(*world.method.loop_args(world, relax_passes), feature_args(world, self.spec),
                         self.model.packed.args(), self.members)
        method = world.method
        method.substep = method.substeps - 1
        return substep_totals(world, learned=method.substeps * int(world.arbiter_awake.sum()))


class SoftStepHybridSolver(HybridSolver):
    """Per substep: learned where the gate trusts the model, the analytic soft solve for the rest
    (with the accepted impulses in place); relax stays the method's."""

    def __init__(self, scene, model=None, buffer=None, scene_label=None, threshold=None, velocity_cap=None,
                 cases_per_second=DEFAULT_PER_SECOND):
        super().__init__(scene, model, buffer=buffer, scene_label=scene_label, threshold=threshold,
                         velocity_cap=velocity_cap, cases_per_second=cases_per_second)
        # A soft-step model must carry the soft-step feature layout (spec_of raises otherwise).
        self.spec = spec_of(model) if model is not None and model.method == METHOD else SoftFeatureSpec()
        self._options_checked = (None, None, False)

    def _whole_world_reason(self, world):
        if world.scene.method != METHOD:
            return "method_mismatch"
        reason = super()._whole_world_reason(world)
        if reason is None:
            # The scene never changes under a world: compare its options once per scene and model.
            checked = self._options_checked
            if checked[0] is not world.scene or checked[1] is not self.model:
                same = teacher_options(world.scene) == self.model.info["soft_step"]["options"]
                self._options_checked = checked = (world.scene, self.model, same)
            if not checked[2]:
                return "out_of_domain"
        return reason

    def run_substeps(self, world, relax_passes):
        method = world.method
        substeps = method.substeps
        awake = world.arbiter_awake
        n_awake = int(awake.sum())
        reason = self._whole_world_reason(world)
        method.substep = substeps - 1
        if n_awake == 0 or reason in ("no_model", "method_mismatch") or (reason and self.buffer is None):
            # Nothing to model, or nothing to learn from: the plain analytic loop.
            soft_step.run_substeps(*world.method.loop_args(world, relax_passes))
            self.last_decisions = np.full(awake.shape[0], gate.OUT_OF_DOMAIN, dtype=np.int64)
            reasons = {reason: substeps * n_awake} if n_awake and reason else {}
            self._count(substeps * n_awake, 0, 0, reasons)
            self._end_step()
            return substep_totals(world, reasons=reasons)

        model = self.model
        use_model = reason is None  # out of the model's domain: features and labels only
        collect = self.buffer is not None
        gate_args = (use_model, model.packed.members, model.domain_lo, model.domain_hi, *self._limits(),
                     model.defer_neighbours)
        features, pk, scale, m_eff, codes, accept, label, tally = hybrid_substeps(
            *world.method.loop_args(world, relax_passes), feature_args(world, self.spec), collect,
            model.packed.args(), gate_args)
        self.last_decisions = codes[-1].copy()
        learned = int(tally[gate.ACCEPTED])
        if use_model:
            reasons = {name: int(tally[code]) for code, name in gate.REASONS.items() if code < tally.shape[0]}
        else:
            reasons = {reason: substeps * n_awake}
        self._count(substeps * n_awake, learned, 0, reasons)
        if collect:
            deferred = ~accept & awake[None, :]
            if deferred.any():
                arb = world.arbiters
                priority = np.where(codes[deferred] == gate.OUT_OF_DOMAIN, np.inf, 1.0)
                rows = best_offers(np.ones(priority.shape[0], np.bool_), priority, *self.budget.cut())
                # The step's substeps flattened, then only the rows offered copied.
                sub, row = np.divmod(np.flatnonzero(deferred.ravel())[rows], deferred.shape[1])
                arrays = (features[sub, row], pk[sub, row], label[sub, row], scale[sub, row], m_eff[sub, row],
                          arb.count[row], arb.friction[row], codes[sub, row])
                self.budget.offer(arrays, priority[rows],
                                  (gravity_h(world), METHOD, self.spec.key, self.scene_label, self.model_version,
                                   None if use_model else reason))
        self._end_step()
        return substep_totals(world, learned=learned, reasons=reasons)
