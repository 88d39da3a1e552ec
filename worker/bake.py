"""The bake: plan -> illuminate(level set k) -> assemble, each a pure function of its inputs.

A `BakePlan` fixes everything a bake depends on (isovalues, scene, grid, settings) and is named by
a stable hash; `illuminate_level` turns one level set of the plan into radiance samples
(`LevelResult`, cached as `.npz`); `assemble` scatters all samples into the illumination grid.
`illuminate_all` runs the level sets on a process pool with a progress callback and an optional
on-disk cache; the driver that runs a whole bake is `worker.driver`.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from illumgrid.worker.grid import GridSpec, IlluminationGrid, grid_spec_for, splat_to_grid
from illumgrid.worker.gridfile import WallSamples, write_grid
from illumgrid.worker.levelcubes import LevelCubes, splat_level_cubes
from illumgrid.worker.rays import QueryLog
from illumgrid.worker.levelset import (ExtractionVolume, extract_level_set, extraction_step,
                                       representative_points)
from illumgrid.worker.sampling import IsovalueSettings, choose_isovalues
from illumgrid.worker.scene import Scene, SceneSettings, build_scene, scene_geometry, smooth_walls, wall_points
from illumgrid.worker.transport import TransportSettings, estimate_radiance
from illumgrid.worker.unlit import facing_light_radiance, lit_fraction, luminance_sums, solid_side_warning
from illumgrid.worker.files import write_atomic
from illumgrid.worker.volume import ValueSummary, Volume

FORMAT_VERSION = 1
# Bumped whenever the traced radiance of the same plan changes (2: the ceiling's hole left open
# for the light, wall vertices lit from inside their wall); part of the plan's hashes.
LIGHT_VERSION = 2


class BakeError(ValueError):
    """A bake that cannot be made as asked (for example: no level set in the chosen range)."""


class GridSettings(BaseModel):
    """How samples become the illumination grid."""

    model_config = ConfigDict(extra="forbid")
    resolution: int = Field(64, ge=4, le=512, description="grid points along the volume's longest axis")
    method: Literal["bracket", "shepard"] = Field("bracket", description="scattered-data interpolation")
    neighbours: int = Field(16, ge=1, le=256, description="nearest samples blended per grid point")
    power: float = Field(2.0, gt=0, description="inverse-distance weighting exponent")
    smoothing_cells: float = Field(1.0, ge=0, description="distance added to every sample's, in grid cells: "
                                   "averages the nearest samples' noise (0: the paper's Shepard)")
    level_resolution: int = Field(32, ge=0, le=128, description="points along the longest axis of each level "
                                  "set's own ambient-cube grid of indirect light (hybrid mode), at most "
                                  "`resolution`; 0: none")


class BakeSettings(BaseModel):
    """Everything a bake depends on besides the volume; the same model for CLI and service."""

    model_config = ConfigDict(extra="forbid")
    # Defaults: the measured speed-accuracy point "uniform24 r64 s16" (docs/speed_accuracy.csv):
    # the head's held-out hybrid error 4.9 % at 100^3 (4.8 % at twice the paths), the fluid's 7.5 %
    # at 48^3, where 32 grid points (6.6 %, 8.8 %) or 8 paths (5.8-6.0 %, 9.3 %) fall behind.
    isovalues: IsovalueSettings = Field(default_factory=IsovalueSettings)
    scene: SceneSettings = Field(default_factory=SceneSettings)
    transport: TransportSettings = Field(default_factory=TransportSettings)
    grid: GridSettings = Field(default_factory=GridSettings)
    # Walls: a 32-cell mesh smoothed by 1.5 of its cells errs 2.3-3.8 % on the demos' held-out
    # isovalues, where 16 cells smoothed by 1 erred 3.2-5.5 % (the mesh's own interpolation was
    # the floor); it costs 4x the walls' rays (docs/accuracy.md, "Two per cent").
    wall_resolution: int = Field(32, ge=1, le=128, description="cells per wall edge for the walls' colour vectors")
    wall_samples: int = Field(256, ge=1, le=1 << 16, description="paths per wall vertex and level set")
    wall_smoothing: float = Field(1.5, ge=0, le=8, description="width (sigma, in cells of the wall mesh) of the "
                                  "Gaussian that smooths each wall's indirect light per level set; 0: none")
    seed: int = Field(0, ge=0, description="seed of every random generator of the bake")


@dataclass(frozen=True)
class BakePlan:
    """What a bake will compute: JSON-serialisable, named by `hash`."""

    settings: BakeSettings
    isovalues: tuple[float, ...]
    scene: Scene
    grid: GridSpec
    volume_hash: str
    report: dict = field(default_factory=dict)
    extraction_step: tuple[int, int, int] = (1, 1, 1)
    """Samples block-averaged along x, y, z before extracting the level sets (`worker.levelset`)."""
    volume_spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    volume_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The volume's placement, world xyz (its samples are the job's one volume file); `volume_hash`
    covers it, so the plan's hash names it without these fields."""

    def _hash_extraction(self, h) -> None:
        # Named only when the volume is coarsened: plans extracted at full resolution keep their hashes.
        if tuple(self.extraction_step) != (1, 1, 1):
            h.update(f"extraction-step-{tuple(self.extraction_step)}".encode())

    @property
    def hash(self) -> str:
        h = hashlib.sha256()
        h.update(f"illumgrid-bake-{FORMAT_VERSION}-{LIGHT_VERSION}".encode())
        self._hash_extraction(h)
        h.update(self.volume_hash.encode())
        h.update(self._settings_json({}).encode())
        h.update(json.dumps([float(c) for c in self.isovalues]).encode())
        return h.hexdigest()[:32]

    def _settings_json(self, exclude: dict) -> str:
        # The mixed sampling's share is named only where it is used: other plans keep their hashes.
        if self.settings.isovalues.method != "mixed":
            exclude = dict(exclude, isovalues={"mix"})
        if self.settings.scene.hash_exclude():  # as Scene.hash: the scene's later fields at their old values
            exclude = dict(exclude, scene=self.settings.scene.hash_exclude())
        return self.settings.model_dump_json(exclude=exclude or None)

    @property
    def light_hash(self) -> str:
        """The hash of what the level results depend on: the plan's, less the per-level cubes'
        resolution and the walls' smoothing (assembly settings); names the level results' cache folder."""
        h = hashlib.sha256()
        h.update(f"illumgrid-bake-{FORMAT_VERSION}-{LIGHT_VERSION}".encode())
        self._hash_extraction(h)
        h.update(self.volume_hash.encode())
        h.update(self._settings_json({"grid": {"level_resolution"}, "wall_smoothing": True}).encode())
        h.update(json.dumps([float(c) for c in self.isovalues]).encode())
        return h.hexdigest()[:32]

    def to_json(self) -> str:
        return json.dumps(
            {
                "settings": self.settings.model_dump(mode="json"),
                "isovalues": [float(c) for c in self.isovalues],
                "scene": json.loads(self.scene.to_json()),
                "grid": self.grid.to_dict(),
                "volume_hash": self.volume_hash,
                "report": self.report,
                "extraction_step": list(self.extraction_step),
                "volume_spacing": list(self.volume_spacing),
                "volume_origin": list(self.volume_origin),
            }
        )

    @classmethod
    def from_json(cls, text: str) -> "BakePlan":
        d = json.loads(text)
        return cls(
            settings=BakeSettings.model_validate(d["settings"]),
            isovalues=tuple(d["isovalues"]),
            scene=Scene.from_json(json.dumps(d["scene"])),
            grid=GridSpec.from_dict(d["grid"]),
            volume_hash=d["volume_hash"],
            report=d.get("report", {}),
            extraction_step=tuple(d.get("extraction_step", (1, 1, 1))),
            volume_spacing=tuple(d.get("volume_spacing", (1.0, 1.0, 1.0))),
            volume_origin=tuple(d.get("volume_origin", (0.0, 0.0, 0.0))),
        )


def bake_geometry(volume: Volume, settings: BakeSettings | None = None):
    """The grid of a bake of `volume` with `settings` and the step its level sets are extracted at:
    ``(GridSpec, (sx, sy, sz))``, from the volume's placement alone (no sample is read)."""
    settings = settings or BakeSettings()
    spec = grid_spec_for(volume, settings.grid.resolution)
    return spec, extraction_step(volume.spacing, spec.spacing)


def plan_bake(volume: Volume, settings: BakeSettings | None = None, *, summary: ValueSummary | None = None,
              coarse: Volume | None = None, volume_hash: str | None = None) -> BakePlan:
    """Choose the isovalues, build the scene and the grid for `volume`: the one planner of every bake.

    Uniform and explicit isovalues need only the samples' range and distinct values
    (`ValueSummary`); the adaptive and mixed choices read gradients. For a volume in memory both
    come from its samples (the summary in z slabs on two threads, the gradients of the whole
    volume) and its hash is computed beside them on a thread of its own. For a volume on disk
    (a `formats.volumefile.MappedVolume`, whose samples are not read here) pass what a pass over
    its file gave: `summary`, `coarse` (the block mean at `bake_geometry`'s step, whose gradients
    the adaptive choice then reads) and `volume_hash`.
    """
    settings = settings or BakeSettings()
    spec, step = bake_geometry(volume, settings)
    adaptive = settings.isovalues.reads_gradients
    with ThreadPoolExecutor(max_workers=1) as pool:
        digest = pool.submit(volume.content_hash) if volume_hash is None else None  # hashlib releases the GIL
        t0 = time.perf_counter()
        if adaptive:
            source = volume if coarse is None else coarse
        else:
            source = (summary or ValueSummary.of_slabs(volume.values)).stand_in()
        choice = choose_isovalues(source, settings.isovalues, default_delta=float(max(spec.spacing)))
        report = dict(choice.report, seconds=time.perf_counter() - t0)
        if adaptive and coarse is not None and step != (1, 1, 1):
            report["gradients_from"] = f"the block mean by {list(step)}"
        volume_hash = volume_hash or digest.result()
    if len(choice.isovalues) == 0:
        raise BakeError(f"nothing to bake: {choice.report.get('reason', 'no isovalue chosen')}")
    return BakePlan(settings=settings, isovalues=tuple(float(c) for c in choice.isovalues),
                    scene=build_scene(settings.scene, *volume.bounds()), grid=spec,
                    volume_hash=volume_hash, report=report, extraction_step=step,
                    volume_spacing=tuple(map(float, volume.spacing)), volume_origin=tuple(map(float, volume.origin)))


_ARRAYS = ("points", "normals", "emitted", "direct", "indirect", "direct_stderr", "indirect_stderr",
           "wall_emitted", "wall_direct", "wall_indirect")


@dataclass(frozen=True, eq=False)
class LevelResult:
    """Radiance samples of one baked level set (world xyz; radiance in scene units W/(sr m^2)).

    `points`/`normals` (n, 3) are the illuminated level-set points; the radiance arrays are (n, 3)
    RGB; the `wall_*` arrays are (w, 3) at the wall vertices for this isovalue. `queries` holds the
    object's and the walls' `QueryLog` when the level was illuminated with ``record_every`` (never
    saved).
    """

    index: int
    isovalue: float
    points: np.ndarray
    normals: np.ndarray
    emitted: np.ndarray
    direct: np.ndarray
    indirect: np.ndarray
    direct_stderr: np.ndarray
    indirect_stderr: np.ndarray
    wall_emitted: np.ndarray
    wall_direct: np.ndarray
    wall_indirect: np.ndarray
    stats: dict = field(default_factory=dict)
    queries: dict[str, QueryLog] | None = None

    @property
    def total(self) -> np.ndarray:
        return self.emitted + self.direct + self.indirect

    @property
    def wall_total(self) -> np.ndarray:
        return self.wall_emitted + self.wall_direct + self.wall_indirect

    def save(self, path: str | os.PathLike) -> None:
        """Write as `.npz`, atomically (temporary file, then rename)."""
        write_atomic(path, lambda tmp: np.savez(
            tmp, index=self.index, isovalue=self.isovalue, stats=json.dumps(self.stats),
            **{k: getattr(self, k) for k in _ARRAYS}), fsync=True)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "LevelResult":
        with np.load(path) as z:
            return cls(index=int(z["index"]), isovalue=float(z["isovalue"]),
                       stats=json.loads(str(z["stats"])), **{k: z[k] for k in _ARRAYS})


def level_rng(plan: BakePlan, k: int) -> np.random.Generator:
    """The generator of level set `k`: independent of which process runs it."""
    return np.random.default_rng([plan.settings.seed, k])


def extraction_volume(volume: Volume | ExtractionVolume, plan: BakePlan) -> ExtractionVolume:
    """What the plan's level sets are extracted from: `volume` at the plan's extraction step.

    Prepared once per volume object and reused (the block mean and the brick table cost a pass
    over the volume; a process that illuminates several level sets of one volume pays it once).
    """
    if isinstance(volume, ExtractionVolume):
        return volume
    return _prepared(volume, tuple(plan.extraction_step))


@lru_cache(maxsize=1)
def _prepared(volume: Volume, step: tuple[int, int, int]) -> ExtractionVolume:
    return ExtractionVolume.prepare(volume, step)


def illuminate_level(volume: Volume | ExtractionVolume, plan: BakePlan, k: int, *,
                     record_every: int = 0) -> LevelResult:
    """Extract level set `k` of the plan, illuminate its grid-representative points and the walls.

    `volume` is the plan's volume or its prepared `extraction_volume`. The level set comes from
    the volume at the plan's extraction step; its stats hold the time of each stage and, under
    ``queries``, the object's and the walls' Embree rays and seconds per query kind. With
    `record_every` > 0 every `record_every`-th batch of rays of each kind is kept in the result's
    `queries` (`worker.rays.QueryLog`), to be replayed bare.
    """
    t0, cpu0 = time.perf_counter(), time.process_time()
    c = plan.isovalues[k]
    rng = level_rng(plan, k)
    transport = plan.settings.transport
    source = extraction_volume(volume, plan)
    level_set = source.extract(c, solid=plan.scene.settings.solid)
    t_extract = time.perf_counter() - t0
    if level_set is None:
        geometry = scene_geometry(plan.scene, None, None)
        points = np.zeros((0, 3), np.float32)
        normals = np.zeros((0, 3), np.float32)
    else:
        geometry = scene_geometry(plan.scene, level_set.vertices, level_set.faces)
        keep = representative_points(level_set, plan.grid)
        points, normals = level_set.vertices[keep], level_set.normals[keep]
    geometry.ray_scene(transport.threads)  # Embree's BVH, timed here rather than in the first query
    t_scene = time.perf_counter() - t0 - t_extract
    cpu_extract_scene = time.process_time() - cpu0
    obj = estimate_radiance(geometry, points, normals, plan.scene.object_material(),
                            samples=transport.samples, rng=rng, settings=transport, record_every=record_every)
    t_trace = time.perf_counter() - t0 - t_extract - t_scene
    material = plan.scene.object_material()
    facing = facing_light_radiance(plan.scene.light, points,
                                   np.add(material.albedo, material.transmission))
    walls = wall_points(plan.scene, plan.settings.wall_resolution)
    wall = estimate_radiance(geometry, walls.points, walls.normals, walls.material(),
                             samples=plan.settings.wall_samples, rng=rng, settings=transport,
                             record_every=record_every)
    seconds = time.perf_counter() - t0
    stats = {
        "isovalue": c,
        "vertices": 0 if level_set is None else int(len(level_set.vertices)),
        "faces": 0 if level_set is None else int(len(level_set.faces)),
        "points": int(len(points)),
        "rays": int(obj.rays_traced + wall.rays_traced),
        "bricks_crossed": source.expected_cost(c),
        "extraction_step": list(source.step),
        "seconds_extract": t_extract,
        "seconds_scene": t_scene,
        "seconds_trace": t_trace,
        "seconds_walls": seconds - t_extract - t_scene - t_trace,
        "seconds": seconds,
        "cpu_seconds": time.process_time() - cpu0,  # this process's, all stages
        "cpu_seconds_extract_scene": cpu_extract_scene,
        "queries": {"object": obj.queries.stats(), "walls": wall.queries.stats()},
        "pid": os.getpid(),
        "peak_rss_mb": peak_rss_mb(),
        "empty": level_set is None,
        "lit": luminance_sums(obj.direct, facing),  # `worker.unlit`: is the object's lit side the lit one?
    }
    return LevelResult(
        index=k, isovalue=c, points=points, normals=normals,
        emitted=obj.emitted, direct=obj.direct, indirect=obj.indirect,
        direct_stderr=obj.direct_stderr, indirect_stderr=obj.indirect_stderr,
        wall_emitted=wall.emitted, wall_direct=wall.direct, wall_indirect=wall.indirect,
        stats=stats, queries={"object": obj.queries, "walls": wall.queries} if record_every else None,
    )


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, MiB (Linux's VmHWM: the process's own, unlike
    ``ru_maxrss``, which a spawned process inherits from the parent it was forked from)."""
    try:
        with open("/proc/self/status") as fh:
            return next(int(line.split()[1]) for line in fh if line.startswith("VmHWM")) / 1024.0
    except (OSError, StopIteration, ValueError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def costliest_first(source: ExtractionVolume, plan: BakePlan, levels: list[int]) -> list[int]:
    """The level indices in order of expected cost, largest first (bricks crossed; ties by index).

    Handed to a pool in this order, the long level sets start first and the short ones fill in
    at the end, so no process is left running one big level set alone.
    """
    return sorted(levels, key=lambda k: (-source.expected_cost(plan.isovalues[k]), k))


@dataclass(frozen=True)
class Assembled:
    """The finished bake: the grid, the walls' colour vectors, the file's metadata and the
    per-level ambient cubes of indirect light (None when ``level_resolution`` is 0)."""

    grid: IlluminationGrid
    walls: WallSamples
    meta: dict
    levels: LevelCubes | None = None


def assemble(volume: Volume, plan: BakePlan, results: list[LevelResult]) -> Assembled:
    """Scatter every level set's samples into the illumination grid (total and indirect)."""
    t0 = time.perf_counter()
    results = sorted(results, key=lambda r: r.index)
    if len(results) != len(plan.isovalues):
        raise ValueError(f"assemble needs {len(plan.isovalues)} level results, got {len(results)}")
    points = np.concatenate([r.points for r in results])
    level = np.concatenate([np.full(len(r.points), r.index, np.int32) for r in results])
    g = plan.settings.grid
    isovalues = np.asarray(plan.isovalues)

    def splat(values: np.ndarray, smoothing: float):
        return splat_to_grid(points, values.astype(np.float32), level, isovalues, volume, plan.grid,
                             method=g.method, k=g.neighbours, power=g.power, smoothing=smoothing)

    # Direct light keeps its shadows as sharp as the samples allow (no smoothing); the smooth
    # indirect light is averaged over neighbouring samples, whose noise dominates its error.
    sharp, confidence = splat(np.concatenate([r.emitted + r.direct for r in results]), 0.0)
    indirect, _ = splat(np.concatenate([r.indirect for r in results]), g.smoothing_cells * plan.grid.cell)
    alpha = confidence[..., None]
    grid = IlluminationGrid(total=np.concatenate([sharp + indirect, alpha], axis=-1),
                            indirect=np.concatenate([indirect, alpha], axis=-1),
                            spec=plan.grid)
    levels = level_cubes(volume, plan, results)
    wm = wall_points(plan.scene, plan.settings.wall_resolution)
    # the walls' indirect light is smooth and its samples noisy (256 paths: ~8 % per vertex)
    wall_indirect = smooth_walls(np.stack([r.wall_indirect for r in results]), plan.settings.wall_resolution,
                                 plan.settings.wall_smoothing)
    walls = WallSamples(vertices=wm.vertices, normals=wm.normals, albedo=wm.albedo, faces=wm.faces,
                        total=(np.stack([r.wall_emitted + r.wall_direct for r in results]) + wall_indirect
                               ).astype(np.float32),
                        indirect=wall_indirect.astype(np.float32))
    seconds_grid = time.perf_counter() - t0
    lit = [lit_fraction(r.stats["lit"]) if "lit" in r.stats else None for r in results]
    warning = solid_side_warning([r.isovalue for r in results], lit, plan.scene.settings.solid)
    meta = {
        "hash": plan.hash,
        "format_version": FORMAT_VERSION,
        "settings": plan.settings.model_dump(mode="json"),
        "isovalue_report": plan.report,
        "samples_per_point": plan.settings.transport.samples,
        "points": int(len(points)),
        "rays": int(sum(r.stats.get("rays", 0) for r in results)),
        "seconds_levels": float(sum(r.stats.get("seconds", 0.0) for r in results)),
        "seconds_grid": seconds_grid,
        "levels": [r.stats for r in results],
        "lit_fractions": lit,
        "warnings": [warning] if warning else [],
    }
    return Assembled(grid=grid, walls=walls, meta=meta, levels=levels)


def level_cubes(volume: Volume, plan: BakePlan, results: list[LevelResult]) -> LevelCubes | None:
    """Every level set's ambient cubes of indirect light on its own coarse grid (None if disabled)."""
    g = plan.settings.grid
    if g.level_resolution == 0:
        return None
    spec = grid_spec_for(volume, max(min(g.level_resolution, g.resolution), 2))  # never finer than the grid
    results = sorted(results, key=lambda r: r.index)

    def one(r: LevelResult) -> np.ndarray:
        return splat_level_cubes(r.points, r.normals, r.indirect, spec,  # its own k: a 6-bin fit
                                 smoothing=g.smoothing_cells * spec.cell)

    with ThreadPoolExecutor(max_workers=2) as pool:  # KD-tree queries and einsum release the GIL
        values = np.stack(list(pool.map(one, results)))
    return LevelCubes(values=values, spec=spec, isovalues=np.asarray(plan.isovalues),
                      samples=np.array([len(r.points) for r in results]))


def write_bake(path: str | os.PathLike, volume: Volume, plan: BakePlan, assembled: Assembled) -> None:
    """Write the assembled bake as the illumgrid OpenEXR file."""
    write_grid(path, assembled.grid, assembled.walls, dict(assembled.meta),
               isovalues=plan.isovalues, scene_json=plan.scene.to_json(), volume=volume,
               levels=assembled.levels)


# ----------------------------------------------------------------------------- process pool

_POOL_VOLUME: ExtractionVolume | None = None
_POOL_PLAN: BakePlan | None = None


def _pool_init(source: ExtractionVolume, plan_json: str):
    """Each process gets the volume the level sets are extracted from (the coarse one, if any)."""
    global _POOL_VOLUME, _POOL_PLAN
    _POOL_VOLUME = source
    _POOL_PLAN = BakePlan.from_json(plan_json)


def _pool_level(k: int, record_every: int) -> LevelResult:
    return illuminate_level(_POOL_VOLUME, _POOL_PLAN, k, record_every=record_every)


def illuminate_all(volume: Volume, plan: BakePlan, *, processes: int = 2,
                   cache_dir: str | os.PathLike | None = None,
                   progress: Callable[[int, int], None] | None = None,
                   record_level: int | None = None, record_every: int = 8) -> list[LevelResult]:
    """Illuminate every level set of the plan on `processes` processes (1: in this process).

    With `cache_dir`, results are kept as `cache_dir/<plan.light_hash>/level_<k>.npz` and reused.
    `progress(done, total)` is called after each level set. The level sets are started costliest
    first (`costliest_first`); each process receives only the volume they are extracted from.
    With `record_level`, that level set (when not read from the cache) keeps every
    `record_every`-th batch of its rays (`illuminate_level`).
    """
    n = len(plan.isovalues)
    cache = Path(cache_dir) / plan.light_hash if cache_dir is not None else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    results: dict[int, LevelResult] = {}
    todo = []
    for k in range(n):
        f = cache / f"level_{k:03d}.npz" if cache is not None else None
        if f is not None and f.exists():
            results[k] = LevelResult.load(f)
        else:
            todo.append(k)

    def done(r: LevelResult):
        results[r.index] = r
        if cache is not None:
            r.save(cache / f"level_{r.index:03d}.npz")
        if progress:
            progress(len(results), n)

    if progress:
        progress(len(results), n)
    if not todo:
        return [results[k] for k in range(n)]
    source = extraction_volume(volume, plan)
    todo = costliest_first(source, plan, todo)
    every = lambda k: record_every if k == record_level else 0
    if processes <= 1 or len(todo) <= 1:
        for k in todo:
            done(illuminate_level(source, plan, k, record_every=every(k)))
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=processes, mp_context=ctx, initializer=_pool_init,
                                 initargs=(source, plan.to_json())) as pool:
            futures = [pool.submit(_pool_level, k, every(k)) for k in todo]
            for fut in as_completed(futures):
                done(fut.result())
    return [results[k] for k in range(n)]


@dataclass(frozen=True, eq=False)
class LevelSetRendering:
    """Direct (grid-free) radiance at every vertex of one level set: the accuracy reference."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    radiance: np.ndarray
    radiance_direct: np.ndarray
    radiance_indirect: np.ndarray
    radiance_stderr: np.ndarray
    scene: str
    rays: int

    def arrays(self) -> dict:
        return {k: getattr(self, k) for k in ("vertices", "faces", "normals", "radiance",
                                               "radiance_direct", "radiance_indirect",
                                               "radiance_stderr", "scene")}


def render_level_set(volume: Volume, isovalue: float, settings: BakeSettings | None = None, *,
                     samples: int | None = None, rng: np.random.Generator | None = None
                     ) -> LevelSetRendering | None:
    """Illuminate every vertex of the level set at `isovalue` in the bake's scene (no grid).

    Returns None when the level set is empty. `radiance_stderr` is the standard error of the
    total (direct and indirect estimates combined in quadrature).
    """
    settings = settings or BakeSettings()
    level_set = extract_level_set(volume, isovalue, solid=settings.scene.solid)
    if level_set is None:
        return None
    scene = build_scene(settings.scene, *volume.bounds())
    geometry = scene_geometry(scene, level_set.vertices, level_set.faces)
    rng = rng if rng is not None else np.random.default_rng(settings.seed)
    est = estimate_radiance(geometry, level_set.vertices, level_set.normals, scene.object_material(),
                            samples=samples or settings.transport.samples, rng=rng,
                            settings=settings.transport)
    return LevelSetRendering(
        vertices=level_set.vertices, faces=level_set.faces, normals=level_set.normals,
        radiance=(est.emitted + est.direct + est.indirect).astype(np.float32),
        radiance_direct=est.direct, radiance_indirect=est.indirect,
        radiance_stderr=np.sqrt(est.direct_stderr ** 2 + est.indirect_stderr ** 2).astype(np.float32),
        scene=scene.to_json(), rays=int(est.rays_traced))
