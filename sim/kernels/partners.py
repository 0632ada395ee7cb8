"""What the row pass reads of a slot's two grains: their separation and the difference of
their damping velocities, in double precision or, for ``contact.precision = "mixed"``, from
pairs of float32 packed into one 64-bit word.

The row pass (`sim.kernels.forces`) is bound by its indexed loads: each of a slot's
partner quantities is one gathered element (~0.27 ns on a Zen 5), five a slot with
rotation (x, y, the damping velocity's two components, the damping spin), four without.
"mixed" reads the partner's displacement since the pair list's build (x - x_build, y -
y_build) as one word and its damping velocity (vdx, vdy) as another: three gathers a slot
with rotation, two without. The separation is then the slot's separation at the build
(``rows.base_dx``, ``rows.base_dy``, double, stored by the layout's fill) plus the
difference of the two displacements, so float32 rounds only the displacement (at most 1.0,
`MIXED_TRAVEL`: by 3e-8 at most), not the position (~75: 4e-6), and the damping velocity
(by 6e-8 of itself). The spins, every force sum and the integration stay double. Measured on the base scene
(`scripts/bench_step.py`): a step costs 0.97 of the double one with rotation, 0.94 without
(the scatter of the partners' terms, the lanes' sums and the rest of the step are
unchanged); the forces differ from the double pass's by ~1e-6 of the largest force, and
every error of `scripts/bench_accuracy.py` (two-disk collisions against the ODE, energy
drift, the flow ensembles) is double's within its spread (docs/performance.md).

The words are written as the values change: by the drift for each grain it moves
(`sim.kernels.integrate.move`, after the opening kick has set the damping velocity), and
for every grain (base disks included: their displacement and velocity are 0) by the build
(`store_build`, after x is wrapped, with x_build, y_build); a force evaluation outside the
run loop's steps (`sim.kernels.advance.contact_forces`: the first one, tests, benchmarks)
packs them all first (`pack`). A scene in double precision has zero-length arrays for all
four; its loops skip them.
"""

import numpy as np
from llvmlite import ir
from numba.core import types
from numba.core.extending import intrinsic

from sim.kernels._jit import exact_simd, helper, inline
from sim.kernels.layout import ROW_LANES


@intrinsic
def pack_pair(typingctx, low, high):
    """float32(low) in the low 32 bits of a uint64, float32(high) in the high 32 (rounded
    to nearest)."""
    if not (low == types.float64 and high == types.float64):
        return None

    def codegen(context, builder, signature, args):
        i32, i64 = ir.IntType(32), ir.IntType(64)
        lo, hi = (builder.zext(builder.bitcast(builder.fptrunc(a, ir.FloatType()), i32), i64)
                  for a in args)
        return builder.or_(lo, builder.shl(hi, ir.Constant(i64, 32)))

    return types.uint64(types.float64, types.float64), codegen


def _half_codegen(shift):
    def codegen(context, builder, signature, args):
        bits = builder.lshr(args[0], ir.Constant(ir.IntType(64), shift)) if shift else args[0]
        half = builder.bitcast(builder.trunc(bits, ir.IntType(32)), ir.FloatType())
        return builder.fpext(half, ir.DoubleType())
    return codegen


@intrinsic
def low_half(typingctx, word):
    """The float32 in the low 32 bits of a uint64, as a double (exact)."""
    if word != types.uint64:
        return None
    return types.float64(types.uint64), _half_codegen(0)


@intrinsic
def high_half(typingctx, word):
    """The float32 in the high 32 bits of a uint64, as a double (exact)."""
    if word != types.uint64:
        return None
    return types.float64(types.uint64), _half_codegen(32)


@inline
def _slot_index(rows, s0, q0, qq, r0, lane):
    """Buffer column t, slot s and the lane's grain i of pair q0 + qq of the row in
    ``lane`` (unsigned indices: no negative-index test, which would make every load a
    gather)."""
    t = np.uint64(qq * ROW_LANES + lane)
    s = s0 + np.uint64((q0 + qq) * ROW_LANES + lane)
    i = np.uint64(rows.grain[r0 + np.uint64(lane)])
    return t, s, i


@inline
def exact(g, rows, s0, q0, qq, r0, lane):
    """Pair q0 + qq of the row in ``lane`` of the chunk whose slots start at s0 and whose
    lanes start at r0: its buffer column t, its slot s, the lane's grain i, the partner j,
    the nearest-image separation r_i - r_j, its square, (R_i + R_j)**2 and the damping
    velocity difference vd_i - vd_j."""
    t, s, i = _slot_index(rows, s0, q0, qq, r0, lane)
    j = rows.j[s]
    dx = g.x[i] - g.x[j] + rows.shift[s]
    dy = g.y[i] - g.y[j]
    return (t, s, i, j, dx, dy, dx * dx + dy * dy, rows.rc2[s], g.vdx[i] - g.vdx[j],
            g.vdy[i] - g.vdy[j])


@inline
def mixed(g, rows, s0, q0, qq, r0, lane):
    """`exact` from the packed words: the separation at the build plus the difference of
    the float32 displacements since, the velocity difference of the float32 velocities."""
    t, s, i = _slot_index(rows, s0, q0, qq, r0, lane)
    j = rows.j[s]
    d_i, d_j = g.pxy[i], g.pxy[j]
    dx = rows.base_dx[s] + (low_half(d_i) - low_half(d_j))
    dy = rows.base_dy[s] + (high_half(d_i) - high_half(d_j))
    v_i, v_j = g.pvd[i], g.pvd[j]
    return (t, s, i, j, dx, dy, dx * dx + dy * dy, rows.rc2[s],
            low_half(v_i) - low_half(v_j), high_half(v_i) - high_half(v_j))


# With mixed precision the list is also rebuilt once the grains may have moved this far
# since its build (the sum of the steps' largest moves, `Work.travel`): float32 then rounds
# a displacement by at most 2**-25 (3e-8, a thirty-millionth of a diameter). The
# displacement criterion alone bounds only the displacements' ranges: a grain in free
# flight, or a block sliding as one, would never rebuild. In the base flows that criterion
# rebuilds first (measured over 4000 developed steps: at a travel of 0.64 with rotation,
# 0.57 without, at most 0.76), so this bound adds no rebuild there.
MIXED_TRAVEL = 1.0


@inline
def far_travelled(w):
    """Whether the grains may have moved MIXED_TRAVEL since the build (mixed precision)."""
    return w.travel.size > 0 and w.travel[0] > MIXED_TRAVEL


@inline
def pack_grain(g, i, x_i, y_i):
    """Grain i's words for its position (x_i, y_i): the displacement since the build and
    the damping velocity (`pack`, the drift, the build)."""
    g.pxy[i] = pack_pair(x_i - g.x_build[i], y_i - g.y_build[i])
    g.pvd[i] = pack_pair(g.vdx[i], g.vdy[i])


@exact_simd
def pack(g):
    """The packed displacement since the build and damping velocity of every grain."""
    for i in range(np.uint64(0), np.uint64(g.pxy.size)):
        pack_grain(g, i, g.x[i], g.y[i])


@helper
def store_build(g):
    """x_build, y_build: the positions of this build, x wrapped; the displacements since
    (0) and the damping velocities packed (nothing in double precision, where the arrays
    are empty)."""
    for i in range(g.x_build.size):
        g.x_build[i] = g.x[i]
        g.y_build[i] = g.y[i]
        pack_grain(g, i, g.x[i], g.y[i])
