"""The learned step fused into one numba call: cheap iterations -> features -> ensemble -> decode.

The NumPy path (features.extract, EnsembleModel.forward, gate.predict) costs a dozen array
calls per step, and on the 11-row pyramid their overhead alone exceeds the ten analytic
passes it is meant to replace. Here the whole chain runs in one compiled call per step:

    K cheap passes (the engine's own kernel) -> contact-frame features (features._extract)
    -> every ensemble member, per arbiter, in straight loops -> the gate's checks or the
    learned solver's clamp -> (learned) the impulses applied.

The arithmetic is the NumPy path's: the same features, the same weights, the same gate
kernel; only the forward pass is re-written as loops (tests check it against
EnsembleModel.forward). `members` < the model's members evaluates only the first ones (the
learned solver needs no spread; one member is the cheap configuration).

numba's on-disk cache keys these kernels on this file only: they inline features._extract and
_squash_rows, so a change there (a new compressor) needs this file touched or learner/__pycache__
cleared, or a stale kernel computes the old features (seen: a "quarter" model evaluated with
the sqrt compressor; touched again for "quarter32", notes section 12).
"""
import numba
import numpy as np

from engine.joints import apply_joint_impulse
from engine.solvers.box2d_lite import contact_pass, pack_points
from engine.solvers.schedule import masked_levels
from learner.features import COMPRESSORS, _extract, gravity_dt_vector, impulses
from learner.gate import _decide_kernel
from learner.impulses import apply_impulses

# Activations the kernels know. numba's scalar tanh costs about 16 ns, more than the matrix
# products of a small member: relu and softsign (x / (1 + |x|)) are the fast ones.
TANH, RELU, SOFTSIGN = 0, 1, 2
ACTIVATION_CODES = {"tanh": TANH, "relu": RELU, "softsign": SOFTSIGN}


class PackedModel:
    """A model's weights in the layout the kernels read (tuples of float64 arrays, contiguous).

    `weights` and `biases` are the model's own (soft_fused's forward standardises its features
    first); `layers` and `layer_biases` have the standardisation folded into the first layer,
    W0' = diag(1 / std) W0 and b0' = b0 - (mean / std) W0, and are what this module's forward
    reads: the same sums up to rounding (the shipped model's means are within ~10 standard
    deviations of zero, so little cancels), and one pass over the features fewer.
    """

    def __init__(self, model):
        # Tuples, not typed Lists: a call unboxes a tuple of arrays faster and indexing it inside
        # the kernel is cheaper (notes section 10.5: ~6 us of a one-member solve on pyramid_11).
        self.weights = tuple(np.ascontiguousarray(w, dtype=np.float64) for w in model.weights)
        self.biases = tuple(np.ascontiguousarray(b, dtype=np.float64) for b in model.biases)
        self.x_mean = np.ascontiguousarray(model.x_mean)
        self.x_inv_std = np.ascontiguousarray(model.x_inv_std)
        first = self.weights[0]
        shift = self.x_mean * self.x_inv_std
        self.layers = (np.ascontiguousarray(first * self.x_inv_std[None, :, None]),) + self.weights[1:]
        self.layer_biases = ((np.ascontiguousarray(self.biases[0] - np.einsum("i,mij->mj", shift, first)),)
                             + self.biases[1:])
        self.activation = ACTIVATION_CODES[model.info["architecture"]["activation"]]
        self.width = max(max(w.shape[1], w.shape[2]) for w in model.weights)
        self.members = model.members


@numba.njit(cache=True)
def _forward(features, layers, layer_biases, activation, members, width, out):
    """out[m] = member m's outputs (N, 4) for m < members: EnsembleModel.forward's math, one
    matrix product per layer and member (BLAS) into scratch made once per call, the bias and
    the activation added in place (`layers`: PackedModel.layers, the standardisation folded in)."""
    n = features.shape[0]
    n_layers = len(layers)
    scratch = (np.empty(n * width), np.empty(n * width))
    for m in range(members):
        h = features
        for layer in range(n_layers):
            w = layers[layer][m]
            b = layer_biases[layer][m]
            k = w.shape[1]
            if layer == n_layers - 1:
                z = out[m]
                np.dot(h, w, z)
                for a in range(n):
                    for j in range(k):
                        z[a, j] += b[j]
            else:
                z = scratch[layer % 2][:n * k].reshape(n, k)
                np.dot(h, w, z)
                _bias_activate(z, b, activation)
            h = z


