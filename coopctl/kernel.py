"""The drivers of the one closed-loop step (`rollout.step` + `loss.guarded_step`): how it is
compiled and launched, never a second copy of the model.

- `xla`: a `lax.scan` over noise holds and, within a hold, over its steps, `vmap`ped over the
  samples. The step is written on tuples of scalars (`coopctl.linalg`), so under `vmap` it is
  a struct of arrays: one elementwise graph per step that XLA fuses into a few loops. Reverse
  mode recomputes each step from its kept carry (`checkpoint`).
- `pallas` (GPU): the same step inside a Pallas kernel that keeps every sample's state in
  registers across the steps of a noise hold; reverse mode through a custom VJP, forward mode
  (`forward`) through Pallas's jvp of the kernel (the tangents as more rows).
- `Const`: one plant compiled in as constants; products with its zeros and ones fold away
  while tracing, as do the rotations of isotropic arm impedances and inertias.

`metrics` is the entry point; `choose` picks the driver (Pallas on GPU, XLA on CPU).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from coopctl import dynamics, gainsched, loss, rollout
from coopctl import linalg as la, policy
from coopctl.errors import ConfigError

# -- XLA ----------------------------------------------------------------------------------------

def run(cfg, plant, p, gains, weights, key, carry, n_steps: int, *, skip: int = 0, checkpoint: bool = False,
        window: int | None = None, unroll: int = 1, advance=None):
    """`n_steps` guarded steps of one sample (tuple form) from `carry` = (state, `loss.Acc`), or
    of `advance(held, carry) -> carry` (a step that carries more, e.g. `lsq`'s tangents).

    The noise is drawn once per hold from the sample's key, exactly as `noise.sample`. With
    `checkpoint`, reverse mode keeps each step's carry (a few dozen scalars a sample) and
    recomputes the step: one level of remat, which XLA compiles in seconds where nested remat
    takes minutes on a CPU. With `window`, the gradient is stopped at the first hold start of
    every `window` steps (truncated backpropagation through time).
    """
    hold, full, rem = rollout.holds(cfg, n_steps, window)  # truncation cuts at hold starts

    def steps(c, idx, length):
        held = rollout.hold_noise(cfg, p, key, idx, dtype)
        if window:
            cut = (idx * hold) % window < hold
            c = (jax.tree.map(lambda x: jnp.where(cut, jax.lax.stop_gradient(x), x), c[0]), *c[1:])
        body = ((lambda c: loss.guarded_step(cfg, plant, p, gains, weights, held, c, skip)) if advance is None
                else functools.partial(advance, held))
        if checkpoint:
            body = jax.checkpoint(body, prevent_cse=False)
        return jax.lax.scan(lambda c, _: (body(c), None), c, None, length=length, unroll=unroll)[0]

    dtype = carry[1].force_sq.dtype
    carry = jax.lax.scan(lambda c, idx: (steps(c, idx, hold), None), carry, jnp.arange(full))[0] if full else carry
    return steps(carry, full, rem) if rem else carry


def start(plant, p, dtype, gains=None, requirements: int = 0):
    """The initial carry (state, zero sums) of one sample (tuple form; `gains` for a schedule's
    filter; `requirements`: how many worst margins the sums carry)."""
    s = rollout.init(plant, p, dtype, gains)
    return s, loss.zeros(dtype, jnp.shape(s.phase.z_mark), requirements)


# -- Pallas -------------------------------------------------------------------------------------

def _pow2(n: int) -> int:
    return 1 << max(0, n - 1).bit_length()


def _pallas(body, ins, out_dtypes, count, block: int, interpret: bool, dtype, p_vec=None):
    """`body(count, p_values, values) -> values` over blocks of `block` samples, one program each.

    ins: arrays (B,), packed as the rows of one (R, B) array (integers as floats: counts and
    flags stay far below 2^24); the outputs come back the same way, each row one value (block,)
    (why this layout: benchmarks/README.md, "The Pallas kernel's layout").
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
    pv = pv + jnp.where(jnp.isfinite(x[0, 0]), 0 * x[0, 0], 0)  # a tangent for every operand: Pallas's jvp
    # rule assumes one (JAX 0.10); the value 0 even where the first sample's state is not finite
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


def floats(xs, mask):
    """The entries of `xs` where `mask` (the float leaves of a state)."""
    return [x for x, m in zip(xs, mask) if m]


def with_floats(xs, fl, mask):
    """`xs` with its float entries replaced, in order, by `fl`."""
    it = iter(fl)
    return [next(it) if m else x for x, m in zip(xs, mask)]


def _pallas_steps(cfg, plant, scene, gains, carry, held, length, skip: int, block: int, interpret: bool):
    """`length` steps of every sample in one Pallas kernel: the state stays in registers.
    Each leaf of the scene (`(p, weights)`) is compiled in (a known float, `Const`), travels as
    a traced scalar (one value for the batch) or, batched (B,), as one more row per sample."""
    leaves, tree = jax.tree.flatten(carry)
    p_leaves, p_tree = jax.tree.flatten(scene)
    h_leaves, h_tree = jax.tree.flatten(held)
    kind = ["known" if la.known(x) else "row" if jnp.ndim(x) else "scalar" for x in p_leaves]
    scalars = [x for x, k in zip(p_leaves, kind) if k == "scalar"]
    rows = [x for x, k in zip(p_leaves, kind) if k == "row"]
    n_state, n_held = len(leaves), len(h_leaves)
    dtype = carry[1].force_sq.dtype

    def body(count, pv, vals):
        it_s, it_r = iter(pv[:len(scalars)]), iter(vals[n_state + 18 + n_held:])
        p, w = jax.tree.unflatten(p_tree, [x if k == "known" else next(it_s) if k == "scalar" else next(it_r)
                                           for x, k in zip(p_leaves, kind)])
        st = jax.tree.unflatten(tree, vals[:n_state])
        gn = _gains_of(vals[n_state:n_state + 18])
        hv = jax.tree.unflatten(h_tree, vals[n_state + 18:n_state + 18 + n_held])
        st = jax.lax.fori_loop(0, count, lambda _, c: loss.guarded_step(cfg, plant, p, gn, w, hv, c, skip), st)
        return jax.tree.leaves(st)

    ins = leaves + _gain_leaves(gains) + h_leaves + rows
    p_vec = jnp.stack([jnp.asarray(x, dtype) for x in scalars]) if scalars else None
    out = _pallas(body, ins, [x.dtype for x in leaves], length, block, interpret, dtype, p_vec)
    return jax.tree.unflatten(tree, out)


def _gain_leaves(gains):
    return list(gains[0] + gains[1] + gains[2])


def _gains_of(g):
    return tuple(g[:6]), tuple(g[6:12]), tuple(g[12:18])


# -- reverse mode through the Pallas kernel ---------------------------------------------------
# A custom VJP over the whole rollout (scene compiled in, `Const`): the forward pass keeps the
# state at the start of every segment of holds; the backward pass re-runs a segment keeping the
# state at the start of each hold, and for each hold, last first, one kernel walks the hold's
# steps backwards, recomputing the state before each step from the hold's start (k steps for
# the k-th) and applying `jax.vjp` of that step, the cotangents of the state and gains in
# registers. Nothing per step touches memory (what was measured and left out: benchmarks/README.md).

def float_mask(dtypes):
    """Which of `dtypes` are floating (the leaves a derivative flows through)."""
    return [jnp.issubdtype(d, jnp.floating) for d in dtypes]


def _pallas_adjoint(cfg, plant, scene, gains, carry, held, ct, length, skip: int, block: int, interpret: bool):
    """Cotangents of the float leaves of the carry at a hold's start and of the 18 gains
    (summed over the hold's `length` steps), from the cotangents `ct` of the carry after it."""
    leaves, tree = jax.tree.flatten(carry)
    h_leaves, h_tree = jax.tree.flatten(held)
    mask = float_mask([x.dtype for x in leaves])
    g_in = _gain_leaves(gains)
    n_state, n_ct = len(leaves), len(ct)
    p, w = scene

    def body(count, _, vals):
        st0, g = vals[:n_state], vals[n_state:n_state + 18]
        hv, c0 = jax.tree.unflatten(h_tree, vals[n_state + 18:len(vals) - n_ct]), vals[len(vals) - n_ct:]
        advance = lambda x, gg: jax.tree.leaves(loss.guarded_step(
            cfg, plant, p, _gains_of(gg), w, hv, jax.tree.unflatten(tree, x), skip))

        def one(i, carry):
            c, cg = carry
            row = jax.lax.fori_loop(0, count - 1 - i, lambda _, x: advance(x, g), st0)  # the state before step k
            _, vjp = jax.vjp(lambda fl, gg: floats(advance(with_floats(row, fl, mask), gg), mask),
                             floats(row, mask), g)
            dc, dg = vjp(c)
            return dc, [a + b for a, b in zip(cg, dg)]

        c, cg = jax.lax.fori_loop(0, count, one, (c0, [jnp.zeros_like(x) for x in g]))
        return c + cg

    ins = leaves + g_in + h_leaves + list(ct)
    out = _pallas(body, ins, [x.dtype for x in ct] + [x.dtype for x in g_in], length, block, interpret,
                  carry[1].force_sq.dtype)
    return out[:n_ct], out[n_ct:]


PALLAS_STRETCH = 10  # steps a kernel launch without noise, in reverse mode (the adjoint recomputes (n - 1) / 2 a step)


def _pallas_rollout(cfg, plant, scene, n_steps: int, skip: int, block: int, interpret: bool):
    """`(gains 18 arrays (B,), keys (B,), carry) -> carry` after `n_steps`, differentiable in the
    gains in reverse mode (the scene `(p, weights)` compiled in)."""
    hold = rollout.holds(cfg, n_steps, PALLAS_STRETCH)[0]
    n_holds = -(-n_steps // hold)
    seg = loss.segment_length(n_holds)
    n_seg = -(-n_holds // seg)

    def draw(keys, idx, dtype):
        return _draw(cfg, scene[0], keys, idx, dtype)

    def length(idx):  # steps of hold `idx`: the last may be short, those past the end (segment padding) 0
        return jnp.clip(n_steps - idx * hold, 0, hold)

    def run_holds(g, keys, s, first, count, collect=False):
        """`count` holds from hold `first` (traced); with `collect`, the state at each hold's start."""
        def one(st, idx):
            nxt = _pallas_steps(cfg, plant, scene, _gains_of(g), st, draw(keys, idx, st[1].force_sq.dtype), length(idx),
                                skip, block, interpret)
            return nxt, (st if collect else None)

        return jax.lax.scan(one, s, first + jnp.arange(count))

    @jax.custom_vjp
    def run(g, keys, s):
        return run_holds(g, keys, s, 0, n_holds)[0]

    def fwd(g, keys, s):
        def segment(st, j):
            return run_holds(g, keys, st, j * seg, seg)[0], st

        out, starts = jax.lax.scan(segment, s, jnp.arange(n_seg))
        return out, (g, keys, starts)

    def bwd(res, ct_out):
        g, keys, starts = res
        s_leaves, s_tree = jax.tree.flatten(jax.tree.map(lambda x: x[0], starts))
        mask = float_mask([x.dtype for x in s_leaves])
        ct = floats(jax.tree.leaves(ct_out), mask)
        cg = [jnp.zeros_like(x) for x in g]

        def hold_back(carry, xs):
            c, cg = carry
            st, idx = xs
            held = draw(keys, idx, st[1].force_sq.dtype)
            c, dg = _pallas_adjoint(cfg, plant, scene, _gains_of(g), st, held, c, length(idx), skip, block, interpret)
            return (c, [a + b for a, b in zip(cg, dg)]), None

        def segment_back(carry, j):
            st0 = jax.tree.map(lambda x: x[j], starts)
            _, hold_starts = run_holds(g, keys, st0, j * seg, seg, collect=True)
            idx = j * seg + jnp.arange(seg)
            return jax.lax.scan(hold_back, carry, (hold_starts, idx), reverse=True)[0], None

        (ct, cg), _ = jax.lax.scan(segment_back, (ct, cg), jnp.arange(n_seg), reverse=True)
        ct_s = with_floats([np.zeros(x.shape, jax.dtypes.float0) for x in s_leaves], ct, mask)
        return cg, None, jax.tree.unflatten(s_tree, ct_s)

    run.defvjp(fwd, bwd)
    return run


def _draw(cfg, p, keys, idx, dtype):
    """The noise of hold `idx` for each sample's key (B,) (and noise powers, if batched):
    `rollout.hold_noise` under vmap."""
    if not cfg.noise:
        return None
    axes = type(p.noise)(*(0 if jnp.ndim(x) else None for x in p.noise))
    return jax.vmap(lambda k, pw: rollout.hold_noise(cfg, p._replace(noise=pw), k, idx, dtype),
                    in_axes=(0, axes))(keys, p.noise)


def _pallas_state(cfg, plant, scene, gains, keys, carry, n_steps, *, skip, block, forward=False):
    """`n_steps` of every sample (B,) through Pallas kernels, one per noise hold. With `forward`
    no custom VJP: a jvp passes through each kernel (Pallas's own rule: the tangents as more rows)."""
    interpret = policy.cpu()
    if not forward and all(la.known(x) for x in jax.tree.leaves(scene)):  # `Const`: reverse mode (custom VJP)
        return _pallas_rollout(cfg, plant, scene, n_steps, skip, block, interpret)(_gain_leaves(gains), keys, carry)
    hold, full, rem = rollout.holds(cfg, n_steps)

    def one(c, idx):
        held = _draw(cfg, scene[0], keys, idx, c[1].force_sq.dtype)
        return _pallas_steps(cfg, plant, scene, gains, c, held, jnp.minimum(hold, n_steps - idx * hold), skip, block,
                             interpret), None

    return jax.lax.scan(one, carry, jnp.arange(full + (rem > 0)))[0]


# -- entry point --------------------------------------------------------------------------------

def check(cfg, plant, impl: str) -> None:
    """Raise `ConfigError` where a driver cannot run a configuration (never approximate it)."""
    try:
        rollout.check(cfg)
    except ValueError as e:
        raise ConfigError([("sim", "config", str(e))]) from None
    if impl == "pallas" and plant.name != "analytic":
        raise ConfigError([("sim", "impl", f"the Pallas driver runs the analytic plant only, got backend "
                                           f"{plant.name!r}; use --impl xla")])


class Const(rollout.Known):
    """Scenario parameters and motion weights to be compiled in as constants (hashable, so a
    static argument): `rollout.Known` with the weights. The program is specialised to one
    plant. `metrics(cfg, plant, Const(params, w), ...)`."""

    def __init__(self, params: rollout.Params, weights):
        if np.ndim(params.gravity) != 1:
            raise ValueError("Const takes one plant (unbatched parameters)")
        super().__init__(params)
        self.scene = (self.p, tuple(float(x) for x in np.broadcast_to(np.asarray(weights, np.float64), (6,))))
        leaves, tree = jax.tree.flatten(self.scene)
        self._key = (tuple(leaves), str(tree))

    def __eq__(self, other):
        return isinstance(other, Const) and self._key == other._key

    __hash__ = rollout.Known.__hash__


def metrics(cfg, plant, params, gains, keys, weights=None, n_steps: int = 1, *, skip: int = 0, impl: str | None = None,
            block: int = 128, unroll: int = 1, checkpoint: bool = False,
            window: int | None = None, forward: bool = False) -> loss.Metrics:
    """Per-sample `loss.Metrics` (B,) of one guarded rollout each.

    Args:
      cfg: `rollout.Config` (static); plant: the scenario's plant backend (`Scenario.plant`).
      params: `rollout.Params` (traced; leaves unbatched or with a leading batch axis B, e.g.
        perturbed plants), or `Const(params, weights)` to compile one plant in as constants
        (then `weights` is ignored).
      gains: `hic.Gains` with leaves (B, 6); keys: (B,) PRNG keys, one noise stream per sample.
      weights: (6,) motion weights; n_steps, skip: horizon and settling steps (static).
      impl: "xla" or "pallas" (`choose`). With `Const`, "pallas" is differentiable in reverse
        mode in the gains (a custom VJP: segment checkpoints; per noise hold, `jax.vjp` of one
        step at a time in a kernel, each step's state recomputed from the hold's start). On a
        CPU Pallas runs interpreted (for tests only).
      checkpoint, window: for impl "xla", recompute each step in reverse mode (`run`); stop the
        gradient every `window` steps.
    """
    impl = policy.choose(impl)
    check(cfg, plant, impl)
    if not isinstance(params, Const):
        dynamics.check_diagonal(params.arms)  # concrete here; under the jit below it could not be read
    if impl == "pallas" and (window or unroll != 1):
        raise ValueError("window and unroll are options of impl='xla'")
    opts = dict(n_steps=n_steps, skip=skip, impl=impl, block=block, unroll=unroll, checkpoint=checkpoint, window=window,
                forward=forward)
    if isinstance(params, Const):
        return _metrics_const(cfg, plant, params, gains, keys, **opts)
    return _metrics(cfg, plant, params, gains, keys, weights, **opts)


_STATIC = ("cfg", "n_steps", "skip", "impl", "block", "unroll", "checkpoint", "window", "forward")


@functools.partial(jax.jit, static_argnames=_STATIC + ("const",))
def _metrics_const(cfg, plant, const, gains, keys, **opts):
    plan = rollout.cast(const.params.plan)
    return _run(cfg, plant, const.scene, False, plan, gains, keys, **opts)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _metrics(cfg, plant, params, gains, keys, weights, **opts):
    batched = params.gravity.ndim == 2
    scene = (rollout.split(params), la.split(jnp.asarray(weights), "v"))
    plan = jax.tree.map(lambda x: x[0], params.plan) if batched else params.plan
    return _run(cfg, plant, scene, batched, plan, gains, keys, **opts)


def evaluate(cfg, plant, scene, batched, plan, gains, keys, *, n_steps, skip=0, impl="xla", block=128, unroll=1,
             checkpoint=False, window=None, forward=False):
    """`metrics` inside a caller's trace: `scene` = (`rollout.split` params, weights (6)) in tuple
    form, with a leading batch axis on the params' leaves if `batched`; plan (arrays) for the
    averages. Returns `loss.Metrics` (B,)."""
    return _run(cfg, plant, scene, batched, plan, gains, keys, n_steps=n_steps, skip=skip, impl=impl, block=block,
                unroll=unroll, checkpoint=checkpoint, window=window, forward=forward)


def _run(cfg, plant, scene, batched, plan, gains, keys, *, n_steps, skip, impl, block, unroll, checkpoint, window,
         forward=False):
    dtype = rollout.float_dtype()
    b = gainsched.batch_shape(gains)[0]
    g = gainsched.split(gains)
    if impl == "pallas":
        if gainsched.is_schedule(gains):
            raise ValueError("the Pallas driver runs constant gains only; a gain schedule runs on impl='xla'")
        carry = start(plant, scene[0], dtype, requirements=len(cfg.requirements))  # leaves () or (B,) (batched parameters)
        carry = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,)), carry)
        out = _pallas_state(cfg, plant, scene, g, keys, carry, n_steps, skip=skip, block=block, forward=forward)
        acc = out[1]
    else:
        def one(sc, gi, key):
            p, w = sc
            carry = start(plant, p, dtype, gi, len(cfg.requirements))
            return run(cfg, plant, p, gi, w, key, carry, n_steps, skip=skip, checkpoint=checkpoint, window=window,
                       unroll=unroll)[1]

        if batched:  # per-sample plants; entries known while tracing (Python floats) stay compiled in,
            # and an array in several entries (`la.share`) enters once, so that it stays one value
            leaves, tree = jax.tree.flatten(scene[0])
            slot = {}
            index = [None if la.known(x) else slot.setdefault(id(x), len(slot)) for x in leaves]
            unique = list({id(x): x for x, i in zip(leaves, index) if i is not None}.values())

            def one_of(arrays, gi, key):
                p = jax.tree.unflatten(tree, [x if i is None else arrays[i] for x, i in zip(leaves, index)])
                return one((p, scene[1]), gi, key)

            acc = jax.vmap(one_of)(unique, g, keys)
        else:  # one plant, closed over (a `Const` stays known)
            acc = jax.vmap(functools.partial(one, scene))(g, keys)
    return jax.vmap(loss.finish, in_axes=(0, None))(acc, plan)
