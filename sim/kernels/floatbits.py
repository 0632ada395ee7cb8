"""A double's bits as an integer, and back: an order-preserving key for non-negative doubles.

The drift takes the largest moves of its grains along x and y
(`sim.kernels.integrate.needs_care`) in the same vectorised loop that tests them. LLVM does
not vectorise a maximum of doubles there (Numba's ``max`` of floats, and its NaN rules), but
it does one of 64-bit integers; for non-negative doubles the integers of their bits are in
the same order as the doubles, so the maximum of the bits is the bits of the maximum,
exactly. Numba has no scalar bit cast of its own; these are LLVM's ``bitcast`` as Numba
intrinsics.
"""

from llvmlite import ir
from numba.core import types
from numba.core.extending import intrinsic


@intrinsic
def float_bits(typingctx, value):
    """The bits of a float64 as an int64."""
    if value != types.float64:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return types.int64(types.float64), codegen


@intrinsic
def bits_float(typingctx, bits):
    """The float64 whose bits are the int64 ``bits``."""
    if bits != types.int64:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.int64), codegen
