"""A bake in rounds: coarse to fine in value for a preview, and rounds to a tolerance.

Preview rounds: a bake of ``n >= PREVIEW_MIN_LEVELS`` level sets is traced in three rounds,
every 4th level set (and the last, so the first round spans the whole range) first, then every
2nd, then the rest; after each but the last, a partial grid of the levels so far can be assembled
(`partial_bake`). `preview_round` is a pure function of ``(k, n)``, so every runner orders the
same plan the same way.

The estimate of the bake's own error (`worker.crossval`) goes into the assembled metadata with
`annotate`; `finish` is how every bake's grid is made (assembled, then annotated). Rounds to a
tolerance add level sets and paths until that estimate meets a tolerance or a budget runs out:
the pieces are here (`decide_round`, `trace_plan`, `fold_round`, `assemble_round`), the loop that
runs them is the bake driver's (`worker.driver.bake_to_tolerance`).
"""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass

import numpy as np

from illumgrid.worker.crossval import ErrorEstimate, estimate_bake_error
from illumgrid.worker.bake import assemble

PREVIEW_MIN_LEVELS = 8  # fewer level sets bake in one round: a preview would save nothing
MAX_ROUNDS = 6  # rounds to a tolerance at most, round 0 included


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


def annotate(volume, plan, results, assembled) -> ErrorEstimate | None:
    """Put the bake's error estimate (`worker.crossval.estimate_bake_error`) into
    `assembled.meta["error_estimate"]` (the grid file's header takes it from there) and return
    it; None for a bake without per-level cubes."""
    if assembled.levels is None:
        return None
    est = estimate_bake_error(volume, plan, results, assembled.levels)
    assembled.meta["error_estimate"] = est.to_dict()
    return est


def finish(volume, plan, results):
    """The grid of `plan`'s level results with the bake's own error estimate in its metadata: how
    every bake ends, the driver's (`worker.driver`) and the queue's assemble task alike.

    Returns
    -------
    assembled, estimate
        `worker.bake.assemble`'s result and `annotate`'s estimate (None without per-level cubes).
    """
    assembled = assemble(volume, plan, results)
    return assembled, annotate(volume, plan, results, assembled)


# ----------------------------------------------------------------------------- rounds to a tolerance


class BudgetError(ValueError):
    """A budget or tolerance that cannot be read ("300s", "5min", "2e9rays"; "3%")."""


@dataclass(frozen=True)
class Budget:
    """What a bake to a tolerance may spend: wall-clock seconds and/or rays (None: no limit)."""

    seconds: float | None = None
    rays: float | None = None

    @classmethod
    def parse(cls, text: str | None) -> "Budget":
        """``"300"`` or ``"300s"``, ``"5min"``, ``"2e9rays"`` / ``"2000Mrays"``; None: no limit."""
        if not text:
            return cls()
        t = text.strip().lower().replace(" ", "")
        for unit, scale, kind in (("mrays", 1e6, "rays"), ("rays", 1.0, "rays"), ("min", 60.0, "seconds"),
                                  ("s", 1.0, "seconds"), ("", 1.0, "seconds")):
            if t.endswith(unit):
                try:
                    value = float(t[: len(t) - len(unit)]) * scale
                except ValueError:
                    continue
                if not value > 0:
                    raise BudgetError(f"a budget must be positive, got {text!r}")
                return cls(**{kind: value})
        raise BudgetError(f"cannot read the budget {text!r}: give seconds (300, 300s, 5min) or rays (2e9rays)")


def parse_tolerance(text: str) -> float:
    """``"3%"`` or ``"0.03"`` -> 0.03 (a relative RMS error, as a fraction)."""
    t = text.strip()
    try:
        value = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise BudgetError(f"cannot read the tolerance {text!r}: give a percentage (3%) or a fraction (0.03)") from None
    if not 0 < value < 1:
        raise BudgetError(f"a tolerance lies between 0 and 100 %, got {text!r}")
    return value


