"""What the job store keeps: the database schema, the records it hands out (`JobRecord`,
`Claim`), its errors, and each job's folder layout (`JobFiles`)."""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

from illumgrid.service.models import JobState

ASSEMBLE = -1
PREVIEW = -2  # task idx PREVIEW - r assembles the partial grid of preview round r (worker.rounds)


def preview_task(round_: int) -> int:
    """The task index of preview round `round_`."""
    return PREVIEW - round_


def preview_of(idx: int) -> int | None:
    """The preview round of task `idx`, or None for a level set or the assemble task."""
    return PREVIEW - idx if idx <= PREVIEW else None

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT UNIQUE NOT NULL,
    state TEXT NOT NULL,
    created REAL NOT NULL,
    started REAL,
    finished REAL,
    filename TEXT NOT NULL,
    plan TEXT NOT NULL,
    plan_hash TEXT NOT NULL,
    isovalues TEXT NOT NULL,
    volume TEXT NOT NULL,
    n_levels INTEGER NOT NULL,
    error TEXT,
    rounds TEXT
);
CREATE TABLE IF NOT EXISTS tasks (
    job_id TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    idx INTEGER NOT NULL,
    state TEXT NOT NULL,
    worker TEXT,
    lease_until REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    started REAL,
    finished REAL,
    seconds REAL,
    rays INTEGER,
    digest TEXT,
    round INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (job_id, idx)
);
CREATE INDEX IF NOT EXISTS tasks_state ON tasks(state, job_id);
CREATE INDEX IF NOT EXISTS tasks_finished ON tasks(finished);
CREATE TABLE IF NOT EXISTS log (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    time REAL NOT NULL,
    event TEXT NOT NULL,
    task INTEGER,
    message TEXT NOT NULL,
    data TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX IF NOT EXISTS log_job ON log(job_id, seq);
CREATE INDEX IF NOT EXISTS jobs_finished ON jobs(state, finished);
"""


class StoreError(RuntimeError):
    """The job store cannot do what was asked."""


class UnknownJobError(StoreError, KeyError):
    """No job has this id."""


def file_digest(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (hex); raises OSError if it cannot be read."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class JobFiles:
    """Where a job's files live: `<data_dir>/jobs/<id>/`. Names are ours, never the uploader's."""

    root: Path

    @property
    def volume_npy(self) -> Path:
        """The job's one volume file (`worker.formats.save_normalised`), read in place by all."""
        return self.root / "volume.npy"

    @property
    def volume_npy_gz(self) -> Path:
        return self.root / "volume.npy.gz"

    @property
    def grid_exr(self) -> Path:
        return self.root / "grid.exr"

    @property
    def tolerance_json(self) -> Path:
        """A bake to a tolerance: its tolerance, budget and most rounds (absent otherwise)."""
        return self.root / "tolerance.json"

    def round_json(self, r: int) -> Path:
        """Round `r` >= 1 of a bake to a tolerance: its trace plan, its first level task's index and
        the report of the round before (`service.tasks`)."""
        return self.root / f"round_{r}.json"

    def preview_exr(self, round_: int) -> Path:
        """The partial grid published after preview round `round_`."""
        return self.root / f"preview_{round_}.exr"

    def level_npz(self, k: int) -> Path:
        return self.root / "levels" / f"level_{k:04d}.npz"


@dataclass(frozen=True)
class JobRecord:
    """A row of `jobs` with its task tallies."""

    id: str
    seq: int
    state: JobState
    created: float
    started: float | None
    finished: float | None
    filename: str
    plan: str  # the job's `BakePlan` as JSON: its settings, stored once
    plan_hash: str
    isovalues: list[float]
    volume: dict
    n_levels: int
    error: str | None
    levels_done: int
    task_seconds: float
    rays: int
    preview_round: int | None = None  # the latest preview round whose partial grid is done
    previews: int = 0  # preview tasks the job has
    assembled: dict | None = None  # the assemble task's figures (its log line's data)
    rounds: dict | None = None  # a bake to a tolerance: `service.store.Store.create_job`'s `rounds`

    @property
    def settings(self) -> dict:
        """The job's bake settings, from its plan (`worker.bake.BakeSettings` as JSON)."""
        return json.loads(self.plan)["settings"]


@dataclass(frozen=True)
class Claim:
    """A task a worker holds: level set `idx` of job `job_id` (or the assemble task, idx -1)."""

    job_id: str
    idx: int
    worker: str
    attempt: int

    @property
    def is_assemble(self) -> bool:
        return self.idx == ASSEMBLE


def task_name(idx: int) -> str:
    """How the log names task `idx`."""
    if preview_of(idx) is not None:
        return f"preview {preview_of(idx) + 1}"
    return "assemble" if idx == ASSEMBLE else f"level set {idx}"
