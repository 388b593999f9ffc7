"""Unmanaged array views for the compiled hot loops.

Every call of a compiled function with array arguments costs atomic reference-count
traffic (numba's ``NRT_incref``/``NRT_decref`` on each array's meminfo), which in the
10 kHz tick outweighs the arithmetic of most small equation functions. The top-level
loops hold arrays owned by their Python caller for the whole call, so they can re-wrap
them once as views without a meminfo: downstream, the generated refcount calls see a
null pointer and return at once. Only for arrays that outlive the compiled call.
"""

from __future__ import annotations

from numba import config as numba_config
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def unmanaged(typingctx, arr):
    """The same array (data, shape, strides) with no meminfo and no parent."""
    if not isinstance(arr, types.Array):
        return None
    sig = arr(arr)

    def codegen(context, builder, signature, args):
        return _unmanaged_value(context, builder, arr, args[0])

    return sig, codegen


def _unmanaged_value(context, builder, ty, v):
    """``v`` of type ``ty`` with every array in it (nested bundles too) unmanaged."""
    if isinstance(ty, types.Array):
        a = context.make_array(ty)(context, builder, v)
        dst = context.make_array(ty)(context, builder)
        dst.meminfo = cgutils.get_null_value(dst.meminfo.type)
        dst.parent = cgutils.get_null_value(dst.parent.type)
        dst.nitems = a.nitems
        dst.itemsize = a.itemsize
        dst.data = a.data
        dst.shape = a.shape
        dst.strides = a.strides
        return dst._getvalue()
    if isinstance(ty, types.BaseTuple):
        out = [_unmanaged_value(context, builder, t, builder.extract_value(v, i))
               for i, t in enumerate(ty.types)]
        return context.make_tuple(builder, ty, out)
    context.nrt.incref(builder, ty, v)  # the returned bundle owns it too
    return v


@intrinsic
def unmanaged_all(typingctx, tup):
    """A bundle (tuple or NamedTuple) with every array member, nested bundles included,
    re-wrapped as by :func:`unmanaged`; other members (scalars, None) are passed as they
    are. One call per bundle at the top of a loop instead of one line per array."""
    if not isinstance(tup, types.BaseTuple):
        return None
    sig = tup(tup)

    def codegen(context, builder, signature, args):
        return _unmanaged_value(context, builder, tup, args[0])

    return sig, codegen


if numba_config.DISABLE_JIT:  # interpreted (NUMBA_DISABLE_JIT=1, hil-bench's reference)
    def unmanaged(arr):  # noqa: F811 - plain Python has no refcount traffic to drop
        return arr

    def unmanaged_all(tup):  # noqa: F811
        return tup
