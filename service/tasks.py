"""The task code both runners share: compute one task of a job and name who holds it.

A task is a pure function of its job folder's inputs (`compute_task`); `service.runner` runs it in
local worker processes, `service.dask_runner` on a Dask cluster. Holders of leases are named
`[tag@]host:pid` (`worker_name`), so the tasks of processes that died on this machine can be
requeued (`release_dead_holders`).
"""
from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass, field
from typing import Protocol

from illumgrid.service.records import ASSEMBLE, JobFiles, preview_of
from illumgrid.service.store import Store
from illumgrid.worker.files import write_atomic
from illumgrid.worker.bake import BakePlan, LevelResult, assemble, illuminate_level, write_bake
from illumgrid.worker.formats import load_normalised
from illumgrid.worker.rounds import (Budget, assemble_round, decide_round, finish, fold_round,
                                     partial_bake, preview_round, preview_rounds, round_record, trace_plan,
                                     traced)


class RunnerError(RuntimeError):
    """The runner cannot start or is asked for something it does not offer."""


class Runner(Protocol):
    """Where tasks run. `start` begins pulling tasks from the store, `stop` ends it."""

    def start(self) -> None: ...

    def stop(self) -> None: ...

    @property
    def workers_configured(self) -> int: ...

    def workers_alive(self) -> int: ...

    @property
    def restarts(self) -> int: ...


def worker_name(pid: int, tag: str | None = None) -> str:
    """The name under which process `pid` of this machine holds leases: `[tag@]host:pid`.

    A process holding several tasks at once (the Dask runner) gives each claim its own `tag`, so
    one task can be requeued without the others.
    """
    name = f"{socket.gethostname()}:{pid}"
    return f"{tag}@{name}" if tag else name


def release_dead_holders(store: Store) -> int:
    """Requeue tasks held by processes of this machine that are gone (a killed server or worker).

    Their claims count as attempts. Returns how many tasks were requeued.
    """
    n = 0
    for name in store.holders():
        host, _, pid = name.rpartition("@")[2].rpartition(":")
        if host == socket.gethostname() and pid.isdigit() and not _pid_alive(int(pid)):
            n += store.release(name, count_attempt=True)
    return n


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def load_job(files: JobFiles, plan_json: str):
    """The job's volume, read from its folder, and its `BakePlan` (the job row's `plan`); a volume
    file that does not match the plan's hash is refused (`VolumeFormatError`, naming the file)."""
    plan = BakePlan.from_json(plan_json)
    return load_normalised(files.volume_npy, plan.volume_spacing, plan.volume_origin,
                           content_hash=plan.volume_hash), plan


class JobGoneError(FileNotFoundError):
    """The job's folder is gone (the job was deleted): its task's result has nowhere to go."""


@dataclass(frozen=True)
class TaskOutcome:
    """What a computed task reports to the store: `Store.complete(claim, **outcome.fields())`.

    Attributes
    ----------
    seconds : float
        Seconds the computation took (wall clock, in the process that ran it).
    rays : int
        Rays traced.
    message : str
        The job log's line for the task.
    data : dict
        Figures for the log line (points, rays, timings).
    """

    seconds: float
    rays: int
    message: str
    data: dict = field(default_factory=dict)
    rounds: dict | None = None
    """An assembled round of a bake to a tolerance: its report, the grid's isovalues, and the next
    round (``next``: its first level task, task count and partial grid) or why it stopped."""

    def fields(self) -> dict:
        return dict(seconds=self.seconds, rays=self.rays, message=self.message, data=self.data,
                    rounds=self.rounds)