@dataclass(frozen=True, eq=False)
class RoundsOutcome:
    """A bake in rounds: the final plan (all isovalues, ascending), its assembly, its error
    estimate, one dict per round (what it traced, the estimate after it, rays and seconds so far)
    and why it stopped: ``met``, ``budget``, ``rounds`` (the most rounds ran), ``converged``
    (nothing left to add) or ``single`` (no tolerance asked)."""

    plan: object
    assembled: object
    estimate: ErrorEstimate | None
    rounds: list
    stopped: str


def _round_seed(seed: int, r: int) -> int:
    return int(hashlib.sha256(f"illumgrid-round-{seed}-{r}".encode()).hexdigest()[:8], 16)


def merge_passes(a, b, weight_a: float = 0.5):
    """Two traces of the same level set's points as one: means weighted `weight_a` and
    ``1 - weight_a`` (by their paths), standard errors combined.

    Their points must be the same, row for row, up to float32 rounding (a few units in the last
    place of the coordinates: a level set extracted from a box of bricks rather than the whole
    volume carries its vertices' offsets differently rounded); anything more is refused.
    """
    same = a.points.shape == b.points.shape and np.allclose(
        a.points, b.points, rtol=0.0, atol=16 * np.finfo(np.float32).eps * max(float(np.abs(a.points).max(initial=0.0)), 1.0))
    if not same:
        raise ValueError(f"level set {a.isovalue}: passes traced at different points")
    wa, wb = weight_a, 1.0 - weight_a
    mean = lambda x, y: (wa * np.asarray(x, np.float64) + wb * np.asarray(y, np.float64)).astype(np.float32)
    se = lambda x, y: np.sqrt((wa * np.asarray(x, np.float64)) ** 2 + (wb * np.asarray(y, np.float64)) ** 2).astype(np.float32)
    stats = dict(a.stats, rays=a.stats.get("rays", 0) + b.stats.get("rays", 0),
                 seconds=a.stats.get("seconds", 0.0) + b.stats.get("seconds", 0.0))
    return dataclasses.replace(
        a, emitted=mean(a.emitted, b.emitted), direct=mean(a.direct, b.direct), indirect=mean(a.indirect, b.indirect),
        direct_stderr=se(a.direct_stderr, b.direct_stderr), indirect_stderr=se(a.indirect_stderr, b.indirect_stderr),
        wall_emitted=mean(a.wall_emitted, b.wall_emitted), wall_direct=mean(a.wall_direct, b.wall_direct),
        wall_indirect=mean(a.wall_indirect, b.wall_indirect), stats=stats)


def next_round(estimate: ErrorEstimate, tolerance: float, passes: dict) -> tuple[list[float], list[float]]:
    """What the next round traces: (new isovalues, isovalues to trace once more).

    A level over `tolerance` whose floor (its error at samples its own model did not see, which no
    added level set improves) is at least half its estimate in the square gets another pass of
    paths (its paths doubled, at most 8 passes): the fit's noise is what more paths reduce. Any
    other level over it gets a level set halfway to each neighbour: its error is in value."""
    c = estimate.isovalues
    new, again = set(), set()
    for k in estimate.over(tolerance):
        near = estimate.floor[max(k - 1, 0):k + 2]  # a level without a floor of its own: its neighbours'
        floor = estimate.floor[k] if np.isfinite(estimate.floor[k]) else \
            (float(np.sqrt(np.nanmean(near ** 2))) if np.isfinite(near).any() else 0.0)
        if floor ** 2 >= 0.5 * estimate.per_level[k] ** 2 and passes.get(float(c[k]), 1) < 8:
            again.add(float(c[k]))
            continue
        for j in (k - 1, k + 1):
            if 0 <= j < len(c):
                new.add(float(0.5 * (c[k] + c[j])))
    return sorted(new), sorted(again)


def explicit_plan(plan0, values, seed: int | None = None):
    """`plan0` over the isovalues `values` (ascending), listed explicitly in its settings, and with
    `seed` (None: the plan's own): what each round traces or assembles."""
    s = plan0.settings
    spec = s.isovalues.model_copy(update={"method": "explicit", "values": list(values), "min_count": 1})
    update = {"isovalues": spec} if seed is None else {"isovalues": spec, "seed": seed}
    return dataclasses.replace(plan0, isovalues=tuple(values), settings=s.model_copy(update=update))


