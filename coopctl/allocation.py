"""Load allocation (paper eq. 23): the object wrench split among the arms with G^+.

`G^+ = G^T (G G^T)^-1`, so arm i's share of an object wrench h_o is `T(r_i) y` with
`(G G^T) y = h_o`. Wrenches are world frame; arm wrenches act about their grasp points,
the object wrench about the COM.
"""

from __future__ import annotations

import jax.numpy as jnp

from coopctl import grasp, linalg, quat


def split(r, h_o, ops=linalg.FUSED):
    """Moore-Penrose split: (N, 6) arm wrenches from offsets r (N, 3) and object wrench h_o (6,)."""
    y = ops.solve6(grasp.gram(r), h_o)
    return grasp.twist_at(r, jnp.broadcast_to(y, r.shape[:-1] + (6,)))


def net(r, h):
    """G h = sum_i T(r_i)^T h_i: the net wrench (6,) at the origin of arm wrenches h (N, 6)."""
    return linalg.total(grasp.wrench_to_origin(r, h), -2)


def internal(r, h, ops=linalg.FUSED):
    """(I - G^+ G) h: the internal (squeezing) part (N, 6) of arm wrenches h (N, 6)."""
    return h - split(r, net(r, h), ops)


def internal_norms(r, h, ops=linalg.FUSED):
    """Norms of the internal part: (force over all arms' 3N components, torque likewise)."""
    hi = internal(r, h, ops)
    flat = lambda x: x.reshape(x.shape[:-2] + (-1,))
    return quat.safe_norm(flat(hi[..., :3])), quat.safe_norm(flat(hi[..., 3:]))