def compute_task(files: JobFiles, volume, plan, idx: int) -> TaskOutcome:
    """Compute task `idx` of a job (level set `idx`, or `ASSEMBLE`) and write its result file.

    A pure function of the job folder's inputs: level set `k` is written to `files.level_npz(k)`
    (a level task of a later round of a bake to a tolerance traces its round's plan,
    `round_of_level`),
    the assemble task's grid to `files.grid_exr`, each atomically (temporary file, then rename),
    so a reader sees the whole file or none. A level set whose file already exists (its previous
    holder died before reporting) is read back, not recomputed.

    Parameters
    ----------
    files : JobFiles
        The job's folder; it must exist.
    volume : worker.volume.Volume
        The job's normalised volume (world xyz spacing and origin).
    plan : worker.bake.BakePlan
        The job's plan.
    idx : int
        Level index k >= 0, or `ASSEMBLE` (-1).

    Raises
    ------
    JobGoneError
        The job's folder is gone (deleted while the task ran).
    """
    if not files.root.is_dir():
        raise JobGoneError(f"the job folder {files.root} is gone")
    t0 = time.perf_counter()
    if idx == ASSEMBLE and files.tolerance_json.exists():
        return _assemble_round(files, volume, plan, t0)
    if idx == ASSEMBLE:
        results = [LevelResult.load(files.level_npz(k)) for k in range(len(plan.isovalues))]
        assembled, est = finish(volume, plan, results)
        write_bake(files.grid_exr, volume, plan, assembled)  # atomic (write_grid)
        seconds = time.perf_counter() - t0
        said = f"; estimated error {est.overall:.1%}" if est is not None else ""
        return TaskOutcome(seconds=seconds, rays=0,
                           message=f"assembled the grid from {len(results)} level sets in {seconds:.2f} s{said}",
                           data={"points": assembled.meta.get("points", 0),
                                 "rays_total": assembled.meta.get("rays", 0),
                                 "error_estimate": assembled.meta.get("error_estimate"),
                                 "warnings": assembled.meta.get("warnings", [])})
    if preview_of(idx) is not None:
        return _preview(files, volume, plan, preview_of(idx), t0)
    path = files.level_npz(idx)
    path.parent.mkdir(exist_ok=True)
    if path.exists():
        result = LevelResult.load(path)
        note = " (result found on disk, reused)"
    else:
        traced_plan, k = round_of_level(files, plan, idx)
        result = illuminate_level(volume, traced_plan, k)
        result.save(path)  # atomic, under a name unique to this call
        note = ""
    stats = dict(result.stats)
    seconds = float(stats.get("seconds", time.perf_counter() - t0))
    rays = int(stats.get("rays", 0))
    return TaskOutcome(seconds=seconds, rays=rays, data=stats,
                       message=f"level set {idx} (isovalue {result.isovalue:.6g}): "
                               f"{stats.get('points', 0)} points, {rays} rays, {seconds:.2f} s{note}")


def _preview(files: JobFiles, volume, plan, round_: int, t0: float) -> TaskOutcome:
    """The partial grid of the level sets of rounds <= `round_` (`worker.rounds`), written
    atomically as `files.preview_exr(round_)` with its version in the header. A level file that
    cannot be read is left out: the preview shows what it has, the final grid checks every file."""
    n = len(plan.isovalues)
    results = []
    for k in range(n):
        if preview_round(k, n) <= round_:
            try:
                results.append(LevelResult.load(files.level_npz(k)))
            except (OSError, ValueError, KeyError):
                pass
    if not results:
        raise FileNotFoundError(f"no level set of preview round {round_} could be read")
    sub, reindexed = partial_bake(plan, results)
    assembled = assemble(volume, sub, reindexed)
    assembled.meta["preview_version"] = round_ + 1
    write_bake(files.preview_exr(round_), volume, sub, assembled)
    seconds = time.perf_counter() - t0
    return TaskOutcome(seconds=seconds, rays=0, data={"levels": len(results), "version": round_ + 1},
                       message=f"preview {round_ + 1}: a partial grid of {len(results)} of {n} level sets"
                               f" in {seconds:.2f} s")


# ----------------------------------------------------------------------------- rounds to a tolerance

def write_tolerance(files: JobFiles, tolerance: float, budget, max_rounds: int) -> dict:
    """Make the job a bake to `tolerance` within `budget` (`worker.rounds.Budget`), at most
    `max_rounds` rounds: written to `files.tolerance_json`; returns what `Store.create_job` takes."""
    spec = {"tolerance": float(tolerance), "budget": {"seconds": budget.seconds, "rays": budget.rays},
            "max_rounds": int(max_rounds)}
    write_atomic(files.tolerance_json, json.dumps(spec).encode())
    return spec


