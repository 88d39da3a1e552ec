"""The task code both runners share: compute one task of a job and name who holds it.

A task is a pure function of its job folder's inputs (`compute_task`); `service.runner` runs it in
local worker processes, `service.dask_runner` on a Dask cluster. Holders of leases are named
`[tag@]host:pid` (`worker_name`), so the tasks of processes that died on this machine can be
requeued (`release_dead_holders`).
"""
from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass, field
from typing import Protocol

from illumgrid.service.records import ASSEMBLE, JobFiles, preview_of
from illumgrid.service.store import Store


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


def load_job(files: JobFiles):
    """The job's normalised volume and its `BakePlan`, read from the job folder."""
    from illumgrid.service.volumes import load_normalised
    from illumgrid.worker.bake import BakePlan

    return load_normalised(files.volume_npz), BakePlan.from_json(files.plan_json.read_text())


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

    def fields(self) -> dict:
        return dict(seconds=self.seconds, rays=self.rays, message=self.message, data=self.data)


def compute_task(files: JobFiles, volume, plan, idx: int) -> TaskOutcome:
    """Compute task `idx` of a job (level set `idx`, or `ASSEMBLE`) and write its result file.

    A pure function of the job folder's inputs: level set `k` is written to `files.level_npz(k)`,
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
    from illumgrid.worker.bake import LevelResult, assemble, illuminate_level, write_bake
    from illumgrid.worker.rounds import annotate

    if not files.root.is_dir():
        raise JobGoneError(f"the job folder {files.root} is gone")
    t0 = time.perf_counter()
    if idx == ASSEMBLE:
        results = [LevelResult.load(files.level_npz(k)) for k in range(len(plan.isovalues))]
        assembled = assemble(volume, plan, results)
        est = annotate(volume, plan, results, assembled)
        write_bake(files.grid_exr, volume, plan, assembled)  # atomic (write_grid)
        seconds = time.perf_counter() - t0
        said = f"; estimated error {est.overall:.1%}" if est is not None else ""
        return TaskOutcome(seconds=seconds, rays=0,
                           message=f"assembled the grid from {len(results)} level sets in {seconds:.2f} s{said}",
                           data={"points": assembled.meta.get("points", 0),
                                 "rays_total": assembled.meta.get("rays", 0),
                                 "error_estimate": assembled.meta.get("error_estimate")})
    if preview_of(idx) is not None:
        return _preview(files, volume, plan, preview_of(idx), t0)
    path = files.level_npz(idx)
    path.parent.mkdir(exist_ok=True)
    if path.exists():
        result = LevelResult.load(path)
        note = " (result found on disk, reused)"
    else:
        result = illuminate_level(volume, plan, idx)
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
    from illumgrid.worker.bake import LevelResult, assemble, write_bake
    from illumgrid.worker.rounds import partial_bake, preview_round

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
