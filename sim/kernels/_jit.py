"""One JIT policy for every kernel, declared once.

``cache=True`` keeps compiled machine code on disk between processes (set NUMBA_CACHE_DIR
to choose where); ``error_model="numpy"`` gives IEEE division (inf/NaN, no exceptions in the
hot loop). Of the fast-math flags only ``contract`` is on: it lets LLVM fuse a*b + c into
one FMA instruction, which rounds once instead of twice (slightly MORE accurate) and
shortens the force loop's dependency chain (measured: 14.9 -> 10.5 ns a pair). Results stay
bit-reproducible for a given machine and build; the value-changing flags (reassociation,
reciprocal approximations, no-NaN assumptions) stay off.

The ``simd`` kernel is the force loop's row pass (`sim.kernels.forces`): a loop that reads
grain data through the row layout and writes a private buffer, the lanes' sums and the
forces. LLVM vectorises it only if it knows that none of the arrays it writes is one it
reads, which it cannot prove for arrays passed as arguments (and which holds: the only
arrays passed twice, the velocities that are also the damping velocities and the empty
angular arrays of a law without rotation, are only read); Numba's compiler has a flag for
exactly that (``noalias``: every array pointer argument gets LLVM's noalias attribute) but
no decorator option, so it is mapped to one here when this Numba has it (checked at
import; 0.68.1 has). Without it the same code compiles to the scalar loop, with the same
results. ``CHUTE_KERNELS_NOALIAS=0``
forces the fallback (to measure or test it).
"""

import functools
import hashlib
import inspect
import os
import re
from pathlib import Path

import numba


def _enable_noalias() -> bool:
    """Expose the compiler's ``noalias`` flag as a decorator option, if it is there and does
    what it is used for here (Flags.noalias, honoured by the CPU calling convention)."""
    if os.environ.get("CHUTE_KERNELS_NOALIAS", "1") == "0":
        return False
    try:
        from numba.core import callconv, compiler, cpu, options

        if "noalias" not in getattr(compiler.Flags, "options", {}):
            return False
        decorate = callconv.CPUCallConv.decorate_function
        if "noalias" not in inspect.signature(decorate).parameters:
            return False
        if not hasattr(cpu.CPUTargetOptions, "noalias"):
            cpu.CPUTargetOptions.noalias = options.TargetOptions.Mapping("noalias")
        return True
    except (ImportError, AttributeError, TypeError, ValueError):
        return False


NOALIAS = _enable_noalias()


def _versioned_cache_dir() -> str:
    """A cache folder per version of the kernel sources.

    Numba keys a cached function on its own file's timestamp only: a kernel whose callee
    (an inline law, a helper in another module) was edited would load stale machine code.
    Putting the cache in a folder named after a hash of every file in sim/kernels (and of
    the noalias choice) makes any edit compile afresh. The base is NUMBA_CACHE_DIR when set,
    else this package's __pycache__ (or the user's cache folder when that is not writable).
    """
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in sorted(here.glob("*.py"))))
    digest.update(b"noalias" if NOALIAS else b"plain")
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


def parallel_kernel(fn):
    """The multi-threaded passes (sim.kernels.parallel): prange loops over fixed blocks.
    Loop fusion is off: consecutive prange loops there run one after the other on purpose
    (one reads what the one before wrote anywhere in an array), and Numba fuses two loops
    over the same range when it sees no dependence, which it does not see through a call.
    (A fresh options dict each time: Numba empties the one it is given.)"""
    return numba.njit(cache=True, error_model="numpy", nogil=True, fastmath=FASTMATH,
                      parallel={"fusion": False})(fn)


inline = functools.partial(numba.njit, inline="always", error_model="numpy", fastmath=FASTMATH)
# Large helpers called from kernels are kernels too (not `inline`): Numba links them into
# the caller's LLVM module, where LLVM may still inline them, while Numba's own IR-level
# inlining rejects calls with very many arguments.
helper = kernel
# The row pass (see the module docstring): a function of its own, so that its arguments
# carry the noalias attribute.
simd = functools.partial(kernel, noalias=True) if NOALIAS else kernel
# The kicks, without contraction: whether LLVM fuses v + dt/2 (f/m + g) into FMAs there
# depends on how it versions the loop on its runtime flags, and it versioned the loop with
# a profile sample differently from the loop without one (for the frictionless law), so
# the trajectory depended on output.profile_stride at the last bit. Unfused, the kicks
# round the same way in every version (they are limited by memory, not by the flops).
# (fastmath=False must be said: a kernel that does not set it takes its caller's flags)
exact_helper = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True,
                                 fastmath=False)
exact_simd = functools.partial(exact_helper, noalias=True) if NOALIAS else exact_helper
exact_inline = functools.partial(numba.njit, inline="always", error_model="numpy",
                                 fastmath=False)


# An operand on a 256- or 512-bit vector register (ymm or zmm: AVX2 or AVX-512, whichever
# LLVM picks for the host CPU), in AT&T assembly: what makes an instruction packed
VECTOR_REGISTER = r"%[yz]mm"


def fresh_asm(dispatcher, *args) -> str:
    """The machine code of a kernel compiled afresh with its own options for ``args`` (and
    called with them: pass arguments it may write): a kernel loaded from the cache, or only
    inlined into its callers, has no assembly text to show."""
    options = {k: v for k, v in dispatcher.targetoptions.items() if k not in ("cache", "nopython")}
    fresh = numba.njit(**options)(dispatcher.py_func)
    fresh(*args)
    return "".join(fresh.inspect_asm().values())


def packed_ops(dispatcher, *args) -> dict[str, int]:
    """Packed double-precision square roots, divisions and FMAs (on a `VECTOR_REGISTER`) in
    the machine code of a kernel for ``args`` (`fresh_asm`): the evidence that a loop was
    vectorised (scripts/bench_step.py prints it, tests/sim_tests/test_simd.py asserts it)."""
    asm = fresh_asm(dispatcher, *args)
    return {op: len(re.findall(rf"\b{op}\w*\s+[^\n]*{VECTOR_REGISTER}", asm))
            for op in ("vsqrtpd", "vdivpd", "vfmadd")}
