"""How many substeps a soft-step step takes, and what follows from them (docs/DESIGN.md, soft-step).

A soft contact resists a tilt with a stiffness set by its bodies' inertia, not by its load, and
its spring rate is capped by the substep rate, so each step takes the fewest substeps whose
springs hold its stacks (required_stiffness) and keep its joints from stretching.
"""
import math

import numba
import numpy as np

# The margin on required_stiffness's estimates: a column's Rayleigh bound is not its exact
# buckling load, and a contact sinking to the slop and the sag limit must stay shallow.
STIFFNESS_SAFETY = 4.0
SAG_FRACTION = 0.1
JOINT_STRETCH = 0.05  # m: the most all joints together may stretch under their loads
NEED_DECAY = 0.99  # per step: a need falls to a third in 110 steps (1.8 s at 60 Hz)

# The scene's soft-step options as the kernels read them (SoftStepMethod.constants): one float64
# array, flags 1.0 or 0.0, a spring rate left to the method -1.0.
(SUBSTEPS, MAX_SUBSTEPS, CONTACT_HERTZ, CONTACT_ZETA, JOINT_HERTZ, JOINT_ZETA, MAX_PUSH_SPEED, LINEAR_SLOP,
 ITERATIONS, RELAX_ITERATIONS, HEAVY_MASS_RATIO, HEAVY_ITERATIONS, HEAVY_RELAX_ITERATIONS, RECOVERY_ITERATIONS,
 RECOVERY_RELAX_ITERATIONS, JOINT_MASS_RATIO, SPECULATIVE_DISTANCE, SPEED_MARGIN, SWEEP, BLOCK_SOLVE, USE_BIAS,
 ADAPTIVE, ADAPTIVE_MIN, ADAPTIVE_FACTOR, ADAPTIVE_RELATIVE) = range(25)
N_CONSTANTS = 25


@numba.njit(cache=True)
def soft_coefficients(hertz, damping_ratio, h):
    """(bias_rate, mass_scale, impulse_scale) of a spring of `hertz` and `damping_ratio`."""
    if hertz == 0.0:
        return 0.0, 1.0, 0.0  # rigid
    omega = 2.0 * math.pi * hertz
    a1 = 2.0 * damping_ratio + h * omega
    a2 = h * omega * a1
    a3 = 1.0 / (1.0 + a2)
    return omega / a1, a2 * a3, a3


@numba.njit(cache=True)
def contact_hertz(constants, substeps, dt):
    """The contact spring's frequency at `substeps`: Box2D v3 keeps it at most a quarter of the
    substep rate."""
    rate = 0.25 * substeps / dt
    hertz = constants[CONTACT_HERTZ]
    return rate if hertz < 0.0 else min(hertz, rate)


@numba.njit(cache=True)
def substep_settings(constants, substeps, dt):
    """What follows from the substep count: (h, contact_soft, static_soft, joint_soft, params),
    the three springs' soft coefficients as (3,) arrays and params as Stage.params."""
    h = dt / substeps
    hertz = contact_hertz(constants, substeps, dt)
    zeta = constants[CONTACT_ZETA]
    # Contacts against static bodies are twice as stiff (Box2D v3).
    contact_soft = np.array(soft_coefficients(hertz, zeta, h))
    static_soft = np.array(soft_coefficients(2.0 * hertz, zeta, h))
    joint_hertz = 2.0 * hertz if constants[JOINT_HERTZ] < 0.0 else constants[JOINT_HERTZ]
    joint_soft = np.array(soft_coefficients(joint_hertz, constants[JOINT_ZETA], h))
    return h, contact_soft, static_soft, joint_soft, np.array([h, constants[MAX_PUSH_SPEED], constants[LINEAR_SLOP]])


