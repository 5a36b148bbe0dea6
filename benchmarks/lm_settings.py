"""Levenberg-Marquardt's two settings (first damping, trust) on the CPU tuning problem, in one
interpreter (the derivatives compile once, on the first setting's clock):

    python benchmarks/lm_settings.py DAMPING,TRUST [DAMPING,TRUST ...]

`peel_off_short`, 5 s, 4 training seeds (`tune --seed 0`'s), 16 fresh seeds, 40 iterations each
(no convergence stop): seconds, final training and fresh J, steps rejected, the first iteration
whose best training J reaches 10, 5, 4 and 3.6, and the best J at iterations 10, 20 and 30.
"""
import sys
import time

import coopctl
from coopctl import tune

sc = coopctl.load_scenario("peel_off_short")
sel = sc.params.plan.selection
keys, fresh, _ = tune.seed_keys(0, 4, 16)
x0 = tune.flat(tune.encode(sc.gains, sel))
b = tune.bounds(x0, sel, sc.config.dt)
st = tune.Settings(duration=5.0)
train = tune.Problem(sc, keys, 1e3, st)
score = tune.value_function(tune.Problem(sc, fresh, 1e3, st), strict=False)
for spec in sys.argv[1:]:
    d, t = map(float, spec.split(","))
    opt = tune.Options(method="lm", steps=40, damping=d, trust=t, ftol=0.0)
    t0 = time.time()
    res = tune.run(train, b, x0, opt)
    h = res.history
    js = [r.loss for r in h]
    marks = {k: next((i for i, v in enumerate(js) if v <= k), None) for k in (10, 5, 4, 3.6)}
    print(f"damping {d} trust {t}: {time.time()-t0:.1f}s train {js[-1]:.3f} fresh {float(score(tune.unflat(res.x[0]))):.3f} "
          f"rejected {res.rejected} first iter reaching {marks} j@10,20,30 {js[9]:.2f} {js[19]:.2f} {js[29]:.2f}", flush=True)
