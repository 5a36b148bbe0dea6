"""The closed loop written scalar by scalar (struct of arrays), for speed.

`rollout.step` works on small vectors and matrices per sample and lets `vmap` batch them;
XLA then runs the step as ~170 separate loop fusions that each go through memory. Here every
quantity of a sample is a separate array (a scalar per sample, shape (B,) or ()), so the whole
step is one elementwise graph over the batch: XLA fuses it into a few loops, and the same
Python code runs inside a Pallas kernel (`impl="pallas"`, GPU) that keeps each sample's state
in registers across the steps of a noise hold. The arithmetic is `rollout.step` +
`loss.guarded_step` for the analytic backend with diagonal arm impedances (the fused path's
assumption); `tests/test_kernel.py` holds it to the reference path within float32 rounding.

Vectors are tuples of arrays; 3x3 matrices tuples of rows.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import loss, quat as _quat, rollout
from coopctl.errors import ConfigError

IMPLS = ("xla", "pallas")


# -- vectors, quaternions and 3x3 matrices as tuples of arrays --------------------------------
# Scenario constants may be plain Python floats (`Const`): products with 0 or 1 and sums with 0
# are then folded while tracing, so a zero offset or an axis-aligned frame costs nothing; an
# isotropic arm impedance (d I) or body inertia (c I) is one too: R d R^T = d I, w x (c w) = 0.

def _known(x):
    return isinstance(x, (int, float))


def _m(a, b):
    """a b, folding known zeros and ones."""
    if _known(a):
        if a == 0:
            return 0.0
        if a == 1:
            return b
    if _known(b):
        if b == 0:
            return 0.0
        if b == 1:
            return a
    return a * b


def _p(a, b):
    """a + b, folding known zeros."""
    if _known(a) and a == 0:
        return b
    if _known(b) and b == 0:
        return a
    return a + b


def _s(a, b):
    """a - b, folding known zeros."""
    if _known(b) and b == 0:
        return a
    if _known(a) and a == 0:
        return -b
    return a - b


def _sum(*xs):
    return functools.reduce(_p, xs)


def _add(a, b):
    return tuple(_p(x, y) for x, y in zip(a, b))


def _sub(a, b):
    return tuple(_s(x, y) for x, y in zip(a, b))


def _scale(s, a):
    return tuple(_m(s, x) for x in a)


def _dot(a, b):
    return _sum(_m(a[0], b[0]), _m(a[1], b[1]), _m(a[2], b[2]))


def _cross(a, b):
    return (_s(_m(a[1], b[2]), _m(a[2], b[1])), _s(_m(a[2], b[0]), _m(a[0], b[2])), _s(_m(a[0], b[1]), _m(a[1], b[0])))


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (_s(_s(_s(_m(aw, bw), _m(ax, bx)), _m(ay, by)), _m(az, bz)),
            _s(_sum(_m(aw, bx), _m(ax, bw), _m(ay, bz)), _m(az, by)),
            _sum(_s(_m(aw, by), _m(ax, bz)), _m(ay, bw), _m(az, bx)),
            _sum(_s(_p(_m(aw, bz), _m(ax, by)), _m(ay, bx)), _m(az, bw)))


def _qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


def _rotate(q, v):
    """R(q) v, as `quat.rotate`."""
    u = q[1:]
    t = _scale(2.0, _cross(u, v))
    return _add(_add(v, _scale(q[0], t)), _cross(u, t))


def _qerr(q, qd):
    d = _qmul(q, _qconj(qd))
    s = (2.0 if d[0] >= 0 else -2.0) if _known(d[0]) else jnp.where(d[0] >= 0, 2.0, -2.0)
    return (_m(s, d[1]), _m(s, d[2]), _m(s, d[3]))


def _qintegrate(q, w, dt):
    """normalize(exp(dt w / 2) (x) q), as `quat.integrate`."""
    phi = _scale(dt, w)
    th2 = _dot(phi, phi)
    small = th2 < 1e-8
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    c = jnp.where(small, 1.0 - th2 / 8.0, jnp.cos(th / 2))
    s = jnp.where(small, 0.5 - th2 / 48.0, jnp.sin(th / 2) / th)
    out = _qmul((c,) + _scale(s, phi), q)
    n = jnp.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2] + out[3] * out[3])
    return tuple(x / n for x in out)


def _matrix(q):
    w, x, y, z = q
    two = lambda a, b, c, d, sign: _m(2.0, (_p if sign > 0 else _s)(_m(a, b), _m(c, d)))
    diag = lambda a, b: _s(1.0, _m(2.0, _p(_m(a, a), _m(b, b))))
    return ((diag(y, z), two(x, y, w, z, -1), two(x, z, w, y, 1)),
            (two(x, y, w, z, 1), diag(x, z), two(y, z, w, x, -1)),
            (two(x, z, w, y, -1), two(y, z, w, x, 1), diag(x, y)))


def _mv(a, v):
    return tuple(_dot(row, v) for row in a)


def _mm(a, b):
    cols = tuple(zip(*b))
    return tuple(tuple(_dot(row, c) for c in cols) for row in a)


def _mt(a):
    return tuple(zip(*a))


def _madd(a, b):
    return tuple(_add(r, s) for r, s in zip(a, b))


def _msub(a, b):
    return tuple(_sub(r, s) for r, s in zip(a, b))


def _skew(r):
    x, y, z = r
    return ((0.0, _s(0.0, z), y), (z, 0.0, _s(0.0, x)), (_s(0.0, y), x, 0.0))


def _iso(d):
    """The common value of a diagonal `d` (3) known to be isotropic, else None."""
    return d[0] if all(_known(x) for x in d) and d[0] == d[1] == d[2] else None


def _iso_m(a):
    """The c of a 3x3 matrix known to be c I, else None."""
    off = all(_known(a[i][j]) and a[i][j] == 0 for i in range(3) for j in range(3) if i != j)
    return _iso([a[i][i] for i in range(3)]) if off else None


def _diag(d):
    """diag(d) for d (3), known zeros off the diagonal."""
    return tuple(tuple(d[i] if i == j else 0.0 for j in range(3)) for i in range(3))


def _rmrt(rot, a):
    """R A R^T; c I when A is known to be c I (an isotropic body costs nothing)."""
    c = _iso_m(a)
    if c is not None:
        return _diag((c, c, c))
    rot = rot()
    return _mm(_mm(rot, a), _mt(rot))


def _rdr(rot, d):
    """R diag(d) R^T (`rot` a thunk: never built for an isotropic d)."""
    return _rmrt(rot, _diag(d))


def _gyro(w, jw):
    """w x (J w); zero when J is known to be c I."""
    return (0.0, 0.0, 0.0) if _iso_m(jw) is not None else _cross(w, _mv(jw, w))


def _inv3(a):
    """Adjugate inverse, as `linalg.inv3`."""
    c = lambda i, j: a[i][j]
    d = lambda i, j, k, l: _s(_m(c(*i), c(*j)), _m(c(*k), c(*l)))
    cof = ((d((1, 1), (2, 2), (1, 2), (2, 1)), d((0, 2), (2, 1), (0, 1), (2, 2)), d((0, 1), (1, 2), (0, 2), (1, 1))),
           (d((1, 2), (2, 0), (1, 0), (2, 2)), d((0, 0), (2, 2), (0, 2), (2, 0)), d((0, 2), (1, 0), (0, 0), (1, 2))),
           (d((1, 0), (2, 1), (1, 1), (2, 0)), d((0, 1), (2, 0), (0, 0), (2, 1)), d((0, 0), (1, 1), (0, 1), (1, 0))))
    inv_det = 1.0 / _sum(_m(c(0, 0), cof[0][0]), _m(c(0, 1), cof[1][0]), _m(c(0, 2), cof[2][0]))
    return tuple(tuple(_m(x, inv_det) for x in row) for row in cof)


def _solve6(a, b, c, d, r1, r2):
    """[[a, b], [c, d]] x = (r1, r2) by the Schur complement of a, as `linalg.solve6`."""
    ai = _inv3(a)
    ai_b = _mm(ai, b)
    s = _msub(d, _mm(c, ai_b))
    ai_r1 = _mv(ai, r1)
    x2 = _mv(_inv3(s), _sub(r2, _mv(c, ai_r1)))
    return _sub(ai_r1, _mv(ai_b, x2)), x2


def _gram_solve(r, h1, h2):
    """(G G^T) y = h for grasp offsets r (N vectors): y as (force part, torque part)."""
    n = float(len(r))
    sks = [_skew(ri) for ri in r]
    s = functools.reduce(_madd, sks)
    ss = functools.reduce(_madd, [_mm(k, k) for k in sks])
    eye = _diag((n, n, n))
    neg_s = tuple(tuple(_s(0.0, x) for x in row) for row in s)
    return _solve6(eye, neg_s, s, _msub(eye, ss), h1, h2)


# -- state and parameters ---------------------------------------------------------------------

class State(NamedTuple):
    """One sample's loop state and running sums, every leaf a scalar per sample (B,) or ()."""

    pos: tuple
    quat: tuple
    twist: tuple
    ref_pos: tuple
    ref_quat: tuple
    ref_twist: tuple
    phase: jax.Array
    z_mark: jax.Array
    hd: tuple
    step: jax.Array
    acc: loss.Acc  # the running sums of `loss`, leaves per sample


