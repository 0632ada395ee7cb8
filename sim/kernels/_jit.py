"""One JIT policy for every kernel, declared once.

``cache=True`` keeps compiled machine code on disk between processes (set NUMBA_CACHE_DIR
to choose where); ``error_model="numpy"`` gives IEEE division (inf/NaN, no exceptions in the
hot loop). ``fastmath`` stays off: results must be accurate and bit-reproducible.
"""

import functools

import numba

kernel = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True)
inline = functools.partial(numba.njit, inline="always", error_model="numpy")
# Large helpers are compiled as ordinary functions: Numba links them into the caller's LLVM
# module, where LLVM may still inline them (Numba's own IR-level inlining rejects calls
# with very many arguments).
helper = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True)
