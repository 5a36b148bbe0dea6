"""Load allocation (paper eq. 23): the object wrench split among the arms with G^+.

`G^+ = G^T (G G^T)^-1`, so arm i's share of an object wrench h_o is `T(r_i) y` with
`(G G^T) y = h_o`. Wrenches are world frame; arm wrenches act about their grasp points,
the object wrench about the COM. Offsets r and arm wrenches h are lists over the arms
(tuples) or arrays (N, 3) and (N, 6).
"""

from __future__ import annotations

import functools

from coopctl import grasp, quat
from coopctl import linalg as la


@la.lift("Vv->V")
def split(r, h_o):
    """Moore-Penrose split: N arm wrenches (6) from offsets r (N x 3) and object wrench h_o (6)."""
    y = la.solve6(grasp.gram.tuple_form(r), h_o)
    return [grasp.twist_at(ri, y) for ri in r]


@la.lift("VV->v")
def net(r, h):
    """G h = sum_i T(r_i)^T h_i: the net wrench (6) at the origin of arm wrenches h (N x 6)."""
    return functools.reduce(la.vadd, [grasp.wrench_to_origin(ri, hi) for ri, hi in zip(r, h)])


@la.lift("VV->V")
def internal(r, h):
    """(I - G^+ G) h: the internal (squeezing) part (N x 6) of arm wrenches h (N x 6)."""
    return [la.vsub(hi, si) for hi, si in zip(h, split(r, net(r, h)))]


@la.lift("VV->ss")
def internal_norms(r, h):
    """Norms of the internal part: (force over all arms' 3N components, torque likewise)."""
    hi = internal(r, h)
    return (quat.safe_norm(tuple(x for v in hi for x in v[:3])), quat.safe_norm(tuple(x for v in hi for x in v[3:])))
