"""The one bake driver: plan, illuminate the level sets, assemble the grid with the bake's own
error estimate, and, asked for a tolerance, go on in rounds until the estimate meets it.

Every bake runs through `bake_to_tolerance`: the command line and `illumgrid.bake` (`bake`, level
sets on a process pool: `worker.bake.illuminate_all`) and Dask (`service.dask_runner.bake_file`:
the plan from the file's slabs, level sets on the cluster). The service's queue runs the same
steps as tasks, one claim at a time (`service.tasks.compute_task`): a level set's
`worker.bake.illuminate_level`, the assemble task's `worker.rounds.finish` (`assemble_round` in
rounds), so the grid a job serves is the one this driver makes of the same plan.
"""
from __future__ import annotations

import os
import time
from typing import Callable

from illumgrid.worker.bake import Assembled, BakePlan, BakeSettings, LevelResult, illuminate_all, plan_bake
from illumgrid.worker.rounds import (MAX_ROUNDS, Budget, RoundsOutcome, assemble_round, decide_round, fold_round,
                                     round_record, trace_plan, traced)
from illumgrid.worker.volume import Volume

Illuminate = Callable[[BakePlan], list[LevelResult]]
"""Level results of every level set of a plan, in level order: where the tracing runs."""


def bake(volume: Volume, settings: BakeSettings | None = None, *, processes: int = 2,
         cache_dir: str | os.PathLike | None = None, progress: Callable[[int, int], None] | None = None,
         record_level: int | None = None, record_every: int = 8,
         results_out: list | None = None) -> tuple[BakePlan, Assembled]:
    """Plan, illuminate every level set on `processes` processes and assemble the grid with its
    error estimate: `bake_to_tolerance` without a tolerance; returns the plan and the assembly.

    `cache_dir` keeps finished level sets (a rerun resumes); `progress(done, total)` follows them;
    `record_level`, `record_every`: a sample of one level set's rays (`worker.bake.illuminate_all`),
    the level results (with that level's `queries`) appended to `results_out` when given.
    """
    out = bake_to_tolerance(volume, settings, processes=processes, cache_dir=cache_dir, progress=progress,
                            record_level=record_level, record_every=record_every, results_out=results_out)
    return out.plan, out.assembled


def bake_to_tolerance(volume: Volume, settings: BakeSettings | None = None, *, tolerance: float | None = None,
                      budget: Budget = Budget(), max_rounds: int = MAX_ROUNDS, plan: BakePlan | None = None,
                      illuminate: Illuminate | None = None, processes: int = 2,
                      cache_dir: str | os.PathLike | None = None, progress: Callable[[int, int], None] | None = None,
                      record_level: int | None = None, record_every: int = 8,
                      results_out: list | None = None) -> RoundsOutcome:
    """Bake `volume`; with a `tolerance`, add level sets and paths in rounds until the error
    estimate meets it.

    Round 0 is `plan` (default `worker.bake.plan_bake` of `settings`). Round r > 0 is itself a
    plan (`worker.rounds.trace_plan`): the isovalues it adds or traces again, listed explicitly,
    with a seed of its own derived from the bake's and r; so every round is a pure function of the
    inputs and the rounds before, and its level sets are cached under that plan's hash like any
    bake's (a rerun traces nothing it has traced). Before each round its cost is predicted from
    the rays and seconds (wall clock, here) per level set so far (`decide_round`); a round that
    would overrun `budget` is not started. Without a tolerance the bake is round 0 (``stopped``
    is ``single``).

    Parameters
    ----------
    volume : Volume
        In memory, or a file's `MappedVolume` (the assembly reads it only at the grid's points).
    illuminate : callable, optional
        ``illuminate(plan) -> [LevelResult]``, every level set of a plan in level order; default
        `worker.bake.illuminate_all` on `processes` processes with `cache_dir` and `progress`.
    record_level, record_every, results_out
        As `bake` (round 0 only).

    Returns
    -------
    RoundsOutcome
        Its assembly's meta adds ``seconds_plan``, ``seconds_wall_levels`` (round 0's tracing),
        ``seconds_total``, ``processes``, ``rounds``, ``stopped`` and ``tolerance``.
    """
    t0 = time.perf_counter()
    plan0 = plan or plan_bake(volume, settings)
    t_plan = time.perf_counter() - t0
    if illuminate is None:
        def illuminate(p: BakePlan) -> list[LevelResult]:
            first = p is plan0
            return illuminate_all(volume, p, processes=processes, cache_dir=cache_dir, progress=progress,
                                  record_level=record_level if first else None, record_every=record_every)
    results0 = illuminate(plan0)
    if results_out is not None:
        results_out.extend(results0)
    t_levels = time.perf_counter() - t0 - t_plan
    by_value, passes = fold_round({}, {}, results0)
    rounds, r = [], 0
    while True:
        plan, results, assembled, est = assemble_round(volume, plan0, by_value, r)
        rays = traced(results)[0]
        rounds.append(round_record(r, results, est, rays, time.perf_counter() - t0))
        step = decide_round(est, tolerance, passes, r=r, max_rounds=max_rounds, budget=budget, rays=rays,
                            seconds=time.perf_counter() - t0)
        if step.stopped is not None:
            break
        r += 1
        by_value, passes = fold_round(by_value, passes, illuminate(trace_plan(plan0, step.todo, r)))
        rounds[-1]["added"], rounds[-1]["traced_again"] = len(step.new), len(step.again)
    assembled.meta.update(rounds=rounds, stopped=step.stopped, tolerance=tolerance, seconds_plan=t_plan,
                          seconds_wall_levels=t_levels, seconds_total=time.perf_counter() - t0, processes=processes)
    return RoundsOutcome(plan=plan, assembled=assembled, estimate=est, rounds=rounds, stopped=step.stopped)
