"""A bake in rounds: coarse to fine in value for a preview, and rounds to a tolerance.

Preview rounds: a bake of ``n >= PREVIEW_MIN_LEVELS`` level sets is traced in three rounds,
every 4th level set (and the last, so the first round spans the whole range) first, then every
2nd, then the rest; after each but the last, a partial grid of the levels so far can be assembled
(`partial_bake`). `preview_round` is a pure function of ``(k, n)``, so every runner orders the
same plan the same way.

The estimate of the bake's own error (`worker.crossval`) goes into the assembled metadata with
`annotate`; `bake_to_tolerance` adds level sets and paths in rounds until that estimate meets a
tolerance or a budget runs out.
"""
from __future__ import annotations

import dataclasses

from illumgrid.worker.crossval import ErrorEstimate, estimate_error

PREVIEW_MIN_LEVELS = 8  # fewer level sets bake in one round: a preview would save nothing


def preview_round(k: int, n: int) -> int:
    """The preview round (0, 1 or 2) of level `k` of `n`: every 4th and the last first, then
    every 2nd, then the rest; all 0 for ``n < PREVIEW_MIN_LEVELS``."""
    if n < PREVIEW_MIN_LEVELS or k % 4 == 0 or k == n - 1:
        return 0
    return 1 if k % 2 == 0 else 2


def preview_rounds(n: int) -> int:
    """How many rounds a bake of `n` level sets has (the last one is the whole bake)."""
    return 1 + max((preview_round(k, n) for k in range(n)), default=0)


def partial_bake(plan, results):
    """A plan of only the levels of `results` (any subset of `plan`'s, by their `index`), and the
    results re-indexed for it; what `worker.bake.assemble` takes to make a partial grid."""
    results = sorted(results, key=lambda r: r.index)
    sub = dataclasses.replace(plan, isovalues=tuple(plan.isovalues[r.index] for r in results))
    return sub, [dataclasses.replace(r, index=i) for i, r in enumerate(results)]


def annotate(results, assembled) -> ErrorEstimate | None:
    """Put the bake's error estimate into `assembled.meta["error_estimate"]` (the grid file's
    header takes it from there) and return it; None for a bake without per-level cubes."""
    if assembled.levels is None:
        return None
    est = estimate_error(results, assembled.levels)
    assembled.meta["error_estimate"] = est.to_dict()
    return est
