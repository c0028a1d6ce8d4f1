"""The learner for the `soft-step` method: teacher data per substep, features, learned and hybrid.

soft-step calls its contact solver once per substep (engine/solvers/__init__.py): the biased
soft solve of `world.method.passes` Gauss-Seidel passes (1, or 3 in a world with a high mass
ratio). There is no pass to spare for box2d-lite's K cheap iterations, so the base the model
corrects is the **isolated solve**: each arbiter's own soft solve, in the analytic kernel, as
if no other arbiter shared its bodies (every arbiter gets private copies of its two bodies, so
the batch is one kernel call). Where arbiters do not interact it is the teacher exactly; in
stacks the model learns what the neighbours solved before it change (Gauss-Seidel order).

Features (SoftFeatureSpec): learner/features.py's contact-frame block taken from the pre-solve
state, with `warm` = the impulses before the solve and `previous` = the isolated solve (so its
`dpk` columns hold pre-solve minus isolated impulses, `nb*_dp` the neighbours' isolated
changes, and `moved` is zero), its `separation` column replaced by the current separation and
its `bias_imp` column by the soft bias; then the soft-step columns below. Impulses are per
substep, so the tolerance's absolute term uses |g| h (h the substep) in place of |g| dt.

Teacher data (`hybrid-impulse train --rebuild-default --method soft-step` records it):
SoftTeacherRecorder is the analytic substep solve plus a snapshot; the trajectory is the plain
soft-step one. The hybrid (SoftStepHybridSolver) accepts, per substep, the confident in-domain
admissible predictions and passes the rest to `soft_step.solve_contacts(world, mask)`; relax
stays analytic. Deferred cases go to the online-training buffer as for box2d-lite.

Both solvers step through `run_substeps`: the method's whole substep loop with their solve, in
one numba call (learner/soft_fused.py); `solve()` is the same solve per substep in NumPy, kept
as the reference tests/test_soft_fused.py compares the kernels with.
"""
import functools
import time
from dataclasses import dataclass

import numba
import numpy as np

from engine.arbiters import Arbiters
from engine.catalog import scene_dict
from engine.scene import scene_from_dict
from engine.solvers import soft_step
from engine.hard_cases import SUITE, case_scene
from engine.world import World
from learner import gate, soft_fused
from learner.buffer import Cases
from learner.dataset import concat
from learner.datagen import launch_rows
from learner.features import COMPRESSORS, FeatureSpec, extract, gravity_dt_vector, impulses, tolerance
from learner.impulses import apply_impulses, touching_deferred
from learner.solvers import REASON_NAMES, HybridSolver, apply_accepted, reason_counts, step_stats
from learner.sweeps import BOMB_SCENES, training_launches

METHOD = "soft-step"
# The options a model's teacher depends on (and the position correction): a world whose
# soft-step options differ is out of the model's domain as a whole.
TEACHER_OPTIONS = tuple(k for k in soft_step.DEFAULTS if k not in ("speculative_distance", "speed_margin"))

ARBITER_EXTRA = ("mass_scale", "impulse_scale", "passes", "log10_soft_scale", "stack_depth")
SLOT_EXTRA = ("speculative", "soft_bias_imp", "iso_dn", "iso_dt", "iso_vn_imp")
N_BASE_ARBITER = 7    # features.py: arbiter block, then 14 per slot
N_BASE_SLOT = 14
SEPARATION, BIAS_IMP = 4, 13  # features.py slot columns replaced here


