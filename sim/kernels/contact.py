"""The contact laws, and the calls through which the force loop uses whichever law a scene
has: a law is chosen by the type of its parameter namedtuple, at compile time.

A law lives in one module (`sim.kernels.contact_lj` is the LJ law of docs/model.md) that
gives,
for each variant (with or without the transverse force): its parameter namedtuple, a
``VARIANTS`` entry with ``rotates`` (does it apply torques), ``n_out`` (rows of force terms
a pair leaves in the block buffer), ``block`` (the law over a block of pairs), ``add_i``,
``add_j`` (add a pair's terms to its grains), ``load_i``, ``sum_i``, ``store_i`` (``add_i``
in three steps, to hold a grain's sums in registers over several pairs), ``scalar`` (None,
or a plain loop over pairs that adds to the grains directly, for a law too cheap to gain
from the block pass),
``energy`` (a pair's elastic energy and the power its forces dissipate); and, for the
whole law, ``N_CONSTANTS`` and ``pair_constants`` (what the pair-list build stores per
pair), ``parameters`` (from the scene's [contact] section) and ``repulsion``,
``stiffness``, ``contact_stiffness`` (plain Python, for the dt check in `sim.stability`).
Adding a law is that module, its line in ``LAWS`` below, and its scene key in `sim.config`.
"""

from numba.extending import overload

from sim.kernels import contact_lj

LAWS = {"lj": contact_lj}

_VARIANTS = {cls: (module, variant) for module in LAWS.values()
             for cls, variant in module.VARIANTS.items()}


def law_module(law_type):
    """The module and variant record of a law parameter type (a Numba namedtuple type)."""
    return _VARIANTS[law_type.instance_class]


def block(law, g, pairs, b0, m, deep2, buf):
    """The law over pairs b0 <= k < b0 + m, terms into buf; the last deep pair or -1."""


def add_i(law, g, src, t, stride, i):
    """Add pair column t of src (rows `stride` apart) to its first grain, i."""


def add_j(law, g, src, t, stride, j):
    """... and to its second grain, j."""


def load_i(law, g, i):
    """Grain i's force (and torque) sums, as a tuple for `sum_i`."""


def sum_i(law, acc, src, t, stride):
    """acc plus pair column t of src: what `add_i` adds, kept in registers."""


def store_i(law, g, i, acc):
    """Write sums from `load_i` / `sum_i` back to grain i."""


def rotates(law):
    """Whether the law applies torques (compile-time constant)."""


def energy(law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac):
    """A contact's (elastic energy, power dissipated by normal damping, by viscous and by
    Coulomb-limited transverse sliding): separation, damping-velocity difference, damping
    spins (0 for a law without rotation), sigma_ij**2, R_i / (R_i + R_j)."""


def has_scalar(law):
    """Whether the variant has a scalar pair loop (``scalar``) that beats its block pass
    (compile-time constant)."""


def scalar(law, g, pairs, b0, m, deep2):
    """The law over pairs b0 <= k < b0 + m, added to the grains at once; the last deep pair
    or -1. Same bits as `block` followed by `add_i`, `add_j`."""


def pair_constants(law, r_i, r_j):
    """The law's per-pair constants for radii r_i, r_j (a tuple of N_CONSTANTS floats)."""


def n_out(law):
    """Rows of force terms per pair in the block buffer (compile-time constant)."""


# Not inlined by Numba: the block pass must stay a function of its own, whose arguments
# carry the noalias attribute (LLVM inlines it afterwards, keeping that knowledge).
@overload(block)
def _block(law, g, pairs, b0, m, deep2, buf):
    fn = law_module(law)[1].block
    return lambda law, g, pairs, b0, m, deep2, buf: fn(law, g, pairs, b0, m, deep2, buf)


@overload(add_i, inline="always")
def _add_i(law, g, src, t, stride, i):
    fn = law_module(law)[1].add_i
    return lambda law, g, src, t, stride, i: fn(g, src, t, stride, i)


@overload(add_j, inline="always")
def _add_j(law, g, src, t, stride, j):
    fn = law_module(law)[1].add_j
    return lambda law, g, src, t, stride, j: fn(g, src, t, stride, j)


@overload(load_i, inline="always")
def _load_i(law, g, i):
    fn = law_module(law)[1].load_i
    return lambda law, g, i: fn(g, i)


@overload(sum_i, inline="always")
def _sum_i(law, acc, src, t, stride):
    fn = law_module(law)[1].sum_i
    return lambda law, acc, src, t, stride: fn(acc, src, t, stride)


@overload(store_i, inline="always")
def _store_i(law, g, i, acc):
    fn = law_module(law)[1].store_i
    return lambda law, g, i, acc: fn(g, i, acc)


@overload(rotates, inline="always")
def _rotates(law):
    value = law_module(law)[1].rotates
    return lambda law: value


@overload(energy, inline="always")
def _energy(law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac):
    fn = law_module(law)[1].energy
    return lambda law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac: fn(
        law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac)


@overload(has_scalar, inline="always")
def _has_scalar(law):
    value = law_module(law)[1].scalar is not None
    return lambda law: value


@overload(scalar, inline="always")
def _scalar(law, g, pairs, b0, m, deep2):
    fn = law_module(law)[1].scalar
    if fn is None:  # typed but never taken (has_scalar is False)
        return lambda law, g, pairs, b0, m, deep2: -1
    return lambda law, g, pairs, b0, m, deep2: fn(law, g, pairs, b0, m, deep2)


@overload(n_out, inline="always")
def _n_out(law):
    value = law_module(law)[1].n_out
    return lambda law: value


@overload(pair_constants, inline="always")
def _pair_constants(law, r_i, r_j):
    fn = law_module(law)[0].pair_constants
    return lambda law, r_i, r_j: fn(r_i, r_j)


def variant(params):
    """The variant record of a law's parameter namedtuple (from Python)."""
    return _VARIANTS[type(params)][1]


def parameters(name, contact, rotating):
    """The parameter namedtuple of law ``name`` for a scene's [contact] section."""
    return LAWS[name].parameters(contact, rotating)


def n_constants(name):
    return LAWS[name].N_CONSTANTS


def contact_stiffness(name, d_i, d_j):
    return LAWS[name].contact_stiffness(d_i, d_j)


def repulsion(name, s, rc):
    """Law ``name``'s repulsive force at distance s * rc (contact distance rc)."""
    return LAWS[name].repulsion(s, rc)


def stiffness(name, s, rc):
    """Law ``name``'s -dF/dr at distance s * rc."""
    return LAWS[name].stiffness(s, rc)