@numba.njit(cache=True)
def _bias_activate(z, b, activation):
    """z = activation(z + b) in place (model.ACTIVATIONS)."""
    n, k = z.shape
    if activation == RELU:
        for a in range(n):
            for j in range(k):
                v = z[a, j] + b[j]
                z[a, j] = 0.0 if v < 0.0 else v  # NaN stays NaN, as np.maximum
    elif activation == TANH:
        for a in range(n):
            for j in range(k):
                z[a, j] = np.tanh(z[a, j] + b[j])
    else:
        for a in range(n):
            for j in range(k):
                v = z[a, j] + b[j]
                z[a, j] = v / (1.0 + abs(v))  # softsign


@numba.njit(cache=True)
def _activate(z, activation):
    """activation(z) as a new array (soft_fused's forward; this module's works in place)."""
    if activation == TANH:
        return np.tanh(z)
    if activation == RELU:
        return np.maximum(z, 0.0)
    return z / (1.0 + np.abs(z))  # softsign


def forward(packed, features, members=None):
    """(members, N, 4) like EnsembleModel.forward, from the compiled loops."""
    members = packed.members if members is None else members
    out = np.zeros((members, features.shape[0], 4))
    if features.shape[0]:
        _forward(np.ascontiguousarray(features, dtype=np.float64), packed.layers, packed.layer_biases,
                 packed.activation, members, packed.width, out)
    return out


@numba.njit(cache=True)
def _cheap_iterations(arb, jt, vel, angvel, inv_mass, inv_inertia, k, accumulate, awake, joint_awake):
    """features.cheap_iterations inside the kernel: (warm start, impulses after k - 1 passes).

    The engine's passes (box2d_lite.iterate: the same level order, the same per-arbiter
    solves, joints after each pass), with the schedule built once for all k passes.
    """
    warm = impulses(arb)
    if k == 0:
        return warm, warm.copy()
    todo, starts = masked_levels(arb.body1, arb.body2, inv_mass, vel.shape[0], awake)
    packed = pack_points(arb)
    previous = warm
    for it in range(k):
        if it == k - 1:
            previous = impulses(arb)
        contact_pass(todo, starts, arb, packed, vel, angvel, inv_mass, inv_inertia, accumulate)
        for j in range(jt.body1.shape[0]):
            if joint_awake[j]:
                apply_joint_impulse(jt, j, vel, angvel, inv_mass, inv_inertia)
    return warm, previous


@numba.njit(cache=True)
def _featurise_and_forward(arb, jt, vel, angvel, inv_mass, inv_inertia, k, accumulate, awake, joint_awake,
                           g_dt, neighbours, rounds, mode, g_vec, n_features, layers, layer_biases,
                           activation, members, width):
    warm, previous = _cheap_iterations(arb, jt, vel, angvel, inv_mass, inv_inertia, k, accumulate, awake,
                                       joint_awake)
    n = arb.body1.shape[0]
    features = np.zeros((n, n_features))
    scale = np.empty(n)
    m_eff = np.empty(n)
    _extract(arb, vel, angvel, inv_mass, inv_inertia, warm, previous, g_dt, neighbours, rounds, mode, g_vec, features,
             scale, m_eff)
    out = np.zeros((members, n, 4))
    _forward(features, layers, layer_biases, activation, members, width, out)
    return features, scale, m_eff, out