@dataclass(frozen=True)
class SoftFeatureSpec:
    """The soft-step feature layout. `k_iterations` is box2d-lite's field, always 0 here (kept
    so a model directory reads like any other: learner/model.py parses it)."""

    neighbours: bool = True
    k_iterations: int = 0

    @property
    def base(self):
        return FeatureSpec(k_iterations=0, neighbours=self.neighbours)

    @property
    def key(self):
        return f"soft-nb{int(self.neighbours)}-v1"

    @property
    def names(self):
        return (self.base.names + list(ARBITER_EXTRA)
                + [f"{name}[{c}]" for c in range(2) for name in SLOT_EXTRA])

    @property
    def size(self):
        return self.base.size + len(ARBITER_EXTRA) + 2 * len(SLOT_EXTRA)

    def to_dict(self):
        return {"kind": METHOD, "k_iterations": 0, "neighbours": self.neighbours}

    @classmethod
    def from_dict(cls, data):
        if data.get("kind") != METHOD:
            raise ValueError("not a soft-step feature spec")
        return cls(neighbours=bool(data["neighbours"]))


def gravity_h(world):
    """|g| h: the tolerance's absolute term for impulses of one substep."""
    return float(np.hypot(world.gravity[0], world.gravity[1]) * world.method.h)


def normal_speeds(arb, vel, angvel):
    """(A, 2) relative normal velocity at each contact slot (unused slots: whatever r holds)."""
    b1, b2 = arb.body1, arb.body2
    r1, r2 = arb.r1, arb.r2
    w1, w2 = angvel[b1][:, None], angvel[b2][:, None]
    dvx = (vel[b2, 0][:, None] - w2 * r2[:, :, 1]) - (vel[b1, 0][:, None] - w1 * r1[:, :, 1])
    dvy = (vel[b2, 1][:, None] + w2 * r2[:, :, 0]) - (vel[b1, 1][:, None] + w1 * r1[:, :, 0])
    return dvx * arb.normal[:, 0:1] + dvy * arb.normal[:, 1:2]


def isolated_solve(world, mask):
    """Each masked arbiter's soft solve of this substep alone: ((A, 4) impulses, (A, 2) normal
    speeds it leaves). The world is not touched: every arbiter solves on copies of its bodies."""
    arb, method = world.arbiters, world.method
    n = arb.body1.shape[0]
    own1 = np.arange(0, 2 * n, 2, dtype=np.int64)
    own2 = own1 + 1
    private = Arbiters(own1, own2, arb.count, arb.friction, arb.normal, arb.position,
                       arb.separation, arb.feature, arb.pn.copy(), arb.pt.copy(), arb.pnb,
                       arb.mass_n, arb.mass_t, arb.bias, arb.r1, arb.r2)
    bodies = np.empty(2 * n, dtype=np.int64)
    bodies[0::2], bodies[1::2] = arb.body1, arb.body2
    vel, angvel = world.vel[bodies], world.angvel[bodies]
    soft_step.plain_contact_passes(private, method.stage, vel, angvel, world.inv_mass[bodies],
                                   world.inv_inertia[bodies], method.use_bias, method.passes,
                                   method.block_solve, mask)
    return impulses(private), normal_speeds(private, vel, angvel)


def soft_bias(world):
    """(bias (A, 2) m/s, speculative (A, 2) bool) of each contact for the biased pass, exactly
    as the kernel's _coefficients (speculative: s / h; touching: soft push-out)."""
    stage, method = world.method.stage, world.method
    h, slop, max_push = stage.params[soft_step.H], stage.params[soft_step.SLOP], stage.params[soft_step.MAX_PUSH]
    sep = stage.separation
    speculative = sep > 0.0
    push = np.maximum(stage.bias_rate[:, None] * np.minimum(0.0, sep + slop), -max_push)
    if not method.use_bias:
        push = np.zeros_like(sep)
    return np.where(speculative, sep / h, push), speculative