def _split(x):
    """An array (..., k) as a tuple of its k components (..., )."""
    return tuple(x[..., j] for j in range(x.shape[-1]))


def params_of(params: rollout.Params, weights):
    """The scenario's parameters as nested tuples of scalars (leaves () or batched (B,))."""
    p, m = params.plant, params.model
    body = lambda b: dict(
        mass=b.mass, inertia=tuple(_split(row) for row in jnp.moveaxis(b.inertia, -2, 0)),
        grasp_pos=[_split(b.grasp_pos[..., i, :]) for i in range(b.grasp_pos.shape[-2])],
        grasp_quat=[_split(b.grasp_quat[..., i, :]) for i in range(b.grasp_quat.shape[-2])],
        tool_pos=_split(b.tool_pos), tool_quat=_split(b.tool_quat))
    diag = lambda x: [_split(jnp.diagonal(x[..., i, :, :], axis1=-2, axis2=-1)) for i in range(x.shape[-3])]
    mat, pl, nz = params.material, params.plan, params.noise
    return dict(
        plant=body(p), model=body(m), arm_M=diag(params.arms.M), arm_D=diag(params.arms.D), arm_K=diag(params.arms.K),
        gravity=_split(params.gravity), surface_pos=_split(params.surface_pos), surface_quat=_split(params.surface_quat),
        A_f=mat.A_f, A_tau=mat.A_tau, A_n=mat.A_n, k_w=mat.k_w, c_w=mat.c_w, mu=mat.mu,
        plan_pos=_split(pl.pos), plan_quat=_split(pl.quat), selection=_split(pl.selection), force=pl.force,
        pass_length=pl.pass_length, down=pl.step, x_start=pl.x_start, wrench=_split(pl.wrench), tau_h=pl.tau_h,
        noise_sensor=nz.sensor, noise_model=nz.model, noise_arm=nz.arm,
        sensor_bias=_split(params.sensor_bias), meas_offset=_split(params.meas_offset),
        init_pos=_split(params.init.pos), weights=_split(weights))


