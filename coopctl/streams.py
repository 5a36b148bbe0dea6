"""Every PRNG stream of coopctl, named in one place.

A stream is a key or an integer seed derived from a user's `--seed` (or a study's `seed`) by a
fixed rule. Saved runs are reproducible only while these rules stay as they are: append a new
stream at the end, never renumber or reorder one.

| stream | rule | used by |
|---|---|---|
| `SAMPLE_DRAW`, `SAMPLE_NOISE` | fold_in(fold_in(key(study seed), i), 0 or 1) | Monte Carlo sample i's draws and noise |
| `SAMPLE_SHIFTED`, `SAMPLE_DEFENSIVE`, `SAMPLE_CENTRE` | folds 2, 3 and 4 of sample i's key | importance sampling's z, mixture pick and centre (of several) |
| `TUNE_FRESH`, `TUNE_HELD` | fold_in(key(seed), 1_000_003 or 2_000_003) | tune's fresh and held-out noise seeds |
| `ROBUST_PLANTS` | study seed + 7_000_003 + 3 seed (+ 0, 1, 2: train, held, fresh) | robust tuning's plant sets |
| `ROBUST_FRESH_DRAWS` | that base + 1_000_000 + generation | robust CMA-ES's fresh plants |
| `CE_STAGE` | study seed + 1 + stage | the cross-entropy stages of importance sampling |
| `FALSIFY_MC`, `FALSIFY_CMA` | seed + 1_000_000 or 2_000_000 + rollout | falsify's noise seeds |
| `FALSIFY_MC_Z` | fold_in(key(seed), 1) | falsify's Monte Carlo draws |
| `FALSIFY_RESTART` | seed + restart r; the starts from key(seed) | falsify's gradient restarts |
| `PLANT_RETRY` | seed + 2^30 k | a robust-tuning plant set redrawn after an invalid plant (k = 1, 2, ...) |
| `FALSIFY_DESIGN`, `FALSIFY_DESIGN_Z` | seed + 3_000_000; fold_in(key(seed), 2) | the design-point search's noise seed and starts |
"""

from __future__ import annotations

SEED_MOD = 2 ** 31  # integer seeds live in int32 on the device

SAMPLE_DRAW = 0
SAMPLE_NOISE = 1
SAMPLE_SHIFTED = 2
SAMPLE_DEFENSIVE = 3
SAMPLE_CENTRE = 4

TUNE_FRESH = 1_000_003
TUNE_HELD = 2_000_003

ROBUST_PLANTS = 7_000_003
ROBUST_FRESH_DRAWS = 1_000_000

FALSIFY_MC = 1_000_000
FALSIFY_CMA = 2_000_000
FALSIFY_MC_Z = 1
FALSIFY_RESTART = 0
PLANT_RETRY = 2 ** 30
FALSIFY_DESIGN = 3_000_000
FALSIFY_DESIGN_Z = 2


def wrap(seed: int) -> int:
    """An integer seed folded into [0, 2^31)."""
    return int(seed) % SEED_MOD


def robust_plants(study_seed: int, seed: int) -> int:
    """The base seed of robust tuning's plant sets (train + 0, held + 1, fresh + 2)."""
    return wrap(study_seed + ROBUST_PLANTS + 3 * seed)


def robust_fresh(base: int, generation: int) -> int:
    """Robust CMA-ES's plant seed of generation `generation` (`--draws fresh`)."""
    return wrap(base + ROBUST_FRESH_DRAWS + generation)


def ce_stage(study_seed: int, stage: int) -> int:
    """The study seed of cross-entropy stage `stage` (none of them enter the estimate)."""
    return wrap(study_seed + 1 + stage)