def _round_files(files: JobFiles):
    """The job's later rounds written so far: (r, first level task, plan, report of round r - 1)."""
    r, out = 1, []
    while files.round_json(r).exists():
        d = json.loads(files.round_json(r).read_text())
        out.append((r, d["start"], BakePlan.from_json(json.dumps(d["plan"])), d["before"]))
        r += 1
    return out


def round_of_level(files: JobFiles, plan, idx: int):
    """The plan that level task `idx` traces and its index in it: round 0's `plan` for the first
    ``len(plan.isovalues)``, else the round (`worker.rounds.trace_plan`) whose tasks include it."""
    if idx < len(plan.isovalues):
        return plan, idx
    for _, start, traced_plan, _ in _round_files(files):
        if start <= idx < start + len(traced_plan.isovalues):
            return traced_plan, idx - start
    raise FileNotFoundError(f"no round of the job {files.root.name} has level task {idx}")


def _assemble_round(files: JobFiles, volume, plan0, t0: float) -> TaskOutcome:
    """Assemble the latest round of a bake to a tolerance and decide what follows, as
    `worker.driver.bake_to_tolerance` does: the level results of every round merged in round order
    (`fold_round`), assembled with the error estimate, and the next round (`decide_round`) costed
    from the rays and seconds the level results recorded, not the wall clock, so an assembly
    claimed again after a crash decides the same. A next round's plan goes to `files.round_json`
    and the grid so far to a partial grid; the last round's grid, with the rounds and why they
    stopped in its header, to `files.grid_exr`. The latest round is the last whose level results
    are all on disk (a round file written by an assembly that died before reporting has none)."""
    spec = json.loads(files.tolerance_json.read_text())
    n0 = len(plan0.isovalues)
    by_value, passes = fold_round({}, {}, [LevelResult.load(files.level_npz(k)) for k in range(n0)])
    reports, r, start = [], 0, n0
    for r_, first, traced_plan, before in _round_files(files):
        paths = [files.level_npz(first + k) for k in range(len(traced_plan.isovalues))]
        if not all(p.exists() for p in paths):
            break
        by_value, passes = fold_round(by_value, passes, [LevelResult.load(p) for p in paths])
        reports.append(before)
        r, start = r_, first + len(paths)
    plan, results, assembled, est = assemble_round(volume, plan0, by_value, r)
    rays, seconds = traced(results)
    report = round_record(r, results, est, rays, seconds)
    step = decide_round(est, spec["tolerance"], passes, r=r, max_rounds=spec["max_rounds"],
                        budget=Budget(**spec["budget"]), rays=rays, seconds=seconds)
    rounds = {"report": report, "isovalues": [float(c) for c in plan.isovalues], "stopped": step.stopped}
    said = "" if est is None else f", estimated error {est.overall:.1%}"
    if step.stopped is None:
        report.update(added=len(step.new), traced_again=len(step.again))
        next_plan = trace_plan(plan0, step.todo, r + 1)
        write_atomic(files.round_json(r + 1), json.dumps(
            {"start": start, "plan": json.loads(next_plan.to_json()), "before": report}).encode())
        preview = preview_rounds(n0) - 1 + r  # after the coarse-to-fine previews of round 0
        assembled.meta["preview_version"] = preview + 1
        write_bake(files.preview_exr(preview), volume, plan, assembled)
        rounds["next"] = {"start": start, "tasks": len(step.todo), "preview": preview}
        message = (f"round {r}: {len(results)} level sets{said} over the tolerance {100 * spec['tolerance']:.3g}%;"
                   f" round {r + 1} adds {len(step.new)} and traces {len(step.again)} again")
    else:
        assembled.meta.update(rounds=reports + [report], stopped=step.stopped, tolerance=spec["tolerance"])
        write_bake(files.grid_exr, volume, plan, assembled)
        message = (f"assembled the grid of round {r} from {len(results)} level sets{said}; "
                   f"stopped: {step.stopped}")
    seconds_taken = time.perf_counter() - t0
    return TaskOutcome(seconds=seconds_taken, rays=0, message=f"{message} ({seconds_taken:.2f} s)", rounds=rounds,
                       data={"points": assembled.meta.get("points", 0), "rays_total": rays,
                             "error_estimate": assembled.meta.get("error_estimate"), "round": r,
                             "stopped": step.stopped, "warnings": assembled.meta.get("warnings", [])})