def init(params: rollout.Params, batch_shape=()) -> State:
    """The initial `State` of `rollout.init`, broadcast to `batch_shape`."""
    s = rollout.init(params)
    dt = params.gravity.dtype
    b = lambda x: jnp.broadcast_to(x, batch_shape + x.shape)
    z = b(jnp.zeros((), dt))
    return State(
        _split(b(s.plant.pos)), _split(b(s.plant.quat)), _split(b(s.plant.twist)),
        _split(b(s.ref.pos)), _split(b(s.ref.quat)), _split(b(s.ref.twist)),
        b(s.phase.phase), b(s.phase.z_mark), _split(b(s.phase.hd)), b(s.step),
        loss.Acc(z, z, z, z, b(jnp.zeros((), jnp.int32)), b(jnp.zeros((), bool)), b(jnp.zeros((), bool))))


# -- the step ---------------------------------------------------------------------------------

def _tool(p, body, pos, q, nu):
    """`rollout.tool_in_surface`: tool (pos, quat, lin vel, ang vel) in {C} and r_t (world)."""
    r = _rotate(q, body["tool_pos"])
    v = _add(nu[:3], _cross(nu[3:], r))
    qc = _qconj(p["surface_quat"])
    pos_c = _rotate(qc, _sub(_add(pos, r), p["surface_pos"]))
    return pos_c, _qmul(qc, _qmul(q, body["tool_quat"])), _rotate(qc, v), _rotate(qc, nu[3:]), r


def _measure(p, pos, q, nu):
    o = _rotate(q, p["meas_offset"])
    return _add(pos, o), q, _add(nu[:3], _cross(nu[3:], o)) + nu[3:]


def _env(cfg, p, pos_c, vel_c):
    """`environment.wrench` in {C}: (force, torque)."""
    depth = jnp.maximum(pos_c[1], 0.0)
    vx, vz = vel_c[0], vel_c[2]
    zero = 0.0 * depth
    if cfg.environment == "cutting":
        speed = jnp.sqrt(vx * vx + vz * vz + _quat.EPS_SPEED ** 2)
        ad = p["A_f"] * depth
        return (ad * vx, p["A_n"] * depth * speed, ad * vz), (zero, p["A_tau"] * depth * speed, zero)
    if cfg.environment != "wall":  # static: a model this path does not know is an error, never the wall
        raise ValueError(f"kernel: no environment model {cfg.environment!r} (known: {COVERED['environment']})")
    speed = jnp.sqrt(vx * vx + vz * vz + _quat.EPS_SPEED ** 2)
    fn = jnp.where(depth > 0, jnp.maximum(p["k_w"] * depth + p["c_w"] * vel_c[1], 0.0), 0.0)
    fr = p["mu"] * fn / speed
    return (fr * vx, fn, fr * vz), (zero, zero, zero)


def _apply_diag(rot, d, x):
    """(R diag(d) R^T) x (`rot` a thunk: never built for an isotropic d)."""
    c = _iso(d)
    if c is not None:
        return _scale(c, x)
    rot = rot()
    y = _mv(_mt(rot), x)
    return _mv(rot, (d[0] * y[0], d[1] * y[1], d[2] * y[2]))


