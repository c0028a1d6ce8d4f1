"""A flat array's blocks as 2-D and 3-D views inside a kernel, without numba's reshape.

numba's `reshape` calls a C helper to check that a reshape needs no copy, for every view, and a
step builds a view of every block of its flat stores (bodies, arbiters, joints, pair cache). A
block of a C-contiguous 1-D array is always viewable, so these views are made directly: the same
data, shape, strides and owner, with the bounds checked here instead.
"""
import numba
from numba import types
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array


def _view_codegen(ndim):
    def codegen(context, builder, sig, args):
        flat_type, view_type = sig.args[0], sig.return_type
        flat = make_array(flat_type)(context, builder, args[0])
        start, dims = args[1], list(args[2:])
        itemsize = context.get_constant(types.intp, context.get_abi_sizeof(context.get_data_type(flat_type.dtype)))
        strides = [itemsize]
        for d in reversed(dims[1:]):
            strides.insert(0, builder.mul(strides[0], d))
        view = make_array(view_type)(context, builder)
        populate_array(view, data=builder.gep(flat.data, [start]), shape=dims, strides=strides,
                       itemsize=itemsize, meminfo=flat.meminfo, parent=flat.parent)
        value = view._getvalue()
        # The view holds a reference to the flat array's owner, as a slice does.
        context.nrt.incref(builder, view_type, value)
        return value
    return codegen


def _typed(flat, ndim):
    if not (isinstance(flat, types.Array) and flat.ndim == 1 and flat.layout == "C"):
        raise numba.core.errors.TypingError("a flat view needs a C-contiguous 1-D array")
    return types.Array(flat.dtype, ndim, "C")


@intrinsic
def _view2(typingctx, flat, start, n, width):
    return _typed(flat, 2)(flat, types.intp, types.intp, types.intp), _view_codegen(2)


@intrinsic
def _view3(typingctx, flat, start, n, rows, width):
    return _typed(flat, 3)(flat, types.intp, types.intp, types.intp, types.intp), _view_codegen(3)


@numba.njit(inline="always")
def _check(flat, start, size):
    if start < 0 or size < 0 or start + size > flat.shape[0]:
        raise IndexError("flat view out of bounds")


@numba.njit(inline="always")
def view2(flat, start, n, width):
    """flat[start:start + n * width] as a C-contiguous (n, width) view."""
    _check(flat, start, n * width)
    return _view2(flat, start, n, width)


@numba.njit(inline="always")
def view3(flat, start, n, rows, width):
    """flat[start:start + n * rows * width] as a C-contiguous (n, rows, width) view."""
    _check(flat, start, n * rows * width)
    return _view3(flat, start, n, rows, width)