@numba.njit(cache=True)
def stack_depth(body1, body2, inv_mass):
    """(A,) the tallest stack in each arbiter's island: the most contacts between a body and a
    static one (graph distance through arbiters), maximised over the bodies the island
    connects; a group touching nothing static counts 1.

    The gate needs it: soft-step at 4 substeps holds a 30-box column only while it is exactly
    symmetric (0.1 mm of sideways offset topples it), so no prediction error is small enough
    there; a model knows columns only as tall as it was trained on, and defers taller ones.
    """
    n, n_arb = inv_mass.shape[0], body1.shape[0]
    far = n + 1
    depth = np.full(n, far, dtype=np.int64)
    for i in range(n):
        if inv_mass[i] == 0.0:
            depth[i] = 0
    changed = True
    while changed:  # shortest paths from the static bodies (at most n rounds)
        changed = False
        for a in range(n_arb):
            b1, b2 = body1[a], body2[a]
            if depth[b1] + 1 < depth[b2]:
                depth[b2] = depth[b1] + 1
                changed = True
            if depth[b2] + 1 < depth[b1]:
                depth[b1] = depth[b2] + 1
                changed = True
    for i in range(n):
        if depth[i] == far:
            depth[i] = 1
    changed = True
    while changed:  # each island's largest depth, through its dynamic bodies
        changed = False
        for a in range(n_arb):
            b1, b2 = body1[a], body2[a]
            if inv_mass[b1] != 0.0 and inv_mass[b2] != 0.0 and depth[b1] != depth[b2]:
                depth[b1] = depth[b2] = max(depth[b1], depth[b2])
                changed = True
    out = np.empty(n_arb)
    for a in range(n_arb):
        b1, b2 = body1[a], body2[a]
        d1 = depth[b1] if inv_mass[b1] != 0.0 else 0
        d2 = depth[b2] if inv_mass[b2] != 0.0 else 0
        out[a] = max(d1, d2)
    return out


def soft_features(world, spec, mask):
    """(features (A, F), base prediction (A, 4), scale (A,), m_eff (A,), isolated normal speeds
    (A, 2)) of every arbiter for this substep's solve; masked arbiters only are solved."""
    arb, stage = world.arbiters, world.method.stage
    n = arb.body1.shape[0]
    g_h = gravity_h(world)
    pre = impulses(arb)
    p_iso, vn_iso = isolated_solve(world, mask)
    base, _, m_eff = extract(world, pre, p_iso, spec.base, g_h)
    scale = np.maximum(tolerance(p_iso, m_eff, g_h), 1e-12)
    used = np.arange(2)[None, :] < arb.count[:, None]
    bias, speculative = soft_bias(world)
    s = scale[:, None]
    for c in range(2):
        o = N_BASE_ARBITER + N_BASE_SLOT * c
        base[:, o + SEPARATION] = np.where(used[:, c], stage.separation[:, c], 0.0)
        base[:, o + BIAS_IMP] = np.where(used[:, c], np.arcsinh(bias[:, c] * arb.mass_n[:, c] / scale), 0.0)
    arbiter = np.column_stack([stage.mass_scale, stage.impulse_scale,
                               np.full(n, float(world.method.passes)), np.log10(scale),
                               stack_depth(arb.body1, arb.body2, world.inv_mass)])
    dn = np.arcsinh((p_iso[:, 0::2] - pre[:, 0::2]) / s)
    dt = np.arcsinh((p_iso[:, 1::2] - pre[:, 1::2]) / s)
    vn = np.arcsinh(vn_iso * arb.mass_n / s)
    slots = np.stack([speculative.astype(np.float64), np.arcsinh(bias * arb.mass_n / s), dn, dt, vn], axis=2)
    slots = np.where(used[:, :, None], slots, 0.0).reshape(n, 2 * len(SLOT_EXTRA))
    features = np.hstack([base, arbiter, slots])
    return features, p_iso, scale, m_eff, np.where(used, vn_iso, 0.0)


def approaching(arb, mask, tol, vel, angvel, vn_iso):
    """Masked arbiters with a contact approaching faster than the isolated soft solve leaves it
    by more than an impulse error of `tol` explains (tol / mass_n): the prediction pushed too
    little (soft contacts legitimately leave some approach, so the bound is the soft law's)."""
    vn = normal_speeds(arb, vel, angvel)
    used = np.arange(2)[None, :] < arb.count[:, None]
    slack = tol[:, None] / np.where(used, arb.mass_n, 1.0)
    short = (vn < vn_iso - slack) & used
    return short.any(axis=1) & mask