def step(cfg: rollout.Config, p, gains, s: State, held, skip: int = 0):
    """One guarded closed-loop step (`loss.guarded_step`) of every sample, elementwise.

    `p` from `params_of`; gains (M, D, K) tuples of 6 scalars; `held` the noise over this step:
    (n_s 6, h~_o 6, h~_i N x 6) scalars, or None with noise off; the first `skip` steps are not
    counted in the sums. Returns the next `State`.
    """
    dt = cfg.dt
    n = len(p["plant"]["grasp_pos"])
    pos, q, nu = s.pos, s.quat, s.twist
    # Measurement, environment, sensor.
    m_pos, m_q, m_nu = _measure(p, pos, q, nu)
    tpos, tquat, tvel, tomg, _ = _tool(p, p["plant"], pos, q, nu)
    he_f, he_t = _env(cfg, p, tpos, tvel)
    if held is not None:
        n_s, h_obj, h_arm = held
        hm = _add(_add(he_f + he_t, n_s), p["sensor_bias"])
    else:
        hm = _add(he_f + he_t, p["sensor_bias"])
    qc = p["surface_quat"]
    hm_f, hm_t = _rotate(qc, hm[:3]), _rotate(qc, hm[3:])
    # HIC on the measured (or reference) tool, with the model's tool.
    if cfg.feedback == "measured":
        src_pos, src_q, src_nu = m_pos, m_q, m_nu
    else:
        src_pos, src_q, src_nu = s.ref_pos, s.ref_quat, s.ref_twist
    mpos, mquat, mvel, momg, r_t_src = _tool(p, p["model"], src_pos, src_q, src_nu)
    gm, gd, gk = gains
    e = _sub(mpos, p["plan_pos"]) + _qerr(mquat, p["plan_quat"])
    tw = mvel + momg
    a_c = tuple(
        jnp.where(p["selection"][j] > 0.5, -(gd[j] * tw[j] + gk[j] * e[j] + hm[j]) / gm[j],
                  (s.hd[j] - hm[j] - gd[j] * tw[j]) / gm[j]) for j in range(6))
    alpha = _rotate(qc, a_c[3:])
    w_src = src_nu[3:]
    a_lin = _sub(_sub(_rotate(qc, a_c[:3]), _cross(alpha, r_t_src)), _cross(w_src, _cross(w_src, r_t_src)))
    # Inverse dynamics (eq. 22) on the measurement and the model, allocation (eq. 23).
    mdl = p["model"]
    jw_m = _rmrt(lambda: _matrix(m_q), mdl["inertia"])
    w_m = m_nu[3:]
    r_hat = [_rotate(m_q, g) for g in mdl["grasp_pos"]]
    r_t_hat = _rotate(m_q, mdl["tool_pos"])
    g = p["gravity"]
    ho_f = _add(_sub(_scale(mdl["mass"], a_lin), _scale(mdl["mass"], g)), hm_f)
    ho_t = _add(_add(_mv(jw_m, alpha), _gyro(w_m, jw_m)), _add(_cross(r_t_hat, hm_f), hm_t))
    y_f, y_t = _gram_solve(r_hat, ho_f, ho_t)
    # Arm references from the reference object (eq. 24).
    w_ref = s.ref_twist[3:]
    tgt = []
    for i in range(n):
        r = _rotate(s.ref_quat, mdl["grasp_pos"][i])
        tgt.append(dict(
            pos=_add(s.ref_pos, r), quat=_qmul(s.ref_quat, mdl["grasp_quat"][i]),
            v=_add(s.ref_twist[:3], _cross(w_ref, r)),
            a=_add(_add(a_lin, _cross(alpha, r)), _cross(w_ref, _cross(w_ref, r))),
            f=_add(y_f, _cross(y_t, r_hat[i])), t=y_t))
    # The plant: object and arm impedances solved together (`dynamics.acceleration`).
    pl = p["plant"]
    w = nu[3:]
    jw = _rmrt(lambda: _matrix(q), pl["inertia"])
    a11 = _diag((pl["mass"],) * 3)
    a12 = a21 = None
    a22 = jw
    rhs_f = _scale(pl["mass"], g)
    rhs_t = _scale(-1.0, _gyro(w, jw))
    arms = []
    for i in range(n):
        r = _rotate(q, pl["grasp_pos"][i])
        qi = _qmul(q, pl["grasp_quat"][i])
        ri = functools.cache(lambda qi=qi: _matrix(qi))  # R(q_i), built on first use: never for an isotropic arm
        vi = _add(nu[:3], _cross(w, r))
        b_lin = _cross(w, _cross(w, r))
        t = tgt[i]
        e_lin = _sub(_add(pos, r), t["pos"])
        e_ang = _qerr(qi, t["quat"])
        dm, dd, dk = p["arm_M"][i], p["arm_D"][i], p["arm_K"][i]
        k_f = _sub(_sub(_sub(t["f"], _apply_diag(ri, dm[:3], _sub(b_lin, t["a"]))),
                        _apply_diag(ri, dd[:3], _sub(vi, t["v"]))), _apply_diag(ri, dk[:3], e_lin))
        k_t = _sub(_sub(_sub(t["t"], _apply_diag(ri, dm[3:], _scale(-1.0, alpha))),
                        _apply_diag(ri, dd[3:], _sub(w, w_ref))), _apply_diag(ri, dk[3:], e_ang))
        if held is not None:
            k_f, k_t = _add(k_f, h_arm[i][:3]), _add(k_t, h_arm[i][3:])
        am, bm, sk = _rdr(ri, dm[:3]), _rdr(ri, dm[3:]), _skew(r)
        sa = _mm(sk, am)
        neg_as = tuple(tuple(_s(0.0, x) for x in row) for row in _mm(am, sk))
        a11 = _madd(a11, am)
        a12 = neg_as if a12 is None else _madd(a12, neg_as)
        a21 = sa if a21 is None else _madd(a21, sa)
        a22 = _madd(a22, _msub(bm, _mm(sa, sk)))
        rhs_f = _add(rhs_f, k_f)
        rhs_t = _add(rhs_t, _add(_cross(r, k_f), k_t))
        arms.append((r, ri, dm, k_f, k_t))
    r_t = _rotate(q, pl["tool_pos"])
    he_wf, he_wt = _rotate(qc, he_f), _rotate(qc, he_t)
    rhs_f = _sub(rhs_f, he_wf)
    rhs_t = _sub(rhs_t, _add(_cross(r_t, he_wf), he_wt))
    if held is not None:
        rhs_f, rhs_t = _add(rhs_f, h_obj[:3]), _add(rhs_t, h_obj[3:])
    ao_lin, ao_ang = _solve6(a11, a12, a21, a22, rhs_f, rhs_t)
    h_arm_out = []
    for r, ri, dm, k_f, k_t in arms:
        h_arm_out.append((_sub(k_f, _apply_diag(ri, dm[:3], _add(ao_lin, _cross(ao_ang, r)))),
                          _sub(k_t, _apply_diag(ri, dm[3:], ao_ang))))
    # Internal force of the arm wrenches on the true grasp offsets.
    net_f = functools.reduce(_add, [hf for hf, _ in h_arm_out])
    net_t = functools.reduce(_add, [_add(_cross(a[0], hf), ht) for a, (hf, ht) in zip(arms, h_arm_out)])
    z_f, z_t = _gram_solve([a[0] for a in arms], net_f, net_t)
    f_int_sq = 0.0
    for (r, *_), (hf, _) in zip(arms, h_arm_out):
        d = _sub(hf, _add(z_f, _cross(z_t, r)))
        f_int_sq = f_int_sq + _dot(d, d)
    f_int = jnp.where(f_int_sq > 0, jnp.sqrt(jnp.where(f_int_sq > 0, f_int_sq, 1.0)), 0.0)
    # Integrate plant and reference (semi-implicit Euler).
    nu2 = _add(nu, _scale(dt, ao_lin + ao_ang))
    pos2 = _add(pos, _scale(dt, nu2[:3]))
    q2 = _qintegrate(q, nu2[3:], dt)
    rnu2 = _add(s.ref_twist, _scale(dt, a_lin + alpha))
    rpos2 = _add(s.ref_pos, _scale(dt, rnu2[:3]))
    rq2 = _qintegrate(s.ref_quat, rnu2[3:], dt)
    # Schedule.
    new_pos_c = _tool(p, p["model"], *_measure(p, pos2, q2, nu2))[0]
    hd2, phase2, z_mark2 = _advance(cfg, p, s, new_pos_c)
    # Metrics of this step (true tool, true h_e, the filter's h^d before the update).
    he = he_f + he_t
    e_true = _sub(tpos, p["plan_pos"]) + _qerr(tquat, p["plan_quat"])
    on = s.step >= skip if skip else None
    fsq = msq = 0.0
    for j in range(6):
        sel = p["selection"][j] > 0.5
        ferr = jnp.where(sel, 0.0, s.hd[j] - he[j])
        merr = jnp.where(sel, p["weights"][j] * e_true[j], 0.0)
        fsq, msq = fsq + ferr * ferr, msq + merr * merr
    won = 1.0 if on is None else jnp.where(on, 1.0, 0.0)
    # Guard: a non-finite or out-of-bounds sample is frozen and flagged.
    leaves = pos2 + q2 + nu2 + rpos2 + rq2 + rnu2
    finite = functools.reduce(lambda a, b: a + b, [0.0 * x for x in leaves]) == 0.0  # 0 x is NaN unless x is finite
    far = functools.reduce(jnp.maximum, [jnp.abs(a - b) for a, b in zip(pos2, p["init_pos"])]) > loss.BOUND_POS
    fast = functools.reduce(jnp.maximum, [jnp.abs(x) for x in nu2]) > loss.BOUND_SPEED
    a = s.acc
    dead = a.diverged | ~finite | far | fast
    keep = lambda new, old: jnp.where(dead, old, new)
    kt = lambda new, old: tuple(keep(a, b) for a, b in zip(new, old))
    internal = jnp.maximum(a.internal_max, f_int)
    if on is not None:
        internal = jnp.where(on, internal, a.internal_max)
    return State(
        kt(pos2, pos), kt(q2, q), kt(nu2, nu), kt(rpos2, s.ref_pos), kt(rq2, s.ref_quat), kt(rnu2, s.ref_twist),
        keep(phase2, s.phase), keep(z_mark2, s.z_mark), kt(hd2, s.hd), s.step + 1,
        loss.Acc(keep(a.force_sq + won * fsq, a.force_sq), keep(a.motion_sq + won * msq, a.motion_sq),
                 keep(a.depth_sq + won * e_true[1] * e_true[1], a.depth_sq), keep(internal, a.internal_max),
                 keep(a.steps + (1 if on is None else jnp.where(on, 1, 0)), a.steps), dead,
                 a.nonfinite | (~a.diverged & ~finite)))


