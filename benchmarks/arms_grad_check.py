"""Reverse-mode gradient of the tuning objective through the arms backend against central differences
(float64, 50 steps):  python benchmarks/arms_grad_check.py"""
import time, jax, numpy as np
jax.config.update("jax_enable_x64", True)
import coopctl
from coopctl import tune
sc = coopctl.load_scenario("peel_off_arms")
keys = jax.random.split(jax.random.key(0), 1)
theta = tune.encode(coopctl.rollout.cast(sc.gains), sc.params.plan.selection)
st = tune.Settings(duration=0.05, grad="reverse")
t = time.time()
v, g, _ = tune.value_and_grad(tune.Problem(sc, keys, settings=st), theta)
print("value", float(v), "grad time", round(time.time() - t, 1))
leaves, tdef = jax.tree.flatten(theta); gl = jax.tree.leaves(g)
f = lambda th: float(tune.value_and_grad(tune.Problem(sc, keys, settings=st), th)[0])
for li in range(len(leaves)):
    x = np.asarray(leaves[li], np.float64)
    for j in range(min(2, x.size)):
        e = 1e-5
        xp = x.copy(); xp.flat[j] += e; xm = x.copy(); xm.flat[j] -= e
        lp = list(leaves); lp[li] = xp; lm = list(leaves); lm[li] = xm
        fd = (f(jax.tree.unflatten(tdef, lp)) - f(jax.tree.unflatten(tdef, lm))) / (2 * e)
        print("leaf", li, "idx", j, "grad", float(np.asarray(gl[li]).flat[j]), "fd", fd)