@numba.njit(cache=True)
def _learned_kernel(arb, jt, vel, angvel, inv_mass, inv_inertia, k, accumulate, awake, joint_awake,
                    g_dt, neighbours, rounds, mode, g_vec, n_features, layers, layer_biases, activation,
                    members, width):
    features, scale, m_eff, out = _featurise_and_forward(
        arb, jt, vel, angvel, inv_mass, inv_inertia, k, accumulate, awake, joint_awake, g_dt, neighbours,
        rounds, mode, g_vec, n_features, layers, layer_biases, activation, members, width)
    n = arb.body1.shape[0]
    predicted = np.zeros((n, 4))
    for a in range(n):
        slots = 2 * arb.count[a]
        for c in range(0, slots, 2):
            # Mean correction of the members, in tolerance scales, on top of the K-pass impulses.
            yn = 0.0
            yt = 0.0
            for m in range(members):
                yn += out[m, a, c]
                yt += out[m, a, c + 1]
            pn = (arb.pn[a, c // 2] + scale[a] * yn / members)
            pt = (arb.pt[a, c // 2] + scale[a] * yt / members)
            # The admissible set: Pn >= 0, |Pt| <= mu Pn (gate.clamp).
            pn = max(pn, 0.0)
            limit = arb.friction[a] * pn
            predicted[a, c] = pn
            predicted[a, c + 1] = min(max(pt, -limit), limit)
    apply_impulses(arb, awake, predicted, vel, angvel, inv_mass, inv_inertia)


def learned_step(world, packed, spec, g_dt, members):
    """The learned solver's contact solve in one call: K passes, then every awake arbiter's
    impulses predicted (the first `members` members' mean), clamped and applied."""
    _learned_kernel(world.arbiters, world.joints, world.vel, world.angvel, world.inv_mass, world.inv_inertia,
                    spec.k_iterations, world.accumulate_impulses, world.arbiter_awake, world.joint_awake,
                    g_dt, spec.neighbours, spec.rounds, COMPRESSORS[spec.compress], gravity_dt_vector(world),
                    spec.size, packed.layers, packed.layer_biases, packed.activation, members, packed.width)


@numba.njit(cache=True)
def _hybrid_kernel(arb, jt, vel, angvel, inv_mass, inv_inertia, k, accumulate, awake, joint_awake,
                   g_dt, neighbours, rounds, mode, g_vec, n_features, layers, layer_biases, activation,
                   members, width, lo, hi, threshold, cap):
    features, scale, m_eff, out = _featurise_and_forward(
        arb, jt, vel, angvel, inv_mass, inv_inertia, k, accumulate, awake, joint_awake, g_dt, neighbours,
        rounds, mode, g_vec, n_features, layers, layer_biases, activation, members, width)
    pk = impulses(arb)
    g = np.full(pk.shape[0], g_dt)
    codes, predicted, uncertainty = _decide_kernel(out, features, lo, hi, pk, scale, m_eff, arb.count,
                                                   arb.friction, g, threshold, cap)
    return features, scale, m_eff, pk, codes, predicted


def hybrid_decide(world, model, packed, g_dt, threshold=None, velocity_cap=None):
    """The hybrid's first half in one call: K passes, features, ensemble and the gate's per-arbiter
    checks (gate.decide; threshold and velocity_cap override the model's own, as there).
    Returns (features, scale, m_eff, pk, codes, predicted)."""
    spec = model.spec
    threshold = model.threshold if threshold is None else threshold
    velocity_cap = model.velocity_cap if velocity_cap is None else velocity_cap
    return _hybrid_kernel(world.arbiters, world.joints, world.vel, world.angvel, world.inv_mass,
                          world.inv_inertia, spec.k_iterations, world.accumulate_impulses, world.arbiter_awake,
                          world.joint_awake, g_dt, spec.neighbours, spec.rounds, COMPRESSORS[spec.compress],
                          gravity_dt_vector(world), spec.size, packed.layers, packed.layer_biases,
                          packed.activation, packed.members, packed.width,
                          model.domain_lo, model.domain_hi, float(threshold), float(velocity_cap))
