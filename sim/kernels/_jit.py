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
import hashlib
import os
from pathlib import Path

import numba


def _versioned_cache_dir() -> str:
    """A cache folder per version of the kernel sources.

    Numba keys a cached function on its own file's timestamp only: a kernel whose callee
    (an inline law, a helper in another module) was edited would load stale machine code.
    Putting the cache in a folder named after a hash of every file in sim/kernels makes any
    edit compile afresh. The base is NUMBA_CACHE_DIR when set, else this package's
    __pycache__ (or the user's cache folder when that is not writable).
    """
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in sorted(here.glob("*.py"))))
    base = numba.config.CACHE_DIR
    if not base:
        base = here / "__pycache__"
        if not os.access(here, os.W_OK):
            base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "chute_segregation"
    return str(Path(base) / f"kernels-{digest.hexdigest()[:16]}")


numba.config.CACHE_DIR = _versioned_cache_dir()  # before any kernel below is declared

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
