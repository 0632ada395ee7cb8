"""Borrowed views of the kernels' structures: the same arrays with no reference count.

Numba counts references to every array a compiled function receives: each call of a helper
that takes ``Grains`` (20 arrays) or ``Pairs`` increments each array's count on entry and
decrements it on exit, an atomic instruction each (``lock inc``), whatever the helper does.
The run loop calls such helpers several times a step (the passes, per grain block where a
profile is sampled, and each thread of a threaded pass, where both cores update the same
counts, so that the counters' cache lines move between them). Measured on the base scene
(2,020 grains, one thread): the kick pass 3.9 us a step through the counted structures,
2.4 us through borrowed ones, of which 0.9 us is the loop itself.

`borrowed` gives a view of an array with a null memory-info pointer, which is how Numba
marks an array it does not own (as ``numba.carray`` does): the runtime's increment and
decrement return at once for it. A structure is rebuilt field by field from views of its
arrays; other fields are passed through. The views are only valid while the arrays they
view are alive, so they are made at a kernel's entry (`sim.kernels.advance`), from the
arguments Python passed, which stay alive for the whole call, and never returned or stored.
The threaded passes receive views as arguments: a ``parallel=True`` kernel cannot call
`borrowed` itself (the function Numba generates for a prange body does not know the
structures' classes by name).
"""

from numba import types
from numba.core import cgutils, ir_utils
from numba.extending import intrinsic, overload


@intrinsic
def _view(typingctx, arr):
    """The array struct of ``arr`` with null meminfo and parent: unowned, uncounted."""
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, sig, args):
        ary = context.make_array(arr)(context, builder, value=args[0])
        ary.meminfo = cgutils.get_null_value(ary.meminfo.type)
        ary.parent = cgutils.get_null_value(ary.parent.type)
        return ary._getvalue()

    return arr(arr), codegen


def borrowed(x):
    """x with every array (x itself, or a field of the namedtuple x) an uncounted view."""


def _aliases_its_argument(lhs, args, alias_map, arg_aliases):
    ir_utils._add_alias(lhs, args[0].name, alias_map, arg_aliases)


# Numba's dead-code elimination (run after it inlines a function) drops a store into an
# array it believes no one reads afterwards: one not derived from the arguments. Told that
# borrowed(x) is x, it keeps the stores made through the view (without this, zeroing the
# forces through a borrowed structure in the run loop was silently removed).
ir_utils.alias_func_extensions[("borrowed", __name__)] = _aliases_its_argument


@overload(borrowed)
def _borrowed(x):
    if isinstance(x, types.Array):
        return lambda x: _view(x)
    if isinstance(x, types.BaseNamedTuple) and any(isinstance(t, types.Array) for t in x):
        fields = ", ".join(f"borrowed(x[{k}])" for k in range(len(x)))
        scope = {"cls": x.instance_class, "borrowed": borrowed}
        exec(f"def rebuilt(x):\n    return cls({fields})\n", scope)
        return scope["rebuilt"]
    return lambda x: x
