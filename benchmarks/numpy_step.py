"""The closed-loop step in NumPy, vectorised over a batch of gain sets: what a user would write
without coopctl, kept as the speed baseline for benchmarks (float64, noise off: noise draws
cost the same in either and NumPy cannot reproduce JAX's keys).

    python benchmarks/numpy_step.py [--batch 64] [--steps 500]

checks it against coopctl's reference path on the paper's scene and prints both speeds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def qmul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def qconj(q):
    return q * np.array([1.0, -1, -1, -1])


def qmat(q):
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def qerr(q, qd):
    d = qmul(q, qconj(qd))
    return 2.0 * np.where(d[..., :1] >= 0, 1.0, -1.0) * d[..., 1:]


def qexp(phi):
    th = np.linalg.norm(phi, axis=-1, keepdims=True)
    s = np.where(th > 1e-8, np.sin(th / 2) / np.maximum(th, 1e-30), 0.5)
    return np.concatenate([np.cos(th / 2), s * phi], -1)


def skew(r):
    x, y, z = np.moveaxis(r, -1, 0)
    o = np.zeros_like(x)
    return np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2)


def tmap(r):
    """T(r) (..., 6, 6)."""
    t = np.zeros(r.shape[:-1] + (6, 6))
    t[..., :3, :3] = t[..., 3:, 3:] = np.eye(3)
    t[..., :3, 3:] = -skew(r)
    return t


def blk(a, b):
    out = np.zeros(a.shape[:-2] + (6, 6))
    out[..., :3, :3], out[..., 3:, 3:] = a, b
    return out


class Loop:
    """The loop of docs/model.md for B gain sets at once; parameters from a coopctl Scenario
    (no sensor bias, no COM offset: the measurement is the plant's state). The environment
    (cutting, wall or none), schedule (raster or constant) and feedback (measured or reference) are
    the scenario's."""

    def __init__(self, scenario, gains):
        p = scenario.params
        cfg = scenario.config
        self.env, self.schedule, self.feedback = cfg.environment, cfg.schedule, cfg.feedback
        self.k_w, self.c_w, self.mu, self.v_s = (float(getattr(p.material, k)) for k in ("k_w", "c_w", "mu", "v_s"))
        self.wrench = g_w = np.asarray(p.plan.wrench, np.float64)
        assert g_w.shape == (6,)
        g = lambda x: np.asarray(x, np.float64)
        self.dt = scenario.config.dt
        self.m, self.J = float(p.plant.mass), g(p.plant.inertia)
        self.gp, self.gq, self.tp, self.tq = g(p.plant.grasp_pos), g(p.plant.grasp_quat), g(p.plant.tool_pos), g(p.plant.tool_quat)
        self.arms = [g(x) for x in p.arms]
        self.grav, self.pc, self.qc = g(p.gravity), g(p.surface_pos), g(p.surface_quat)
        self.Rc = qmat(self.qc)
        self.A_f, self.A_tau, self.A_n = float(p.material.A_f), float(p.material.A_tau), float(p.material.A_n)
        pl = p.plan
        self.sel = g(pl.selection) > 0.5
        self.pd, self.qd, self.F, self.L, self.S, self.x0, self.tau = (
            g(pl.pos), g(pl.quat), float(pl.force), float(pl.pass_length), float(pl.step), float(pl.x_start), float(pl.tau_h))
        self.M, self.D, self.K = (g(x) for x in gains)  # (B, 6)
        b = self.M.shape[0]
        rep = lambda x: np.repeat(g(x)[None], b, 0)
        self.plant = [rep(p.init.pos), rep(p.init.quat), rep(p.init.twist)]
        self.ref = [rep(p.init.pos), rep(p.init.quat), rep(p.init.twist)]
        self.phase = np.zeros(b, int)
        self.hd = np.zeros((b, 6))
        self.zmark = self.tool_c(self.plant)[0][:, 2].copy()

    def tool_c(self, st):
        p, q, nu = st
        r_t = np.einsum("bij,j->bi", qmat(q), self.tp)
        pt = p + r_t
        vt = nu[:, :3] + np.cross(nu[:, 3:], r_t)
        pos_c = (pt - self.pc) @ self.Rc
        tw_c = np.concatenate([vt @ self.Rc, nu[:, 3:] @ self.Rc], 1)
        return pos_c, qmul(qconj(self.qc)[None], qmul(q, self.tq[None])), tw_c, r_t

    def step(self):
        dt = self.dt
        pos_c, q_c, tw_c, r_t = self.tool_c(self.plant)
        depth = np.maximum(pos_c[:, 1], 0)
        v_tau = tw_c[:, :3] * np.array([1.0, 0, 1])
        speed = np.sqrt(np.sum(v_tau ** 2, 1) + 1e-12)
        n = np.array([0.0, 1, 0])
        if self.env == "cutting":
            he_c = np.concatenate([self.A_f * depth[:, None] * v_tau + (self.A_n * depth * speed)[:, None] * n,
                                   (self.A_tau * depth * speed)[:, None] * n], 1)
        elif self.env == "none":
            he_c = np.zeros((len(depth), 6))
        else:  # wall
            fn = np.where(depth > 0, np.maximum(self.k_w * depth + self.c_w * tw_c[:, 1], 0.0), 0.0)
            slip = np.sqrt(np.sum(v_tau ** 2, 1) + self.v_s ** 2)
            he_c = np.concatenate([fn[:, None] * n + (self.mu * fn / slip)[:, None] * v_tau, np.zeros_like(v_tau)], 1)
        self.last_he_c = he_c
        if self.feedback == "reference":  # the HIC sees the controller's reference object
            pos_c, q_c, tw_c, r_t = self.tool_c(self.ref)
        e = np.concatenate([pos_c - self.pd, qerr(q_c, self.qd[None])], 1)
        motion = -(self.D * tw_c + self.K * e + he_c) / self.M
        force = (self.hd - he_c - self.D * tw_c) / self.M
        at_c = np.where(self.sel, motion, force)
        at = np.concatenate([at_c[:, :3] @ self.Rc.T, at_c[:, 3:] @ self.Rc.T], 1)
        p, q, nu = self.plant
        w = nu[:, 3:]
        w_src = (self.ref if self.feedback == "reference" else self.plant)[2][:, 3:]
        a_obj = np.concatenate([at[:, :3] - np.cross(at[:, 3:], r_t) - np.cross(w_src, np.cross(w_src, r_t)), at[:, 3:]], 1)
        r_t = np.einsum("bij,j->bi", qmat(q), self.tp)  # the true tool, for the environment's wrench
        R = qmat(q)
        Jw = R @ self.J @ np.swapaxes(R, 1, 2)
        Mo = blk(self.m * np.broadcast_to(np.eye(3), Jw.shape), Jw)
        co = np.concatenate([np.zeros_like(w), np.cross(w, np.einsum("bij,bj->bi", Jw, w))], 1)
        wg = np.concatenate([self.m * self.grav, np.zeros(3)])
        he = np.concatenate([he_c[:, :3] @ self.Rc.T, he_c[:, 3:] @ self.Rc.T], 1)
        wrench_t = lambda r, h: np.concatenate([h[..., :3], np.cross(r, h[..., :3]) + h[..., 3:]], -1)
        h_o = np.einsum("bij,bj->bi", Mo, a_obj) + co - wg + wrench_t(r_t, he)
        r = np.einsum("bij,nj->bni", R, self.gp)  # (B, N, 3)
        T = tmap(r)
        gram = np.sum(np.swapaxes(T, -1, -2) @ T, 1)
        y = np.linalg.solve(gram, h_o[..., None])[..., 0]
        h_des = np.einsum("bnij,bj->bni", T, y)
        # arm references from the reference object
        pr, qr, nur = self.ref
        rr = np.einsum("bij,nj->bni", qmat(qr), self.gp)
        wr = nur[:, None, 3:]
        pd_i = pr[:, None] + rr
        qd_i = qmul(qr[:, None], self.gq[None])
        nud_i = np.concatenate([nur[:, None, :3] + np.cross(wr, rr), np.broadcast_to(wr, rr.shape)], -1)
        ad_i = np.concatenate([a_obj[:, None, :3] + np.cross(a_obj[:, None, 3:], rr) + np.cross(wr, np.cross(wr, rr)),
                               np.broadcast_to(a_obj[:, None, 3:], rr.shape)], -1)
        # plant
        q_i = qmul(q[:, None], self.gq[None])
        Ri = qmat(q_i)
        Rb = blk(Ri, Ri)
        mw, dw, kw = (Rb @ x[None] @ np.swapaxes(Rb, -1, -2) for x in self.arms)
        nu_i = np.concatenate([nu[:, None, :3] + np.cross(w[:, None], r), np.broadcast_to(w[:, None], r.shape)], -1)
        b = np.concatenate([np.cross(w[:, None], np.cross(w[:, None], r)), np.zeros_like(r)], -1)
        e_i = np.concatenate([p[:, None] + r - pd_i, qerr(q_i, qd_i)], -1)
        mv = lambda m, v: np.einsum("bnij,bnj->bni", m, v)
        known = h_des - mv(mw, b - ad_i) - mv(dw, nu_i - nud_i) - mv(kw, e_i)
        H = Mo + np.sum(np.swapaxes(T, -1, -2) @ mw @ T, 1)
        rhs = np.sum(wrench_t(r, known), 1) - wrench_t(r_t, he) + wg - co
        a_o = np.linalg.solve(H, rhs[..., None])[..., 0]
        # integrate plant and reference
        for st, a in ((self.plant, a_o), (self.ref, a_obj)):
            st[2] = st[2] + dt * a
            st[0] = st[0] + dt * st[2][:, :3]
            qn = qmul(qexp(dt * st[2][:, 3:]), st[1])
            st[1] = qn / np.linalg.norm(qn, axis=1, keepdims=True)
        # schedule
        target = np.zeros((len(self.phase), 6))
        target[:, 0] = np.where(self.phase == 0, -self.F, np.where(self.phase == 2, self.F, 0.0))
        target[:, 2] = np.where((self.phase == 1) | (self.phase == 3), -self.F, 0.0)
        if self.schedule == "constant":
            target = np.broadcast_to(self.wrench, target.shape)
        self.hd = self.hd + (1 - np.exp(-dt / self.tau)) * (target - self.hd)
        if self.schedule == "constant":
            return pos_c
        x, z = self.tool_c(self.plant)[0][:, [0, 2]].T
        ph = self.phase
        done = np.where(ph == 0, x <= self.x0 - self.L, np.where(ph == 2, x >= self.x0, z <= self.zmark - self.S))
        self.zmark = np.where(done & ((ph == 0) | (ph == 2)), z, self.zmark)
        self.phase = np.where(done, (ph + 1) % 4, ph)
        return pos_c


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=500)
    a = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    import coopctl

    sc = coopctl.load_scenario("peel_off")
    g = np.stack([np.asarray(x) for x in sc.gains])
    gains = np.repeat(g[None], a.batch, 0) * np.exp(np.random.default_rng(0).normal(0, 0.2, (a.batch, 3, 6)))
    loop = Loop(sc, np.moveaxis(gains, 1, 0))
    t0 = time.perf_counter()
    for _ in range(a.steps):
        loop.step()
    t_np = time.perf_counter() - t0
    # row k of coopctl's log is the state at the start of step k: row `steps` is NumPy's end state
    ref = np.stack([np.asarray(coopctl.simulate(sc, coopctl.Gains(*gains[i]), duration=(a.steps + 1) * sc.config.dt,
                                                noise=False).obj_pos[a.steps]) for i in range(min(a.batch, 4))])
    err = np.abs(loop.plant[0][: len(ref)] - ref).max()
    print(f"NumPy, float64, B = {a.batch}: {a.batch * a.steps / t_np:.3g} sample-steps/s; "
          f"object position after {a.steps} steps against coopctl (float64): max |diff| = {err:.2e} m")


if __name__ == "__main__":
    main()
