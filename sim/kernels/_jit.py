"""One JIT policy for every kernel, declared once.

``cache=True`` keeps compiled machine code on disk between processes (set NUMBA_CACHE_DIR
to choose where); ``error_model="numpy"`` gives IEEE division (inf/NaN, no exceptions in the
hot loop). Of the fast-math flags only ``contract`` is on: it lets LLVM fuse a*b + c into
one FMA instruction, which rounds once instead of twice (slightly MORE accurate) and
shortens the force loop's dependency chain (measured: 14.9 -> 10.5 ns a pair). Results stay
bit-reproducible for a given machine and build; the value-changing flags (reassociation,
reciprocal approximations, no-NaN assumptions) stay off.
"""

import functools

import numba

FASTMATH = {"contract"}

kernel = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True,
                           fastmath=FASTMATH)
# The multi-threaded passes (sim.kernels.parallel): prange loops over fixed blocks.
parallel_kernel = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True,
                                    fastmath=FASTMATH, parallel=True)
inline = functools.partial(numba.njit, inline="always", error_model="numpy", fastmath=FASTMATH)
# Large helpers called from kernels are kernels too (not `inline`): Numba links them into
# the caller's LLVM module, where LLVM may still inline them, while Numba's own IR-level
# inlining rejects calls with very many arguments.
helper = kernel