@numba.njit(cache=True)
def required_stiffness(body1, body2, count, normal, pn, half, angle, inv_mass, inv_inertia, h, g, sag_fraction):
    """The contact stiffness omega^2 (1/s^2) this step's stacks need, from the normal impulses
    of the last substep (length h) and the weights (gravity g): the larger of the columns' and
    the sag's bounds (docs/DESIGN.md, soft-step)."""
    n = inv_mass.shape[0]
    supports = np.zeros(n, dtype=np.int64)
    support = np.full(n, -1, dtype=np.int64)
    load = np.zeros(body1.shape[0])
    need = 0.0
    # A resting load is at most the weight of every dynamic body; an impact's is not resting.
    heaviest_load = 0.0
    for b in range(n):
        if inv_mass[b] != 0.0:
            heaviest_load += g / inv_mass[b]
    for a in range(body1.shape[0]):
        ny = normal[a, 1]
        if count[a] == 0 or abs(ny) < 0.7:
            continue
        upper, lower = (body2[a], body1[a]) if ny > 0.0 else (body1[a], body2[a])
        if inv_mass[upper] == 0.0:
            continue
        total = 0.0
        for c in range(count[a]):
            total += pn[a, c]
        load[a] = min(total / h * abs(ny), heaviest_load)
        supports[upper] += 1
        support[upper] = a
        thinner = 1e9
        for b in (upper, lower):
            if inv_mass[b] != 0.0:
                thinner = min(thinner, 2.0 * min(half[b, 0], half[b, 1]))
        stiff = 4.0 if inv_mass[lower] == 0.0 else 1.0
        need = max(need, load[a] * (inv_mass[upper] + inv_mass[lower]) / (stiff * sag_fraction * thinner))
    top = supports == 1
    for b in range(n):
        if supports[b] == 1:
            a = support[b]
            below = body1[a] if body2[a] == b else body2[a]
            top[below] = False
    for b in range(n):
        if not top[b]:
            continue
        # Walk the chain of single supports down from this top; k counts joints from the base.
        length = 0
        j = b
        while supports[j] == 1 and length < n:
            a = support[j]
            j = body1[a] if body2[a] == j else body2[a]
            length += 1
            if inv_mass[j] == 0.0:
                break
        # Per joint from the base: the height of the body on it, its load, its tilt stiffness.
        height = np.empty(length)
        force = np.empty(length)
        stiffness = np.empty(length)
        weight = 0.0  # of the chain's bodies above the joint, in case the impulses lag
        j = b
        for k in range(length - 1, -1, -1):
            a = support[j]
            below = body1[a] if body2[a] == j else body2[a]
            c, s = abs(np.cos(angle[j])), abs(np.sin(angle[j]))
            height[k] = 2.0 * (c * half[j, 1] + s * half[j, 0])
            weight += g / inv_mass[j]
            force[k] = height[k] * max(load[a], weight)
            stiffness[k] = (4.0 if inv_mass[below] == 0.0 else 1.0) / (inv_inertia[j] + inv_inertia[below])
            j = below
        # Trial modes: joints first..last tilt by theta each, the chain above `last` rigid.
        above = np.zeros(length + 1)  # above[m]: sum of h_k F_k over joints k >= m
        for k in range(length - 1, -1, -1):
            above[k] = above[k + 1] + force[k]
        for first in range(length):
            lowered = 0.0
            den = 0.0
            for last in range(first, length):
                turns = last - first + 1
                lowered += force[last] * turns * turns
                den += stiffness[last]
                need = max(need, (lowered + turns * turns * above[last + 1]) / den)
    return need


@numba.njit(cache=True)
def joint_stretch_stiffness(body1, body2, p, inv_mass, h, stretch):
    """The joint stiffness omega^2 (1/s^2) that keeps the joints' springs, all together,
    stretched less than `stretch` under the loads of the last substep (length h): a joint
    carrying F stretches by F / (m omega^2) (m = 1 / (im1 + im2))."""
    total = 0.0
    for j in range(body1.shape[0]):
        total += np.hypot(p[j, 0], p[j, 1]) / h * (inv_mass[body1[j]] + inv_mass[body2[j]])
    return total / stretch


