"""The ensemble's forward pass, one implementation for every caller (the step kernels, and rows
from Python), with the standardisation folded into the first layer (docs/DESIGN.md)."""
import numba
import numpy as np

# Activations the kernels know. numba's scalar tanh calls libm per element, so tanh runs as two
# call-free loops that LLVM vectorises (tanh_inplace); relu and softsign are cheaper still.
TANH, RELU, SOFTSIGN = 0, 1, 2
ACTIVATION_CODES = {"tanh": TANH, "relu": RELU, "softsign": SOFTSIGN}

# exp(-2|x|) = 2^-k exp(r): Cody-Waite reduction by ln 2 (split in a high and a low part).
LN2_HI = 6.93147180369123816490e-01
LN2_LO = 1.90821492927058770002e-10
TWO_OVER_LN2 = 2.88539008177792681472e+00
# exp(r) for |r| <= ln2 / 2: Taylor terms 1 / n! up to n = 12 (error below 1e-17).
EXP_TERMS = (1.0 / 479001600.0, 1.0 / 39916800.0, 1.0 / 3628800.0, 1.0 / 362880.0, 1.0 / 40320.0,
             1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0)


class PackedModel:
    """A model's weights as the kernels read them (see the module docstring)."""

    def __init__(self, weights, biases, x_mean, x_inv_std, activation):
        weights = tuple(np.ascontiguousarray(w, dtype=np.float64) for w in weights)
        biases = tuple(np.ascontiguousarray(b, dtype=np.float64) for b in biases)
        first = weights[0]
        shift = x_mean * x_inv_std
        self.layers = (np.ascontiguousarray(first * x_inv_std[None, :, None]),) + weights[1:]
        self.layer_biases = ((np.ascontiguousarray(biases[0] - np.einsum("i,mij->mj", shift, first)),)
                             + biases[1:])
        self.activation = ACTIVATION_CODES[activation]
        self.width = max(max(w.shape[1], w.shape[2]) for w in weights)
        self.members = weights[0].shape[0]

    def args(self):
        """The forward kernel's model arguments, as one tuple."""
        return self.layers, self.layer_biases, self.activation, self.width


@numba.njit(cache=True, error_model="numpy")
def tanh_inplace(x, bits):
    """x[:] = tanh(x) (1-d), within 2.3e-16 of NumPy's, in two loops without calls; the second
    reads 2^-k from `bits` (int64, as long as x) as float64. |x| >= 20 gives +-1."""
    n = x.shape[0]
    for i in range(n):
        a = np.minimum(np.abs(x[i]), 20.0)
        k = np.floor(a * TWO_OVER_LN2 + 0.5)
        r = (-2.0 * a + k * LN2_HI) + k * LN2_LO
        p = EXP_TERMS[0]
        for term in EXP_TERMS[1:]:
            p = p * r + term
        bits[i] = (np.int64(1023) - np.int64(k)) << 52  # the float64 bits of 2^-k
        # exp(r) carries x's sign into the second loop.
        x[i] = np.copysign(p, x[i]) if x[i] == x[i] else x[i]
    scale = bits.view(np.float64)
    for i in range(n):
        p = x[i]
        e = np.abs(p) * scale[i]
        t = (1.0 - e) / (1.0 + e)
        x[i] = -t if p < 0.0 else (t if p == p else p)  # NaN stays NaN


@numba.njit(cache=True)
def _bias_activate(z, b, activation, bits):
    """z = activation(z + b) in place (`bits`: tanh_inplace's scratch)."""
    n, k = z.shape
    if activation == RELU:
        for a in range(n):
            for j in range(k):
                v = z[a, j] + b[j]
                z[a, j] = 0.0 if v < 0.0 else v  # NaN stays NaN, as np.maximum
    elif activation == TANH:
        for a in range(n):
            for j in range(k):
                z[a, j] += b[j]
        tanh_inplace(z.reshape(n * k), bits[:n * k])
    else:
        for a in range(n):
            for j in range(k):
                v = z[a, j] + b[j]
                z[a, j] = v / (1.0 + abs(v))  # softsign


@numba.njit(cache=True)
def forward_into(features, model, members, out):
    """out[m] = member m's outputs (N, 4) for m < members (`model`: PackedModel.args()), one
    matrix product per layer and member into scratch made once per call."""
    layers, layer_biases, activation, width = model
    n = features.shape[0]
    n_layers = len(layers)
    scratch = (np.empty(n * width), np.empty(n * width))
    bits = np.empty(n * width if activation == TANH else 0, dtype=np.int64)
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
                _bias_activate(z, b, activation, bits)
            h = z


@numba.njit(cache=True)
def mean_prediction(out, members, pk, scale, count, friction, mask):
    """The first `members` members' mean on top of the K-pass impulses, clamped onto Pn >= 0,
    |Pt| <= mu Pn, for the masked rows (the others keep pk)."""
    predicted = pk.copy()
    for a in range(pk.shape[0]):
        if not mask[a]:
            continue
        for c in range(0, 2 * count[a], 2):
            yn = 0.0
            yt = 0.0
            for m in range(members):
                yn += out[m, a, c]
                yt += out[m, a, c + 1]
            pn = max(pk[a, c] + scale[a] * yn / members, 0.0)
            limit = friction[a] * pn
            predicted[a, c] = pn
            predicted[a, c + 1] = min(max(pk[a, c + 1] + scale[a] * yt / members, -limit), limit)
    return predicted


def forward(packed, features, members=None):
    """(members, N, 4) outputs for features (N, F), from Python."""
    members = packed.members if members is None else members
    out = np.zeros((members, features.shape[0], 4))
    if features.shape[0]:
        forward_into(np.ascontiguousarray(features, dtype=np.float64), packed.args(), members, out)
    return out
