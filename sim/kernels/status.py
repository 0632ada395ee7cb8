"""Status bits a kernel returns; `sim.engine` turns them into exceptions or actions."""

OK = 0
PAIR_OVERFLOW = 1 << 0    # a pair buffer is full: grow it and resume (not an error)
NONFINITE = 1 << 1        # a position or velocity became NaN or infinite
TOO_FAST = 1 << 2         # a grain moved more than the allowed fraction of its radius in one step
BELOW_BASE = 1 << 3       # a grain centre went below the base line (it passed through the base)
DEEP_OVERLAP = 1 << 4     # two grains overlap beyond the bound (engine.MAX_OVERLAP of r_c)

# diag array layout (int64): what went wrong, where and when; on PAIR_OVERFLOW the pair
# count and the deferred-pair count (threads) the buffers must hold.
(DIAG_STATUS, DIAG_GRAIN, DIAG_STEP, DIAG_PAIRS_NEEDED, DIAG_REBUILDS, DIAG_PARTNER,
 DIAG_DEFER_NEEDED) = range(7)
DIAG_SIZE = 7