@numba.njit(cache=True)
def choose_substeps(arb, jt, half, angle, inv_mass, inv_inertia, g, constants, need, substeps, dt):
    """(need, substeps): the fewest substeps from `substeps` to `max_substeps` whose contact
    springs hold this step's stacks (required_stiffness, from last step's impulses, at the
    current `substeps`), with the stiffness the stacks need, which fades over seconds so a
    stack's substeps do not flicker with its impulses. The impulses are rescaled in place to the
    new substep length."""
    lowest, highest = int(constants[SUBSTEPS]), int(constants[MAX_SUBSTEPS])
    if highest == lowest:
        return need, substeps
    h = dt / substeps
    now = STIFFNESS_SAFETY * required_stiffness(arb.body1, arb.body2, arb.count, arb.normal, arb.pn, half, angle,
                                                inv_mass, inv_inertia, h, g, SAG_FRACTION)
    if constants[JOINT_HERTZ] < 0.0 and jt.body1.shape[0]:
        # Joints are twice as stiff as contacts: omega^2 four times.
        now = max(now, 0.25 * joint_stretch_stiffness(jt.body1, jt.body2, jt.p, inv_mass, h, JOINT_STRETCH))
    need = max(now, NEED_DECAY * need)
    chosen = lowest
    while chosen < highest and (2.0 * math.pi * contact_hertz(constants, chosen, dt)) ** 2 < need:
        chosen += 1
    if chosen != substeps:
        scale = substeps / chosen  # impulses per substep scale with its length
        arb.pn[:] *= scale
        arb.pt[:] *= scale
        jt.p[:] *= scale
    return need, chosen


def soft_constants(scene):
    """The scene's soft-step options as the kernels read them (the layout above)."""
    options = scene.solver
    out = np.zeros(N_CONSTANTS)
    out[SUBSTEPS], out[MAX_SUBSTEPS] = options.substeps, max(options.substeps, options.max_substeps)
    out[CONTACT_HERTZ] = -1.0 if options.contact_hertz is None else options.contact_hertz
    out[JOINT_HERTZ] = -1.0 if options.joint_hertz is None else options.joint_hertz
    out[CONTACT_ZETA], out[JOINT_ZETA] = options.contact_damping_ratio, options.joint_damping_ratio
    out[MAX_PUSH_SPEED], out[LINEAR_SLOP] = options.max_push_speed, options.linear_slop
    out[ITERATIONS], out[RELAX_ITERATIONS] = options.iterations, options.relax_iterations
    out[HEAVY_MASS_RATIO] = options.heavy_mass_ratio
    out[HEAVY_ITERATIONS], out[HEAVY_RELAX_ITERATIONS] = options.heavy_iterations, options.heavy_relax_iterations
    out[RECOVERY_ITERATIONS] = options.recovery_iterations
    out[RECOVERY_RELAX_ITERATIONS] = options.recovery_relax_iterations
    out[JOINT_MASS_RATIO] = _joint_mass_ratio(scene)
    out[SPECULATIVE_DISTANCE] = options.speculative_distance
    out[SPEED_MARGIN], out[SWEEP], out[BLOCK_SOLVE] = options.speed_margin, options.sweep, options.block_solve
    out[USE_BIAS] = scene.position_correction
    out[ADAPTIVE], out[ADAPTIVE_MIN] = options.adaptive, options.adaptive_min_iterations
    out[ADAPTIVE_FACTOR] = options.adaptive_tolerance_factor
    out[ADAPTIVE_RELATIVE] = options.adaptive_relative_tolerance
    return out


def _joint_mass_ratio(scene):
    """The largest mass ratio between two dynamic bodies a joint connects (1 if none)."""
    masses = np.array([b.mass if b.mass is not None else np.nan for b in scene.bodies])
    if not scene.joints:
        return 1.0
    m1 = masses[[j.body1 for j in scene.joints]]
    m2 = masses[[j.body2 for j in scene.joints]]
    ratio = np.maximum(m1, m2) / np.minimum(m1, m2)
    ratio = ratio[np.isfinite(ratio)]
    return float(ratio.max()) if ratio.size else 1.0