def _advance(cfg, p, s, pos_c):
    """`schedule.advance`: (filtered h^d, phase, z mark)."""
    tau = p["tau_h"]
    if _known(tau):  # evaluated now, as XLA would (Pallas lowers exp of a 0-d f64 as f32)
        with jax.ensure_compile_time_eval():
            alpha = float(1.0 - jnp.exp(jnp.asarray(-cfg.dt, s.hd[0].dtype) / tau))
    else:
        alpha = 1.0 - jnp.exp(-cfg.dt / tau)
    ph = s.phase
    if cfg.schedule == "constant":
        tgt = p["wrench"]
    else:
        f = p["force"]
        zero = 0.0 * f
        fx = jnp.where(ph == 0, -f, jnp.where(ph == 2, f, zero))
        fz = jnp.where((ph == 1) | (ph == 3), -f, zero)
        tgt = (fx, zero, fz, zero, zero, zero)
    hd = tuple(h + alpha * (t - h) for h, t in zip(s.hd, tgt))
    if cfg.schedule == "constant":
        return hd, ph, s.z_mark
    x, z = pos_c[0], pos_c[2]
    done = jnp.where(ph == 0, x <= p["x_start"] - p["pass_length"],
                     jnp.where(ph == 2, x >= p["x_start"], z <= s.z_mark - p["down"]))
    new = jnp.where(done, (ph + 1) % 4, ph)
    z_mark = jnp.where(done & ((ph == 0) | (ph == 2)), z, s.z_mark)
    return hd, new.astype(ph.dtype), z_mark


# -- drivers ----------------------------------------------------------------------------------

def _draw(cfg, p, keys, idx, n: int, dtype):
    """The noise of hold `idx` for each sample's key (B,), as `noise.sample`."""
    z = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, idx), (12 + 6 * n,)))(keys).astype(dtype)
    sc = lambda pw: jnp.sqrt(pw / cfg.noise_sample_time)
    col = lambda j: z[:, j]
    return (tuple(sc(p["noise_sensor"]) * col(j) for j in range(6)),
            tuple(sc(p["noise_model"]) * col(6 + j) for j in range(6)),
            [tuple(sc(p["noise_arm"]) * col(12 + 6 * i + j) for j in range(6)) for i in range(n)])


def _xla_steps(cfg, p, gains, s, held, length, skip: int, unroll: int):
    """`length` steps: a scan for a static length (differentiable), else a while loop."""
    body = lambda c: step(cfg, p, gains, c, held, skip)
    if isinstance(length, int):
        return jax.lax.scan(lambda c, _: (body(c), None), s, None, length=length, unroll=unroll)[0]
    return jax.lax.fori_loop(0, length, lambda _, c: body(c), s)


def _pow2(n: int) -> int:
    return 1 << max(0, n - 1).bit_length()


