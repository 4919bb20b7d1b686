"""A software prefetch for the fast engine's kernels: fetch a line ahead of its use.

At a thousand robots and more the kernels' tables no longer fit in the core's cache,
and a robot's sample reads a dozen neighbours' entries, rings and pooled messages from
places no hardware prefetcher can guess, one after another: each a wait on memory.
`prefetch(a, (i, j, ...))` asks for the line holding `a[i, j, ...]` without waiting for
it (LLVM's `llvm.prefetch`, a hint: no fault, no effect on any value), so a kernel can ask
for all of a sample's lines first and find them in cache when it reads them. Indices are
not checked: a prefetch of an address outside the array is harmless, but callers keep
them inside anyway.
"""

from __future__ import annotations

from typing import Any

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

_READ, _KEEP_IN_ALL_CACHES, _DATA = 0, 3, 1  # llvm.prefetch's rw, locality, cache type


@intrinsic
def prefetch(typingctx: Any, array: Any, index: Any) -> Any:
    """Prefetch the line of `array[index]` (index: an int, or a tuple of one per axis)."""
    if not isinstance(array, types.Array):
        return None
    if isinstance(index, types.Integer):
        axes = (index,)
    elif isinstance(index, types.UniTuple) and isinstance(index.dtype, types.Integer):
        axes = tuple(index.types)
    else:
        return None
    if len(axes) != array.ndim:
        return None
    signature = types.void(array, index)

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        array_type, index_type = sig.args
        data = context.make_array(array_type)(context, builder, args[0])
        if isinstance(index_type, types.Integer):
            values = [args[1]]
        else:
            values = cgutils.unpack_tuple(builder, args[1], len(axes))
        indices = [
            context.cast(builder, v, t, types.intp) for v, t in zip(values, axes, strict=True)
        ]
        address = cgutils.get_item_pointer(
            context, builder, array_type, data, indices, wraparound=False, boundscheck=False
        )
        byte_ptr = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        hint = ir.FunctionType(ir.VoidType(), [byte_ptr, i32, i32, i32])
        function = cgutils.get_or_insert_function(builder.module, hint, "llvm.prefetch.p0")
        builder.call(
            function,
            [builder.bitcast(address, byte_ptr), i32(_READ), i32(_KEEP_IN_ALL_CACHES), i32(_DATA)],
        )
        return context.get_dummy_value()

    return signature, codegen