def teacher_options(scene):
    """The soft-step options (defaults filled in) and position correction the teacher used."""
    options = dict(soft_step.DEFAULTS)
    options.update({k: v for k, v in scene.solver.items() if k in soft_step.DEFAULTS})
    out = {k: options[k] for k in TEACHER_OPTIONS}
    out["position_correction"] = bool(scene.position_correction)
    return out


def spec_of(model):
    return SoftFeatureSpec.from_dict(model.info["features"])


# ------------------------------------------------------------------ the teacher


class SoftTeacherRecorder:
    """The analytic soft solve of each substep, recording every awake arbiter as it goes."""

    name = "soft-teacher-recorder"

    def __init__(self, spec):
        self.spec = spec
        self.rows = []

    def solve(self, world):
        arb, awake = world.arbiters, world.arbiter_awake
        if not awake.any():
            soft_step.solve_contacts(world)
            return None
        features, pk, scale, m_eff, _ = soft_features(world, self.spec, awake)
        warm = impulses(arb)
        soft_step.solve_contacts(world)
        keep = np.flatnonzero(awake)
        self.rows.append({
            "features": features[keep], "pk": pk[keep], "p_ref": impulses(arb)[keep],
            "warm": warm[keep], "scale": scale[keep], "m_eff": m_eff[keep],
            "friction": arb.friction[keep].copy(), "count": arb.count[keep].copy(),
            "step": np.full(keep.size, world.step_count + 1, dtype=np.int64),
            "g_dt": np.full(keep.size, gravity_h(world)),
        })
        return None


# Hard cases the default data includes (the rest of the suite stays held out).
TRAINED_HARD_CASES = ("tall_stack_20", "heavy_on_light_100", "heavy_plank_200", "bullet_50",
                      "overlap_25", "plates_5")

PRESETS = {
    # The shipped default soft-step model's data: about a minute to record.
    "default": {
        "steps": 180, "seed": 0, "max_rows": 1200,
        "families": {"scenario1": {"stride": 10}, "scenario2": {"stride": 20},
                     "scenario3": {"stride": 7}, "random_box": {"count": 6},
                     "random_stack": {"count": 6}},
        "hard_cases": list(TRAINED_HARD_CASES), "hard_steps": 300,
    },
    # A few launches, for tests.
    "tiny": {
        "steps": 60, "seed": 0, "max_rows": 400,
        "families": {"scenario1": {"stride": 40}, "scenario2": {"stride": 80}},
        "hard_cases": ["tall_stack_20"], "hard_steps": 60,
    },
}


def soft_launch_scene(launch, options=None):
    """A sweep launch (learner/sweeps.py) with the soft-step method."""
    data = scene_dict(launch.scene, dict(launch.params) or None)
    data["solver"] = {"method": METHOD, **(options or {})}
    return scene_from_dict(data)


def record(scene, steps, spec, launch_index, max_rows, rng):
    """The rows of one soft-step launch, subsampled (seeded) to at most max_rows."""
    recorder = SoftTeacherRecorder(spec)
    World(scene, solver=recorder).step(steps)
    if not recorder.rows:
        raise ValueError(f"{scene.name}: no contacts to record")
    return launch_rows(recorder.rows, launch_index, max_rows, rng)


