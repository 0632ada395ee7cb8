"""The contact laws, and the calls through which the force loop uses whichever law a scene
has: a law is chosen by the type of its parameter namedtuple, at compile time.

A law lives in one module (`sim.kernels.contact_lj` is the LJ law of docs/model.md) that
gives,
for each variant (with or without the transverse force): its parameter namedtuple, a
``VARIANTS`` entry with ``rotates`` (does it apply torques), ``n_terms`` (rows of terms a
slot leaves in the force buffer), ``n_sums`` (the sums a grain receives: 3 with a torque,
else 2), ``row_terms`` (the law over the slots of one chunk of the row layout, vectorised
across its lanes, `sim.kernels.forces`), ``j_terms`` and ``lane_sums`` (what a slot adds to
its partner, what a lane's row adds to its grain, as tuples), ``add`` (add such a tuple to
a grain), ``energy`` (a pair's elastic energy and the power its forces dissipate), ``mixed``
(whether its row pass reads the partners' data as float32 pairs, `sim.kernels.partners`:
the row pass is written once over a partners reader); and, for the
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


def row_terms(law, g, rows, s0, q0, q1, r0, deep2, buf, stride, acc):
    """The law over pairs q0 <= q < q1 of the rows of one chunk (slots from s0, lanes from
    r0): their terms into buf (rows `stride` apart), the lanes' sums and least
    r**2 - deep2 r_c**2 into acc."""


def j_terms(law, src, t, stride):
    """What slot column t of src (rows `stride` apart) adds to the partner grain, a tuple."""


def lane_sums(law, acc, lane):
    """What a lane's row adds to its grain, a tuple."""


def add(law, g, a, terms):
    """Add a tuple of terms (`j_terms`, `lane_sums`) to grain a."""


def rotates(law):
    """Whether the law applies torques (compile-time constant)."""


def energy(law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac):
    """A contact's (elastic energy, power dissipated by normal damping, by viscous and by
    Coulomb-limited transverse sliding): separation, damping-velocity difference, damping
    spins (0 for a law without rotation), sigma_ij**2, R_i / (R_i + R_j)."""


def pair_constants(law, r_i, r_j):
    """The law's per-pair constants for radii r_i, r_j (a tuple of N_CONSTANTS floats)."""


def mixed(law):
    """Whether the law's row pass reads the packed float32 partner data (compile-time
    constant)."""


def n_terms(law):
    """Rows of terms a slot leaves in the force buffer (compile-time constant)."""


def n_sums(law):
    """Sums a grain receives: force (x, y) and, where the law rotates, torque."""


@overload(row_terms, inline="always")
def _row_terms(law, g, rows, s0, q0, q1, r0, deep2, buf, stride, acc):
    fn = law_module(law)[1].row_terms
    return lambda law, g, rows, s0, q0, q1, r0, deep2, buf, stride, acc: fn(
        law, g, rows, s0, q0, q1, r0, deep2, buf, stride, acc)


@overload(j_terms, inline="always")
def _j_terms(law, src, t, stride):
    fn = law_module(law)[1].j_terms
    return lambda law, src, t, stride: fn(src, t, stride)


@overload(lane_sums, inline="always")
def _lane_sums(law, acc, lane):
    fn = law_module(law)[1].lane_sums
    return lambda law, acc, lane: fn(acc, lane)


@overload(add, inline="always")
def _add(law, g, a, terms):
    fn = law_module(law)[1].add
    return lambda law, g, a, terms: fn(g, a, terms)


@overload(rotates, inline="always")
def _rotates(law):
    value = law_module(law)[1].rotates
    return lambda law: value


@overload(energy, inline="always")
def _energy(law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac):
    fn = law_module(law)[1].energy
    return lambda law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac: fn(
        law, dx, dy, r2, dvx, dvy, w_i, w_j, sig2, frac)


@overload(mixed, inline="always")
def _mixed(law):
    value = law_module(law)[1].mixed
    return lambda law: value


@overload(n_terms, inline="always")
def _n_terms(law):
    value = law_module(law)[1].n_terms
    return lambda law: value


@overload(n_sums, inline="always")
def _n_sums(law):
    value = law_module(law)[1].n_sums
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
