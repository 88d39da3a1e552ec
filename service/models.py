"""The service's API contract: pydantic models of every JSON body it sends (OpenAPI at /openapi.json)."""
from __future__ import annotations

from enum import Enum
from typing import Literal

from pydantic import BaseModel, Field

from illumgrid.service.volumes.arrays import RAW_DTYPES


class JobState(str, Enum):
    """Life of a job: queued -> running -> done | failed; cancelled at any point before done."""

    queued = "queued"
    running = "running"
    done = "done"
    failed = "failed"
    cancelled = "cancelled"


ACTIVE_STATES = (JobState.queued, JobState.running)


class JobLinks(BaseModel):
    """Where to find a job's parts (paths relative to the server)."""

    status: str = Field(description="GET: the job's state and progress")
    log: str = Field(description="GET: the job's log")
    grid: str = Field(description="GET: the baked illumination grid (OpenEXR), once done")
    volume: str = Field(description="GET: the normalised float32 volume as .npy, C-order (z, y, x)")
    viewer: str = Field(description="the WebGL viewer page of this job")


class JobProgress(BaseModel):
    """How far the bake is: level sets illuminated out of the plan's total."""

    levels_done: int = Field(ge=0)
    levels_total: int = Field(ge=0)
    fraction: float = Field(ge=0.0, le=1.0, description="levels_done / levels_total (1 when done)")
    eta_seconds: float | None = Field(None, description="estimated seconds to finish; null if unknown")


class JobTimings(BaseModel):
    """Wall-clock times of a job, Unix seconds (UTC) and durations in seconds."""

    created: float
    started: float | None = None
    finished: float | None = None
    queued_seconds: float | None = Field(None, description="from created to the first task claimed")
    run_seconds: float | None = Field(None, description="from the first task claimed to finished (or now)")
    task_seconds: float = Field(0.0, description="sum of the seconds spent in finished tasks")


class VolumeInfo(BaseModel):
    """The normalised volume of a job (frames as in docs/design.md)."""

    shape_zyx: tuple[int, int, int] = Field(description="(D, H, W) of the C-order float32 array")
    spacing: tuple[float, float, float] = Field(description="sample spacing x, y, z in world units")
    origin: tuple[float, float, float] = Field(description="world xyz of sample [0, 0, 0]")
    value_range: tuple[float, float]
    content_hash: str = Field(description="digest of values, spacing and origin (the volume's ETag)")
    filename: str = Field(description="the uploaded file's name, for display only")
    npy_sha256: str | None = Field(None, description="SHA-256 of the served .npy file (checked before serving)")


class ErrorEstimate(BaseModel):
    """The bake's own estimate of the hybrid viewer's error (worker/crossval.py), from each baked
    level set predicted by the others: relative RMS error of luminance, as fractions (0.05 = 5 %),
    the measure of docs/accuracy.md."""

    overall: float | None = Field(description="the whole range of isovalues")
    per_level: list[float | None] = Field(description="around each baked isovalue (the job's `isovalues`); "
                                          "null for a level set without samples")
    exponent: float = Field(description="how the error in value grows with the gap between baked levels")


class Job(BaseModel):
    """A bake job as `GET /jobs/{id}` reports it."""

    id: str
    state: JobState
    progress: JobProgress
    timings: JobTimings
    settings: dict = Field(description="the BakeSettings of the job, all fields")
    isovalues: list[float]
    plan_hash: str
    volume: VolumeInfo
    rays: int = Field(0, description="rays traced by the finished level sets")
    error: str | None = None
    error_estimate: ErrorEstimate | None = Field(None, description="once done: the bake's estimate of "
                                                 "the viewer's error (null for a bake without per-level cubes)")
    grid_version: int = Field(0, ge=0, description="version of the grid `links.grid` serves now: 0 none yet, "
                              "1.. partial grids published while the job runs (coarse to fine in value), "
                              "`grid_versions` the finished one")
    grid_versions: int = Field(1, ge=1, description="the version of the finished grid (preview rounds + 1)")
    links: JobLinks


class JobCreated(BaseModel):
    """The answer to `POST /jobs` (202): the job is queued; follow `links.status`."""

    id: str
    state: JobState
    levels_total: int
    isovalues: list[float]
    links: JobLinks


class JobList(BaseModel):
    """A page of jobs, newest first."""

    jobs: list[Job]
    total: int
    offset: int
    limit: int


class LogEntry(BaseModel):
    """One line of a job's log."""

    time: float = Field(description="Unix seconds")
    event: str = Field(description="created, level_done, assemble_done, task_failed, requeued, cancelled, ...")
    task: int | None = Field(None, description="level-set index, or null for the assemble task / the job")
    message: str
    data: dict = Field(default_factory=dict, description="figures of the event (seconds, rays, points, ...)")


class JobLog(BaseModel):
    """A job's log, oldest first."""

    id: str
    entries: list[LogEntry]


class Health(BaseModel):
    status: str = "ok"


class Stats(BaseModel):
    """The service at a glance."""

    queue_depth: int = Field(description="tasks waiting (queued or with an expired lease)")
    tasks_running: int
    jobs_by_state: dict[str, int]
    workers_configured: int
    workers_alive: int
    worker_restarts: int
    tasks_done_last_minute: int
    tasks_done_last_hour: int
    rays_last_hour: int
    rays_per_second_last_hour: float = Field(description="rays of the level sets done in the last hour / task seconds")
    disk_bytes: int = Field(description="bytes under the data directory (measured at most every few seconds)")
    disk_bytes_age_seconds: float = Field(0.0, description="how old the disk_bytes figure is")
    disk_free_bytes: int
    expire_after_seconds: float = Field(description="finished jobs are deleted this long after they finished")


class UploadForm(BaseModel):
    """The `POST /jobs` multipart form (its schema; the body is streamed by `service.uploads`)."""

    file: bytes = Field(description="the volume: .npy, .nrrd, .nii, .nii.gz, raw bytes, a .tif / .tiff "
                        "stack (OME-TIFF, ImageJ), or a .zip of a DICOM series, TIFF slices or an OME-Zarr")
    settings: str = Field("", description="BakeSettings as a JSON string (defaults if absent)")
    format: str = Field("", description="npy, nrrd, nii, nii.gz, raw, tiff, dicom, omezarr or zip "
                        "(default: from the file name)")
    level: str = Field("", description="OME-Zarr only: the multiscale level, 0 the finest (default: "
                       "the finest within the size limit)")
    shape: str = Field("", description="raw only: sample counts x,y,z")
    dtype: Literal[RAW_DTYPES] = Field(  # type: ignore[valid-type]
        "float32", description="raw only: numpy dtype name (default float32)")
    byte_order: Literal["little", "big"] = Field("little", description="raw only")
    spacing: str = Field("", description="raw only: spacing x,y,z in world units")


class ErrorBody(BaseModel):
    """Every 4xx answer: what was wrong."""

    detail: str
