"""Small dense linear algebra written elementwise, so that under `vmap` every operation is a
fused loop over the batch instead of a tiny batched matrix product or LAPACK call.

`reference` variants use `jnp.einsum` and `jnp.linalg.solve`; the tests hold the two equal.
"""

from __future__ import annotations

import jax.numpy as jnp


def total(x, axis=-1, keepdims=False):
    """Sum over a short axis, unrolled: XLA fuses additions, while a reduction op over a tiny
    axis of a batched array runs an order of magnitude slower on the CPU."""
    x = jnp.moveaxis(x, axis, -1)
    out = x[..., 0]
    for j in range(1, x.shape[-1]):
        out = out + x[..., j]
    return jnp.expand_dims(out, axis) if keepdims else out


def mv(a, v):
    """a @ v for (..., m, n) and (..., n), the sum over n unrolled (no reduction op)."""
    out = a[..., :, 0] * v[..., None, 0]
    for j in range(1, a.shape[-1]):
        out = out + a[..., :, j] * v[..., None, j]
    return out


def mm(a, b):
    """a @ b for (..., m, k) and (..., k, n), the sum over k unrolled."""
    out = a[..., :, 0, None] * b[..., None, 0, :]
    for j in range(1, a.shape[-1]):
        out = out + a[..., :, j, None] * b[..., None, j, :]
    return out


def inv3(a):
    """Inverse of (..., 3, 3) matrices by the adjugate."""
    c = lambda i, j: a[..., i, j]
    cof = jnp.stack([
        jnp.stack([c(1, 1) * c(2, 2) - c(1, 2) * c(2, 1), c(0, 2) * c(2, 1) - c(0, 1) * c(2, 2), c(0, 1) * c(1, 2) - c(0, 2) * c(1, 1)], -1),
        jnp.stack([c(1, 2) * c(2, 0) - c(1, 0) * c(2, 2), c(0, 0) * c(2, 2) - c(0, 2) * c(2, 0), c(0, 2) * c(1, 0) - c(0, 0) * c(1, 2)], -1),
        jnp.stack([c(1, 0) * c(2, 1) - c(1, 1) * c(2, 0), c(0, 1) * c(2, 0) - c(0, 0) * c(2, 1), c(0, 0) * c(1, 1) - c(0, 1) * c(1, 0)], -1),
    ], -2)
    det = c(0, 0) * cof[..., 0, 0] + c(0, 1) * cof[..., 1, 0] + c(0, 2) * cof[..., 2, 0]
    return cof / det[..., None, None]


def solve6(h, r):
    """Solve h x = r for a (..., 6, 6) matrix with invertible (3, 3) blocks, by the Schur
    complement of its upper-left block: exact for the SPD matrices of the plant and G G^T."""
    a, b = h[..., :3, :3], h[..., :3, 3:]
    c, d = h[..., 3:, :3], h[..., 3:, 3:]
    r1, r2 = r[..., :3], r[..., 3:]
    ai = inv3(a)
    ai_b = mm(ai, b)
    s = d - mm(c, ai_b)
    x2 = mv(inv3(s), r2 - mv(c, mv(ai, r1)))
    x1 = mv(ai, r1) - mv(ai_b, x2)
    return jnp.concatenate([x1, x2], -1)


class Ops:
    """The three kernels a step needs: matrix-vector, matrix-matrix, 6x6 solve."""

    def __init__(self, mv, mm, solve6):
        self.mv, self.mm, self.solve6 = mv, mm, solve6


FUSED = Ops(mv, mm, solve6)
REFERENCE = Ops(
    lambda a, v: jnp.einsum("...ij,...j->...i", a, v),
    jnp.matmul,
    lambda h, r: jnp.linalg.solve(h, r[..., None])[..., 0],
)
IMPLS = {"fused": FUSED, "reference": REFERENCE}