def _pallas(body, ins, out_dtypes, count, block: int, interpret: bool, dtype, p_vec=None):
    """`body(count, p_values, values) -> values` over blocks of `block` samples, one program each.

    ins: arrays (B,), packed as the rows of one (R, B) array (integers as floats: counts and
    flags stay far below 2^24); the outputs come back the same way. Triton's coalescing pass
    costs (memory operations) x (ops connected to them)^2 to compile, so the kernel has three:
    rows are read and written in a loop over the row index, each row one value (block,) picked
    out by selects (about R^2 selects a launch, against thousands of operations a step). Every
    value is 1D over the samples: 2D tiles in a kernel this size make ptxas spill.
    p_vec: traced scalars (P,) the body reads as `p_values` (a scenario not compiled in).
    """
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    b = ins[0].shape[-1]
    pad = -b % block
    n_in, n_out = len(ins), len(out_dtypes)
    x = jnp.stack([jnp.asarray(v).astype(dtype) for v in ins])
    x = jnp.pad(x, [(0, 0), (0, pad)], mode="edge")
    pv = jnp.reshape(jnp.asarray(count, dtype), (1,))
    if p_vec is not None:
        pv = jnp.concatenate([pv, p_vec.astype(dtype)])
    pv = jnp.pad(pv, (0, _pow2(pv.shape[0]) - pv.shape[0]))
    n_pv = pv.shape[0]
    like = [v.dtype for v in ins]

    def kernel(p_ref, x_ref, o_ref):
        def read(k, vals):
            row = x_ref[k]
            return [jnp.where(k == j, row, v) for j, v in enumerate(vals)]

        vals = jax.lax.fori_loop(0, n_in, read, [jnp.zeros((block,), dtype)] * n_in)
        vals = [v.astype(d) for v, d in zip(vals, like)]
        outs = [jnp.asarray(v).astype(dtype) for v in
                body(p_ref[0].astype(jnp.int32), [p_ref[k] for k in range(1, n_pv)], vals)]

        def write(k, c):
            o_ref[k] = functools.reduce(lambda a, jv: jnp.where(k == jv[0], jv[1], a), enumerate(outs[1:], 1), outs[0])
            return c

        jax.lax.fori_loop(0, n_out, write, 0)

    spec = lambda rows: pl.BlockSpec((rows, block), lambda i: (0, i))
    res = pl.pallas_call(
        kernel, grid=((b + pad) // block,),
        in_specs=[pl.BlockSpec((n_pv,), lambda i: (0,)), spec(n_in)], out_specs=spec(n_out),
        out_shape=jax.ShapeDtypeStruct((n_out, b + pad), dtype), interpret=interpret,
        compiler_params=None if interpret else plt.CompilerParams(),  # Triton, not Mosaic GPU
    )(pv, x)
    return [res[k, :b].astype(d) for k, d in enumerate(out_dtypes)]


def _held_leaves(held):
    return [] if held is None else list(held[0] + held[1] + tuple(x for arm in held[2] for x in arm))


def _held_of(h, n_arms):
    if not h:
        return None
    return tuple(h[:6]), tuple(h[6:12]), [tuple(h[12 + 6 * i:18 + 6 * i]) for i in range(n_arms)]


def _gain_leaves(gains):
    return list(gains[0] + gains[1] + gains[2])


def _gains_of(g):
    return tuple(g[:6]), tuple(g[6:12]), tuple(g[12:18])


def _floats(xs, mask):
    """The entries of `xs` where `mask` (the float leaves of a state)."""
    return [x for x, m in zip(xs, mask) if m]


def _with_floats(xs, fl, mask):
    """`xs` with its float entries replaced, in order, by `fl`."""
    it = iter(fl)
    return [next(it) if m else x for x, m in zip(xs, mask)]


def _pallas_steps(cfg, p, gains, s, held, length, skip: int, block: int, interpret: bool):
    """`length` steps of every sample in one Pallas kernel: the state stays in registers.
    Scenario parameters are compiled in (`Const`) or travel as traced scalars."""
    s = _flag(s, jnp.int32)
    leaves, tree = jax.tree.flatten(s)
    p_leaves, p_tree = jax.tree.flatten(p)
    if any(jnp.ndim(x) for x in p_leaves):
        raise ValueError("impl='pallas' runs unbatched scenario parameters only (one plant for the batch)")
    const = all(_known(x) for x in p_leaves)  # `Const`: compiled into the kernel
    n_state, n_arms = len(leaves), len(p["plant"]["grasp_pos"])
    dtype = s.acc.force_sq.dtype

    def body(count, pv, vals):
        pk = p if const else jax.tree.unflatten(p_tree, pv[:len(p_leaves)])
        st = _flag(jax.tree.unflatten(tree, vals[:n_state]), bool)
        gn, hv = _gains_of(vals[n_state:n_state + 18]), _held_of(vals[n_state + 18:], n_arms)
        st = jax.lax.fori_loop(0, count, lambda _, c: step(cfg, pk, gn, c, hv, skip), st)
        return jax.tree.leaves(_flag(st, jnp.int32))

    ins = leaves + _gain_leaves(gains) + _held_leaves(held)
    p_vec = None if const else jnp.stack([jnp.asarray(x, dtype) for x in p_leaves])
    out = _pallas(body, ins, [x.dtype for x in leaves], length, block, interpret, dtype, p_vec)
    return _flag(jax.tree.unflatten(tree, out), bool)


# -- reverse mode through the Pallas kernel ---------------------------------------------------
# A custom VJP over the whole rollout (scene compiled in, `Const`): the forward pass keeps the
# state at the start of every segment of holds; the backward pass re-runs a segment keeping the
# state at the start of each hold, and for each hold, last first, one kernel walks the hold's
# steps backwards, recomputing the state before each step from the hold's start (k steps for
# the k-th) and applying `jax.vjp` of that step, the cotangents of the state and gains in
# registers. Nothing per step touches memory. Left out after measuring them on an H100: a trace
# of each hold written by one kernel and read back by the adjoint, with inputs and outputs as 2D
# tiles (20x slower: ptxas fell back to 32 registers and spilled), and units of 5 steps with rows
# moved 4 at a time (less recomputation, yet 7 % slower and 3x the compile).

def _float_mask(dtypes):
    return [jnp.issubdtype(d, jnp.floating) for d in dtypes]


def _pallas_adjoint(cfg, p, gains, s, held, ct, length, skip: int, block: int, interpret: bool):
    """Cotangents of the float leaves of the state `s` at a hold's start and of the 18 gains
    (summed over the hold's `length` steps), from the cotangents `ct` of the state after it."""
    s = _flag(s, jnp.int32)
    leaves, tree = jax.tree.flatten(s)
    mask = _float_mask([x.dtype for x in leaves])
    g_in = _gain_leaves(gains)
    n_state, n_arms, n_ct = len(leaves), len(p["plant"]["grasp_pos"]), len(ct)

    def body(count, _, vals):
        st0, g = vals[:n_state], vals[n_state:n_state + 18]
        hv, c0 = _held_of(vals[n_state + 18:len(vals) - n_ct], n_arms), vals[len(vals) - n_ct:]
        advance = lambda x, gg: jax.tree.leaves(
            _flag(step(cfg, p, _gains_of(gg), _flag(jax.tree.unflatten(tree, x), bool), hv, skip), jnp.int32))

        def one(i, carry):
            c, cg = carry
            row = jax.lax.fori_loop(0, count - 1 - i, lambda _, x: advance(x, g), st0)  # the state before step k
            _, vjp = jax.vjp(lambda fl, gg: _floats(advance(_with_floats(row, fl, mask), gg), mask),
                             _floats(row, mask), g)
            dc, dg = vjp(c)
            return dc, [a + b for a, b in zip(cg, dg)]

        c, cg = jax.lax.fori_loop(0, count, one, (c0, [jnp.zeros_like(x) for x in g]))
        return c + cg

    ins = leaves + g_in + _held_leaves(held) + list(ct)
    out = _pallas(body, ins, [x.dtype for x in ct] + [x.dtype for x in g_in], length, block, interpret,
                  s.acc.force_sq.dtype)
    return out[:n_ct], out[n_ct:]


def _pallas_rollout(cfg, p, n_steps: int, skip: int, block: int, interpret: bool):
    """`(gains 18 arrays (B,), keys (B,), s: State) -> State` after `n_steps`, differentiable in the
    gains in reverse mode (the scene `p` compiled in)."""
    hold = cfg.noise_hold if cfg.noise else 10  # without noise, any stretch (the adjoint recomputes
    # (hold - 1) / 2 steps per step)
    n_holds = -(-n_steps // hold)
    seg = loss._segment_length(n_holds)
    n_seg = -(-n_holds // seg)
    n = len(p["plant"]["grasp_pos"])

    def draw(keys, idx, dtype):
        return _draw(cfg, p, keys, idx, n, dtype) if cfg.noise else None

    def length(idx):  # steps of hold `idx`: the last may be short, those past the end (segment padding) 0
        return jnp.clip(n_steps - idx * hold, 0, hold)

    def holds(g, keys, s, first, count, collect=False):
        """`count` holds from hold `first` (traced); with `collect`, the state at each hold's start."""
        def one(st, idx):
            nxt = _pallas_steps(cfg, p, _gains_of(g), st, draw(keys, idx, st.acc.force_sq.dtype), length(idx), skip,
                                block, interpret)
            return nxt, (st if collect else None)

        return jax.lax.scan(one, s, first + jnp.arange(count))

    @jax.custom_vjp
    def run(g, keys, s):
        return holds(g, keys, s, 0, n_holds)[0]

    def fwd(g, keys, s):
        def segment(st, j):
            return holds(g, keys, st, j * seg, seg)[0], st

        out, starts = jax.lax.scan(segment, s, jnp.arange(n_seg))
        return out, (g, keys, starts)

    def bwd(res, ct_out):
        g, keys, starts = res
        s_leaves, s_tree = jax.tree.flatten(jax.tree.map(lambda x: x[0], starts))
        mask = _float_mask([x.dtype for x in s_leaves])
        ct = _floats(jax.tree.leaves(ct_out), mask)
        cg = [jnp.zeros_like(x) for x in g]

        def hold_back(carry, xs):
            c, cg = carry
            st, idx = xs
            held = draw(keys, idx, st.acc.force_sq.dtype)
            c, dg = _pallas_adjoint(cfg, p, _gains_of(g), st, held, c, length(idx), skip, block, interpret)
            return (c, [a + b for a, b in zip(cg, dg)]), None

        def segment_back(carry, j):
            st0 = jax.tree.map(lambda x: x[j], starts)
            _, hold_starts = holds(g, keys, st0, j * seg, seg, collect=True)
            idx = j * seg + jnp.arange(seg)
            return jax.lax.scan(hold_back, carry, (hold_starts, idx), reverse=True)[0], None

        (ct, cg), _ = jax.lax.scan(segment_back, (ct, cg), jnp.arange(n_seg), reverse=True)
        ct_s = _with_floats([np.zeros(x.shape, jax.dtypes.float0) for x in s_leaves], ct, mask)
        return cg, None, jax.tree.unflatten(s_tree, ct_s)

    run.defvjp(fwd, bwd)
    return run


def _flag(s, dtype):
    """The diverged and non-finite flags as int32 (Pallas refs) or bool."""
    a = s.acc
    return s._replace(acc=a._replace(diverged=a.diverged.astype(dtype), nonfinite=a.nonfinite.astype(dtype)))


def rollout_state(cfg, p, gains, keys, s: State, n_steps: int, *, skip: int = 0, impl: str = "xla",
                  block: int = 128, unroll: int = 1, checkpoint: bool = False) -> State:
    """Run `n_steps` from `s` (at step 0): every sample's state and sums after them.

    p: `params_of(...)`; gains: (M, D, K) tuples of 6 arrays (B,); keys: (B,) PRNG keys.
    The noise is drawn once per hold, from each sample's key, exactly as `noise.sample`.
    """
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    interpret = jax.default_backend() == "cpu"
    if impl == "pallas" and all(_known(x) for x in jax.tree.leaves(p)):  # `Const`: differentiable (custom VJP)
        return _pallas_rollout(cfg, p, n_steps, skip, block, interpret)(_gain_leaves(gains), keys, s)
    hold = cfg.noise_hold if cfg.noise else n_steps
    n = len(p["plant"]["grasp_pos"])
    dtype = s.acc.force_sq.dtype
    if impl == "pallas":
        steps = lambda st, held, length: _pallas_steps(cfg, p, gains, st, held, length, skip, block, interpret)
    else:
        steps = lambda st, held, length: _xla_steps(cfg, p, gains, st, held, length, skip, unroll)
    draw = (lambda idx: _draw(cfg, p, keys, idx, n, dtype)) if cfg.noise else (lambda idx: None)
    full, rem = divmod(n_steps, hold)
    if not checkpoint:  # one loop over the holds, the last one possibly short: one copy of the step
        def dyn_hold(st, idx):
            return steps(st, draw(idx), jnp.minimum(hold, n_steps - idx * hold)), None

        return jax.lax.scan(dyn_hold, s, jnp.arange(full + (rem > 0)))[0]

    def one_hold(st, idx):
        return steps(st, draw(idx), hold), None

    one_hold = jax.checkpoint(one_hold, prevent_cse=False)
    if full:
        seg = loss._segment_length(full)
        outer, tail = divmod(full, seg)

        @functools.partial(jax.checkpoint, prevent_cse=False)
        def segment(st, start):
            return jax.lax.scan(one_hold, st, start + jnp.arange(seg))[0], None

        s = jax.lax.scan(segment, s, jnp.arange(outer) * seg)[0]
        if tail:
            s = jax.lax.scan(one_hold, s, outer * seg + jnp.arange(tail))[0]
    if rem:
        s = steps(s, draw(full), rem)
    return s


def finish(s: State, plan) -> loss.Metrics:
    """`loss.finish` on the sums of a `State`."""
    acc = s.acc
    return jax.vmap(loss.finish, in_axes=(0, None))(acc, plan)


# The static configurations this path is written for; `check` refuses the rest.
COVERED = {"environment": ("cutting", "wall"), "schedule": ("raster", "constant"), "feedback": ("measured", "reference")}


def check(cfg, params) -> None:
    """Raise `ConfigError` where this path does not cover the configuration."""
    problems = [("sim", f, f"the fast path runs {f} in {known} only, got {getattr(cfg, f)!r}")
                for f, known in COVERED.items() if getattr(cfg, f) not in known]
    if cfg.backend != "analytic":
        problems.append(("sim", "backend", f"the fast path runs the analytic backend only, got {cfg.backend!r}"))
    for name in ("M", "D", "K"):
        x = np.asarray(getattr(params.arms, name))
        off = x - np.eye(6) * np.diagonal(x, axis1=-2, axis2=-1)[..., None, :]
        if np.any(off != 0):
            problems.append(("arms", name, "the fast path needs diagonal arm impedances"))
    if problems:
        raise ConfigError(problems)


class Const:
    """Scenario parameters and motion weights to be compiled in as constants (hashable, so a
    static argument). Products with their zeros and ones fold away while tracing, as do the
    rotations of isotropic arm impedances and inertias, and XLA folds the rest: the program is
    specialised to one plant. `metrics(cfg, Const(params, w), ...)`."""

    def __init__(self, params: rollout.Params, weights):
        host = jax.tree.map(np.asarray, params._replace(mjx=None))
        if host.gravity.ndim != 1:
            raise ValueError("Const takes one plant (unbatched parameters)")
        self.params = host
        self.p = jax.tree.map(float, params_of(host, np.asarray(weights)))
        leaves, tree = jax.tree.flatten(self.p)
        self._key = (tuple(leaves), str(tree))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, Const) and self._key == other._key


def metrics(cfg, params, gains, keys, weights=None, n_steps: int = 1, *, skip: int = 0, impl: str = "xla",
            block: int = 128, unroll: int = 1, checkpoint: bool = False) -> loss.Metrics:
    """Per-sample `loss.Metrics` (B,) of one rollout each, as `loss.evaluate` (diagonal arms, analytic plant).

    Args:
      cfg: `rollout.Config` (static).
      params: `rollout.Params` (traced; leaves unbatched or with a leading batch axis B, e.g.
        perturbed plants, `impl="xla"` only), or `Const(params, weights)` to compile one plant in
        as constants (2-3x faster; then `weights` is ignored).
      gains: `hic.Gains` with leaves (B, 6); keys: (B,) PRNG keys, one noise stream per sample.
      weights: (6,) motion weights; n_steps, skip: horizon and settling steps (static).
      impl: "xla" (one elementwise graph per step, fused by XLA) or "pallas" (a Pallas kernel
        that keeps the state in registers for a noise hold of steps; GPU, or interpreted on CPU).
        With `Const`, "pallas" is differentiable in reverse mode in the gains (a custom VJP:
        segment checkpoints; per noise hold, `jax.vjp` of one step at a time in a kernel, each
        step's state recomputed from the hold's start). Checked on an H100 against
        `loss.evaluate`'s gradient (`benchmarks/throughput.py --check`); on a CPU it runs
        interpreted and compiles too slowly to be of use.
      checkpoint: for impl "xla", rematerialise holds and segments of holds (reverse mode).
    """
    opts = dict(n_steps=n_steps, skip=skip, impl=impl, block=block, unroll=unroll, checkpoint=checkpoint)
    if isinstance(params, Const):
        return _metrics_const(cfg, params, gains, keys, **opts)
    return _metrics(cfg, params, gains, keys, weights, **opts)


_STATIC = ("cfg", "n_steps", "skip", "impl", "block", "unroll", "checkpoint")


@functools.partial(jax.jit, static_argnames=_STATIC + ("const",))
def _metrics_const(cfg, const, gains, keys, **opts):
    dt = rollout.float_dtype()
    params = rollout.cast(const.params, dt)
    s = init(params, (gains.M.shape[0],))
    return _finish_run(cfg, const.p, params.plan, gains, keys, s, **opts)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _metrics(cfg, params, gains, keys, weights, **opts):
    p = params_of(params, weights)
    if params.gravity.ndim == 1:
        s = init(params._replace(mjx=None), (gains.M.shape[0],))
        plan = params.plan
    else:
        s = jax.vmap(init)(params._replace(mjx=None))
        plan = jax.tree.map(lambda x: x[0], params.plan)
    return _finish_run(cfg, p, plan, gains, keys, s, **opts)


def _finish_run(cfg, p, plan, gains, keys, s, *, n_steps, **opts):
    g = tuple(_split(x) for x in gains)
    return finish(rollout_state(cfg, p, g, keys, s, n_steps, **opts), plan)