def generate(recipe, spec=None, show_progress=False):
    """A Dataset (learner/dataset.py) of soft-step teacher rows from a recipe (see PRESETS)."""
    from engine.progress import progress

    spec = spec or SoftFeatureSpec()
    started = time.time()
    jobs = []  # (launch description, scene, steps)
    for family, options in recipe["families"].items():
        for launch in training_launches(family, stride=options.get("stride", 1),
                                        count=options.get("count", 0), seed=recipe["seed"]):
            jobs.append((launch.to_dict(), soft_launch_scene(launch), recipe["steps"]))
    by_label = {case.label: case for case in SUITE}
    for label in recipe.get("hard_cases", ()):
        case = by_label[label]
        jobs.append(({"family": "hard", "scene": label, "params": dict(case.params)},
                     case_scene(case, METHOD), recipe["hard_steps"]))
    rng = np.random.default_rng(recipe["seed"])
    parts, world = [], None
    for index, (_, scene, steps) in enumerate(progress(jobs, desc="datagen soft-step", enabled=show_progress)):
        constants = {"method": METHOD, "dt": scene.dt, "gravity": list(scene.gravity),
                     "iterations": scene.iterations, "soft_step": teacher_options(scene)}
        if world is not None and constants != world:
            raise ValueError(f"{scene.name}: world constants differ from the other launches")
        world = constants
        parts.append(record(scene, steps, spec, index, recipe.get("max_rows"), rng))
    manifest = {
        "format": "hybrid-impulse-dataset/1", "recipe": recipe, "launch_fraction": 1.0,
        "features": spec.to_dict(), "feature_names": spec.names, "method": METHOD, "world": world,
        "launches": [job[0] for job in jobs],
        "rows": int(sum(p["features"].shape[0] for p in parts)),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "seconds": round(time.time() - started, 1),
    }
    return concat(parts, manifest)


def train(data, config=None, seed=0, show_progress=True):
    """A soft-step model from a soft-step Dataset: learner/train.py's loop, gate calibration and
    per-family report, with the soft-step feature spec and teacher options recorded."""
    from learner.metrics import report_by_family
    from learner.train import dataset_rows, train_ensemble

    spec = SoftFeatureSpec.from_dict(data.manifest["features"])
    world = data.manifest["world"]
    train_idx, val_idx, test_idx = (data.rows(s, seed) for s in ("train", "val", "test"))
    info = {"data": {"recipe": data.manifest["recipe"], "rows": len(data),
                     "launches": len(data.manifest["launches"]), "split_seed": seed,
                     "created": data.manifest.get("created")},
            "soft_step": {"options": world["soft_step"], "tolerance": "absolute term |g| h (substep)",
                          "base": "isolated solve of each arbiter"}}
    model = train_ensemble(dataset_rows(data, train_idx), dataset_rows(data, val_idx), spec, config,
                           seed, show_progress=show_progress, info=info,
                           world={k: world[k] for k in ("method", "dt", "gravity", "iterations")})
    model.info["metrics"] = {"test_rows": report_by_family(model, dataset_rows(data, test_idx),
                                                           data.families()[test_idx])}
    return model