def trace_plan(plan0, todo, r: int):
    """The plan of round `r` >= 1: the isovalues `todo` it adds or traces again, with a seed of its
    own derived from the bake's and `r` (`_round_seed`)."""
    return explicit_plan(plan0, todo, seed=_round_seed(plan0.settings.seed, r))


def fold_round(by_value: dict, passes: dict, results) -> tuple[dict, dict]:
    """The level results by isovalue and their passes after a round's `results`: a new isovalue
    is added, one traced before is merged with its earlier passes (`merge_passes`, weighted by
    paths). Returns new dicts; round 0 folds into empty ones."""
    by_value, passes = dict(by_value), dict(passes)
    for res in results:
        c = float(res.isovalue)
        if c in by_value:
            by_value[c] = merge_passes(by_value[c], res, passes[c] / (passes[c] + 1))
            passes[c] += 1
        else:
            by_value[c], passes[c] = res, 1
    return by_value, passes


def assemble_round(volume, plan0, by_value: dict, r: int):
    """The grid after round `r`: every isovalue of `by_value` (ascending) assembled, with its error
    estimate (`annotate`). Round 0 keeps `plan0` itself; later rounds list their isovalues.

    Returns
    -------
    plan, results, assembled, estimate
        The plan assembled, its level results (indexed for it), the assembly and its estimate.
    """
    values = sorted(by_value)
    plan = explicit_plan(plan0, values) if r else plan0
    results = [dataclasses.replace(by_value[c], index=i) for i, c in enumerate(values)]
    return (plan, results, *finish(volume, plan, results))


def traced(results) -> tuple[int, float]:
    """Rays and seconds the level results recorded (all their passes)."""
    return (sum(int(x.stats.get("rays", 0)) for x in results),
            sum(float(x.stats.get("seconds", 0.0)) for x in results))


@dataclass(frozen=True)
class RoundStep:
    """What follows a round: `stopped` (``met``, ``budget``, ``rounds``, ``converged``, ``single``),
    or None and the isovalues the next round adds (`new`) and traces again (`again`)."""

    stopped: str | None
    new: tuple[float, ...] = ()
    again: tuple[float, ...] = ()

    @property
    def todo(self) -> list[float]:
        """The next round's isovalues, ascending."""
        return sorted(self.new + self.again)


def decide_round(estimate: ErrorEstimate | None, tolerance: float | None, passes: dict, *, r: int,
                 max_rounds: int, budget: Budget, rays: float, seconds: float) -> RoundStep:
    """Whether a round follows round `r`, and what it traces (`next_round`).

    The next round's cost is predicted from what the traces so far cost on average (`rays` and
    `seconds` over the passes of `passes`); a round that would take the bake past `budget` is not
    started. A pure function of its inputs, so a bake resumed after a crash decides the same
    where its inputs are the recorded ones.
    """
    if tolerance is None or estimate is None:
        return RoundStep("single")
    if estimate.overall <= tolerance:
        return RoundStep("met")
    if r + 1 >= max_rounds:
        return RoundStep("rounds")
    new, again = next_round(estimate, tolerance, passes)
    if not new and not again:
        return RoundStep("converged")
    traces, n = len(new) + len(again), max(sum(passes.values()), 1)
    if (budget.rays is not None and rays + traces * rays / n > budget.rays) or \
            (budget.seconds is not None and seconds + traces * seconds / n > budget.seconds):
        return RoundStep("budget")
    return RoundStep(None, tuple(new), tuple(again))


def round_record(r: int, results, estimate: ErrorEstimate | None, rays: int, seconds: float) -> dict:
    """One round's line of `RoundsOutcome.rounds` (and of the grid file's ``rounds``)."""
    return {"round": r, "levels": len(results), "estimate": None if estimate is None else estimate.overall,
            "rays": rays, "seconds": seconds}
