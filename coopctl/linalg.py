"""The algebra the model is written in: vectors as tuples of scalars, 3x3 matrices as tuples of rows.

Every component is a JAX array of one broadcastable shape (`()` for one sample, `(B,)` for a
struct-of-arrays batch, `(block,)` inside a Pallas kernel) or a Python float known while tracing
(a scene compiled in as constants). Products with known zeros and ones and sums with known
zeros fold away while tracing, so an axis-aligned frame or a zero offset costs nothing.
Written this way, the model's step is one elementwise graph: under `vmap` it is a struct of
arrays that XLA fuses into a few loops, and the same code runs inside a Pallas kernel.

`lift` gives a function on tuples an array interface too: arguments (..., k) are split into
their components, the result stacked back.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np


def known(x) -> bool:
    """Whether `x` is a number known while tracing (a Python int or float)."""
    return isinstance(x, (int, float))


def mul(a, b):
    """a b, folding known zeros and ones."""
    if known(a):
        if a == 0:
            return 0.0
        if a == 1:
            return b
    if known(b):
        if b == 0:
            return 0.0
        if b == 1:
            return a
    return a * b


def add(a, b):
    """a + b, folding known zeros."""
    if known(a) and a == 0:
        return b
    if known(b) and b == 0:
        return a
    return a + b


def sub(a, b):
    """a - b, folding known zeros."""
    if known(b) and b == 0:
        return a
    if known(a) and a == 0:
        return -b
    return a - b


def total(*xs):
    """x_1 + ... + x_n, folding known zeros."""
    return functools.reduce(add, xs)


def vadd(a, b):
    return tuple(add(x, y) for x, y in zip(a, b))


def vsub(a, b):
    return tuple(sub(x, y) for x, y in zip(a, b))


def scale(s, a):
    return tuple(mul(s, x) for x in a)


def dot(a, b):
    return total(*(mul(x, y) for x, y in zip(a, b)))


def cross(a, b):
    return (sub(mul(a[1], b[2]), mul(a[2], b[1])), sub(mul(a[2], b[0]), mul(a[0], b[2])),
            sub(mul(a[0], b[1]), mul(a[1], b[0])))


def mv(a, v):
    """A v."""
    return tuple(dot(row, v) for row in a)


def mt(a):
    """A^T."""
    return tuple(zip(*a))


def mm(a, b):
    """A B."""
    cols = mt(b)
    return tuple(tuple(dot(row, c) for c in cols) for row in a)


def madd(a, b):
    return tuple(vadd(r, s) for r, s in zip(a, b))


def msub(a, b):
    return tuple(vsub(r, s) for r, s in zip(a, b))


def mneg(a):
    return tuple(tuple(sub(0.0, x) for x in row) for row in a)


def skew(r):
    """[r]x, with [r]x v = r x v."""
    x, y, z = r
    return ((0.0, sub(0.0, z), y), (z, 0.0, sub(0.0, x)), (sub(0.0, y), x, 0.0))


def diag(d):
    """diag(d), known zeros off the diagonal."""
    n = len(d)
    return tuple(tuple(d[i] if i == j else 0.0 for j in range(n)) for i in range(n))


def iso(d):
    """The common value of a vector `d` known to be constant (c, c, c): known equal numbers, or
    one traced value in every entry (`share`); else None."""
    if all(x is d[0] for x in d):
        return d[0]
    return d[0] if all(known(x) for x in d) and all(x == d[0] for x in d) else None


def share(d, nominal):
    """A vector or matrix `d` that is `nominal` (concrete, the same shape) times one finite factor,
    with what that keeps known: 0.0 where `nominal` is 0, and entries equal in `nominal` one value
    (the first one's), as they are to the bit; so `iso` and the known zeros fold as in the scene."""
    nominal = np.asarray(nominal, np.float64)
    if nominal.ndim == 2:
        flat = share(tuple(x for row in d for x in row), nominal.ravel())
        return tuple(flat[i * len(row):(i + 1) * len(row)] for i, row in enumerate(d))
    first = {}
    return tuple(0.0 if v == 0 else d[first.setdefault(float(v), i)] for i, v in enumerate(nominal))


def iso_m(a):
    """The c of a matrix known to be c I, else None."""
    off = all(known(a[i][j]) and a[i][j] == 0 for i in range(len(a)) for j in range(len(a)) if i != j)
    return iso([a[i][i] for i in range(len(a))]) if off else None


def inv3(a):
    """Inverse of a 3x3 matrix by the adjugate."""
    c = lambda i, j: a[i][j]
    d = lambda i, j, k, l: sub(mul(c(*i), c(*j)), mul(c(*k), c(*l)))
    cof = ((d((1, 1), (2, 2), (1, 2), (2, 1)), d((0, 2), (2, 1), (0, 1), (2, 2)), d((0, 1), (1, 2), (0, 2), (1, 1))),
           (d((1, 2), (2, 0), (1, 0), (2, 2)), d((0, 0), (2, 2), (0, 2), (2, 0)), d((0, 2), (1, 0), (0, 0), (1, 2))),
           (d((1, 0), (2, 1), (1, 1), (2, 0)), d((0, 1), (2, 0), (0, 0), (2, 1)), d((0, 0), (1, 1), (0, 1), (1, 0))))
    inv_det = 1.0 / total(mul(c(0, 0), cof[0][0]), mul(c(0, 1), cof[1][0]), mul(c(0, 2), cof[2][0]))
    return tuple(tuple(mul(x, inv_det) for x in row) for row in cof)


def blocks(h):
    """The 3x3 blocks (a, b, c, d) of a 6x6 matrix [[a, b], [c, d]]."""
    return (tuple(r[:3] for r in h[:3]), tuple(r[3:] for r in h[:3]),
            tuple(r[:3] for r in h[3:]), tuple(r[3:] for r in h[3:]))


def block(a, b, c, d):
    """The 6x6 matrix [[a, b], [c, d]] of four 3x3 blocks."""
    return tuple(ra + rb for ra, rb in zip(a, b)) + tuple(rc + rd for rc, rd in zip(c, d))


def solve6(h, r):
    """Solve h x = r for a 6x6 matrix with invertible 3x3 blocks, by the Schur complement of its
    upper-left block: exact for the SPD matrices of the plant and G G^T."""
    a, b, c, d = blocks(h)
    r1, r2 = r[:3], r[3:]
    ai = inv3(a)
    ai_b = mm(ai, b)
    s = msub(d, mm(c, ai_b))
    ai_r1 = mv(ai, r1)
    x2 = mv(inv3(s), vsub(r2, mv(c, ai_r1)))
    return vsub(ai_r1, mv(ai_b, x2)) + x2


# -- arrays <-> tuples ------------------------------------------------------------------------
# Kinds: "s" a scalar (unchanged), "v" a vector (..., k), "m" a matrix (..., k, l), "V" a list of
# vectors (..., n, k), "." anything else (passed as it is).

def split(x, kind: str):
    """An array as tuples of its components (of shape `x.shape[:-1]` or `[:-2]`)."""
    if kind in "s.":
        return x
    x = x if isinstance(x, np.ndarray) else jnp.asarray(x)
    if kind == "v":
        return tuple(x[..., j] for j in range(x.shape[-1]))
    if kind == "m":
        return tuple(tuple(x[..., i, j] for j in range(x.shape[-1])) for i in range(x.shape[-2]))
    if kind == "V":
        return [split(x[..., i, :], "v") for i in range(x.shape[-2])]
    raise ValueError(f"unknown kind {kind!r}")


def _stack(xs, axis=-1):
    return jnp.stack(jnp.broadcast_arrays(*(jnp.asarray(x) for x in xs)), axis)


def join(x, kind: str):
    """Tuples of components as one array (the inverse of `split`)."""
    if kind == ".":
        return x
    if kind == "s":
        return jnp.asarray(x)
    if kind == "v":
        return _stack(x)
    if kind == "m":
        return _stack([_stack(row) for row in x], -2)
    if kind == "V":
        return _stack([join(v, "v") for v in x], -2)
    raise ValueError(f"unknown kind {kind!r}")


def is_tuple_form(x) -> bool:
    return isinstance(x, (tuple, list))


def lift(signature: str):
    """Decorate a function written on tuples so that it takes arrays too: "vv->v" says its
    arguments are vectors and it returns one (kinds as `split`; several outputs "vs->vs").
    Called with tuples (any vector argument a tuple), it runs as written."""
    ins, outs = signature.split("->")

    def wrap(f):
        @functools.wraps(f)
        def g(*args):
            if any(k in "vmV" and is_tuple_form(a) for a, k in zip(args, ins)):
                return f(*args)
            out = f(*(split(a, k) for a, k in zip(args, ins)))
            if len(outs) == 1:
                return join(out, outs)
            return tuple(join(o, k) for o, k in zip(out, outs))

        g.tuple_form = f
        return g

    return wrap