def rebuild_default(config=None, seed=0):
    """Regenerate the default data and rebuild learner/default_models/soft-step; returns
    (model, directory)."""
    from learner.defaults import install_default_model

    data = generate(PRESETS["default"], show_progress=True)
    model = train(data, {**DEFAULT_CONFIG, **(config or {})}, seed=seed)
    model.info["version"] = "soft-step-default"
    model.info["created"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    model.info["rebuild"] = "python -m cli.main train --rebuild-default --method soft-step"
    return model, install_default_model(model, METHOD)


# The shipped soft-step model's training configuration (learner.train.CONFIG plus these).
DEFAULT_CONFIG = {"hidden": [16, 16], "max_epochs": 25}


# ------------------------------------------------------------------ the solvers


def _loop_args(world, relax_passes):
    """soft_step.run_substeps' arguments, as SoftStepMethod.advance passes them."""
    method = world.method
    return (world.arbiters, world.joints, method.stage, world.pos, world.angle, world.vel, world.angvel,
            world.inv_mass, world.inv_inertia, world.gravity[0], world.gravity[1], method.substeps,
            method.use_bias, method.passes, relax_passes, method.block_solve, soft_step._body_awake(world),
            world.arbiter_awake, world.joint_awake)


@functools.lru_cache(maxsize=None)
def _spec_args(spec):
    """(neighbours, rounds, compressor code, base size) of a spec (size lists every name)."""
    base = spec.base
    return base.neighbours, base.rounds, COMPRESSORS[base.compress], base.size


def _feature_args(world, spec):
    """soft_fused.soft_features_kernel's feature arguments (stack depth: constant over a step)."""
    arb = world.arbiters
    neighbours, rounds, mode, n_base = _spec_args(spec)
    return (gravity_h(world), neighbours, rounds, mode, gravity_dt_vector(world), n_base,
            stack_depth(arb.body1, arb.body2, world.inv_mass))


def _substep_totals(arb, substeps, learned, reasons):
    """What step_stats of each substep sums to over the step (soft_step._add_stats)."""
    stats = step_stats(arb, learned=learned, reasons=reasons)
    stats["arbiters"] *= substeps
    stats["contacts"] *= substeps
    return stats



def _check_model(model):
    if model is not None and model.method == METHOD:
        spec_of(model)  # a soft-step model must carry the soft-step feature layout


class SoftStepLearnedSolver:
    """Every awake arbiter's substep impulses from the model, clamped; for measurement only."""

    kind = name = "learned"

    def __init__(self, scene, model, members=None):
        """`members`: how many of the ensemble's members to average (default: the model's
        `learned_members`, else all), as for box2d-lite's learned solver."""
        if model is None or model.method != METHOD:
            raise ValueError("the learned solver over soft-step needs a soft-step model")
        _check_model(model)
        self.model, self.model_version, self.spec = model, model.version, spec_of(model)
        members = getattr(model, "learned_members", model.members) if members is None else int(members)
        if not 1 <= members <= model.members:
            raise ValueError(f"members must be from 1 to {model.members}, got {members}")
        self.members = members

    def solve(self, world):
        arb, awake = world.arbiters, world.arbiter_awake
        if not awake.any():
            return step_stats(arb)
        features, pk, scale, _, _ = soft_features(world, self.spec, awake)
        out = self.model.forward(features)[:self.members] * gate.slot_mask(arb.count)[None]
        mean = pk + scale[:, None] * out.mean(axis=0)
        apply_impulses(arb, awake, gate.clamp(mean, arb.friction), world.vel, world.angvel,
                       world.inv_mass, world.inv_inertia)
        return step_stats(arb, learned=int(awake.sum()))

    def run_substeps(self, world, relax_passes):
        """The method's whole substep loop with this solve, in one compiled call
        (learner/soft_fused.py); returns the statistics the per-substep solves add up to."""
        arb, method = world.arbiters, world.method
        packed = self.model.packed
        soft_fused.learned_substeps(*_loop_args(world, relax_passes), *_feature_args(world, self.spec),
                                    packed.x_mean, packed.x_inv_std, packed.weights, packed.biases,
                                    packed.activation, self.members, packed.width)
        method.substep = method.substeps - 1
        n_awake = int(world.arbiter_awake.sum())
        return _substep_totals(arb, method.substeps, method.substeps * n_awake, {})


class SoftStepHybridSolver(HybridSolver):
    """Per substep: learned where the gate trusts the model, `solve_contacts(world, mask)` for
    the rest (with the accepted impulses in place); relax stays the method's.

    Statistics: `arbiters`, `contacts`, `learned` and `deferred` count arbiter solves and add up
    over the substeps of a step (soft_step sums numbers); `deferral_reasons` is the step's total
    (kept here, since the method does not sum nested dicts). `totals` adds up over the solver's
    life, for a bench's deferral rate.
    """

    def __init__(self, scene, model=None, buffer=None, scene_label=None, flush_steps=1, threshold=None,
                 velocity_cap=None):
        super().__init__(scene, model, buffer=buffer, scene_label=scene_label, flush_steps=flush_steps,
                         threshold=threshold, velocity_cap=velocity_cap)
        _check_model(model)
        self.spec = spec_of(model) if model is not None and model.method == METHOD else SoftFeatureSpec()
        self._step_reasons = {}
        self.totals = {"solves": 0, "learned": 0, "reasons": {name: 0 for name in gate.ALL_REASONS}}

    def _whole_world_reason(self, world):
        reason = super()._whole_world_reason(world)
        if reason is None:
            # The scene never changes under a world: compare its options once per scene and model.
            checked = getattr(self, "_options_checked", (None, None, False))
            if checked[0] is not world.scene or checked[1] is not self.model:
                same = teacher_options(world.scene) == self.model.info["soft_step"]["options"]
                self._options_checked = checked = (world.scene, self.model, same)
            if not checked[2]:
                return "out_of_domain"
        return reason

    def deferral_rate(self):
        return 1.0 - self.totals["learned"] / self.totals["solves"] if self.totals["solves"] else 0.0

    def _stats(self, world, learned, counts):
        arb = world.arbiters
        if world.method.substep == 0:
            self._step_reasons = {name: 0 for name in gate.ALL_REASONS}
        for name, value in counts.items():
            self._step_reasons[name] += value
            self.totals["reasons"][name] += value
        n_awake = int(world.arbiter_awake.sum())
        self.totals["solves"] += n_awake
        self.totals["learned"] += learned
        stats = step_stats(arb, learned=learned, reasons=counts)
        stats["deferral_reasons"] = dict(self._step_reasons)
        return stats

    def solve(self, world):
        arb = world.arbiters
        n = arb.body1.shape[0]
        awake = world.arbiter_awake
        n_awake = int(awake.sum())
        reason = self._whole_world_reason(world) if world.scene.method == METHOD else "method_mismatch"
        if n_awake == 0 or (reason is not None and self.buffer is None):
            # Nothing to model, or nothing to learn from: the plain analytic substep.
            soft_step.solve_contacts(world)
            self.last_decisions = np.full(n, gate.OUT_OF_DOMAIN, dtype=np.int64)
            return self._stats(world, 0, {reason: n_awake} if n_awake and reason else {})

        g_h = gravity_h(world)
        features, pk, scale, m_eff, vn_iso = soft_features(world, self.spec, awake)
        if reason is None:
            codes, predicted, _ = gate.decide(self.model, features, pk, scale, m_eff, arb.count,
                                              arb.friction, g_h, self.threshold, self.velocity_cap)
            accept = (codes == gate.ACCEPTED) & awake
            if self.model.defer_neighbours and accept.any():
                near = touching_deferred(arb, accept | ~awake, world.inv_mass)
                codes[near & accept] = gate.UNCERTAIN
                accept &= ~near
            # Inadmissible ones go back to the pre-solve impulses; the analytic solve takes them over.
            tol = tolerance(predicted, m_eff, g_h)
            accept = apply_accepted(world, codes, accept, predicted, impulses(arb),
                                    lambda mask: approaching(arb, mask, tol, world.vel, world.angvel, vn_iso))
            counts = reason_counts(codes, awake)
        else:
            codes = np.full(n, gate.OUT_OF_DOMAIN, dtype=np.int64)
            accept = np.zeros(n, dtype=np.bool_)
            counts = {reason: n_awake}

        deferred = ~accept & awake
        soft_step.solve_contacts(world, deferred)
        self.last_decisions = codes
        if self.buffer is not None and deferred.any():
            names = REASON_NAMES[codes[deferred]] if reason is None else np.full(int(deferred.sum()), reason, dtype=object)
            self._pending.append(Cases(
                features=features[deferred], pk=pk[deferred], label=impulses(arb)[deferred],
                scale=scale[deferred], m_eff=m_eff[deferred], count=arb.count[deferred].copy(),
                friction=arb.friction[deferred].copy(), reason=names, g_dt=g_h, method=METHOD,
                feature_spec=self.spec.key, scene=self.scene_label, model_version=self.model_version))
        if self._pending and world.method.substep == world.method.substeps - 1:
            self._unflushed_steps += 1
            if self._unflushed_steps >= self.flush_steps:
                self.flush()
        return self._stats(world, int(accept.sum()), counts)

    def run_substeps(self, world, relax_passes):
        """The method's whole substep loop with this solve, in one compiled call
        (learner/soft_fused.py): the same arithmetic as solve() per substep, the same statistics,
        decisions and buffer rows (one batch per step instead of one per substep)."""
        arb, method = world.arbiters, world.method
        n, substeps = arb.body1.shape[0], method.substeps
        awake = world.arbiter_awake
        n_awake = int(awake.sum())
        reason = self._whole_world_reason(world) if world.scene.method == METHOD else "method_mismatch"
        method.substep = substeps - 1
        if n_awake == 0 or (reason is not None and self.buffer is None):
            # Nothing to model, or nothing to learn from: the plain analytic loop.
            soft_step.run_substeps(*_loop_args(world, relax_passes))
            self.last_decisions = np.full(n, gate.OUT_OF_DOMAIN, dtype=np.int64)
            counts = {reason: n_awake} if n_awake and reason else {}
            return self._step_totals(arb, substeps, n_awake, 0, {k: v * substeps for k, v in counts.items()})

        model = self.model
        if model is None or model.method != METHOD:
            # No soft-step weights to run the kernel with (rare: a buffer but no soft-step
            # model): solve() per substep.
            return method._substep_loop(world, relax_passes)
        use_model = reason is None  # out of the model's domain: features and labels only
        packed = model.packed
        threshold = model.threshold if self.threshold is None else self.threshold
        cap = model.velocity_cap if self.velocity_cap is None else self.velocity_cap
        weights = (packed.x_mean, packed.x_inv_std, packed.weights, packed.biases, packed.activation,
                   packed.members, packed.width, model.domain_lo, model.domain_hi, float(threshold),
                   float(cap), model.defer_neighbours)
        collect = self.buffer is not None
        features, pk, scale, m_eff, codes, accept, label, tally = soft_fused.hybrid_substeps(
            *_loop_args(world, relax_passes), *_feature_args(world, self.spec), use_model, collect, *weights)
        self.last_decisions = codes[-1].copy()
        learned = int(tally[gate.ACCEPTED])
        if use_model:
            counts = {name: int(tally[code]) for code, name in gate.REASONS.items()}
        else:
            counts = {reason: substeps * n_awake}
        deferred = ~accept & awake[None, :] if collect else None
        if collect and deferred.any():
            names = REASON_NAMES[codes[deferred]] if use_model else np.full(int(deferred.sum()), reason, dtype=object)
            self._pending.append(Cases(
                features=features[deferred], pk=pk[deferred], label=label[deferred], scale=scale[deferred],
                m_eff=m_eff[deferred], count=np.broadcast_to(arb.count, deferred.shape)[deferred].copy(),
                friction=np.broadcast_to(arb.friction, deferred.shape)[deferred].copy(), reason=names,
                g_dt=gravity_h(world), method=METHOD, feature_spec=self.spec.key, scene=self.scene_label,
                model_version=self.model_version))
        if self._pending:
            self._unflushed_steps += 1
            if self._unflushed_steps >= self.flush_steps:
                self.flush()
        return self._step_totals(arb, substeps, n_awake, learned, counts)

    def _step_totals(self, arb, substeps, n_awake, learned, counts):
        """_stats over a whole step: what the per-substep statistics add up to."""
        self._step_reasons = {name: 0 for name in gate.ALL_REASONS}
        for name, value in counts.items():
            self._step_reasons[name] += value
            self.totals["reasons"][name] += value
        self.totals["solves"] += substeps * n_awake
        self.totals["learned"] += learned
        stats = _substep_totals(arb, substeps, learned, counts)
        stats["deferral_reasons"] = dict(self._step_reasons)
        return stats


__all__ = ["SoftFeatureSpec", "SoftTeacherRecorder", "SoftStepHybridSolver", "SoftStepLearnedSolver",
           "generate", "train", "rebuild_default", "soft_features", "BOMB_SCENES"]
