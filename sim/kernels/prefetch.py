"""A software prefetch: ask the CPU to bring an array element's cache line in ahead of use.

The row pass (`sim.kernels.forces`) reads the grains of each chunk through indices (the
lanes' grains and their partners), which the hardware prefetchers do not follow; on a long
chute each new cache line of the grain arrays was then a wait on memory. Prefetching the
lines some chunks ahead (the grains are stored in cell order, so chunk c + k reads about
grains ROW_LANES (c + k) on) took the force pass at 1,010,000 grains from 27 to 16-18 ns a
grain (2,020 grains: 14.8 either way; their arrays sit in the cache).

Numba has no prefetch of its own; this is LLVM's ``llvm.prefetch`` (read, high locality,
data cache) as a Numba intrinsic. A prefetch never faults and changes no result.
"""

from llvmlite import ir
from numba.core import cgutils, types
from numba.core.extending import intrinsic


@intrinsic
def prefetch(typingctx, arr, index):
    """Prefetch the cache line of arr[index] (a 1-d array; index within it)."""
    if not (isinstance(arr, types.Array) and isinstance(index, types.Integer)):
        return None
    sig = types.void(arr, index)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        byte_ptr = ir.IntType(8).as_pointer()
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), byte_ptr)
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [byte_ptr, i32, i32, i32]),
            "llvm.prefetch.p0")
        # (address, 0 = read, 3 = keep in all cache levels, 1 = data cache)
        builder.call(fn, [ptr, ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen
