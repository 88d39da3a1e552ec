"""The baked grid on disk: one OpenEXR file (``grid.exr``) with two scanline parts.

Layout (what a reader in another language must parse)
-----------------------------------------------------
Multi-part OpenEXR 2, scanline parts, ZIP compression (zlib, 16 scanlines per chunk),
``lineOrder`` INCREASING_Y, little-endian as every EXR. Both parts share ``displayWindow``
(the grid part's window, as multi-part files require); each part's ``dataWindow`` gives its size.

Part 0, ``name`` = ``"grid"``: width ``W``, height ``D * H``; channels (HALF, stored sorted by
name) ``indirect.A indirect.B indirect.G indirect.R total.A total.B total.G total.R``.
Row ``k * H + j`` holds grid row ``j`` of z slice ``k``, pixel ``i`` its grid point ``(k, j, i)``,
so each channel's row-major buffer is the C-order ``(D, H, W)`` array ``texImage3D`` takes.
RGB is radiance (W/(sr m^2), scene units, clipped to the half range 65504), A is confidence
in [0, 1]. Grid point ``(k, j, i)`` sits at world ``gridOrigin + (i, j, k) * gridSpacing``.
Header attributes (EXR type in brackets):

- ``illumgridVersion`` [int] = 1
- ``gridDims`` [v3i] (W, H, D); ``gridOrigin``, ``gridSpacing`` [v3f] world xyz
- ``volumeDims`` [v3i] (W, H, D) of the volume; ``volumeOrigin``, ``volumeSpacing`` [v3f]
- ``isovalues`` [floatvector] the L baked isovalues, ascending
- ``scene`` [string] JSON, as ``Scene.to_json()``; ``bake`` [string] JSON (settings, method,
  sample counts, timings, hash; ``error_estimate``: ``worker.crossval.ErrorEstimate.to_dict()``;
  ``warnings``: what the bake found wrong, e.g. an object lit from its solid side, ``worker.unlit``)
- ``scenePreset`` [string] the scene's preset (``cornell``, ``studio``) and ``solid`` [string]
  the object's side of the isovalue (``above``, ``below``), as in the scene's settings; a file
  without them is ``cornell`` and ``above``
- optional, in files baked with the error estimate (``worker.crossval``): ``errorEstimate``
  [floatvector] L figures, the hybrid viewer's estimated relative RMS error of luminance around
  each baked level (a fraction; -1 for a level without samples); ``errorEstimateOverall`` [float]
  the bake's overall figure. Files without them read as having no estimate.
- optional, in a partial file of a bake still running: ``previewVersion`` [int] >= 1, counting
  the partial files published before it (the finished file has none)

Part 1, ``name`` = ``"walls"``: width ``n`` wall vertices, height ``L`` (row ``l`` is isovalue
``l``); channels (FLOAT) ``indirect.B indirect.G indirect.R total.B total.G total.R``.
Header attributes: ``wallVertices``, ``wallNormals``, ``wallAlbedo`` [floatvector] n * 3 world
xyz (albedo RGB), ``wallFaces`` [floatvector] m * 3 vertex indices (exact integers as float32,
so n < 2**24).

Part 2, optional, ``name`` = ``"levels"``: every baked level set's ambient cubes of indirect
light (``worker.levelcubes``), what the hybrid viewer shows as indirect light. Width ``w``,
height ``L * d * h`` for a ``(w, h, d)`` grid: row ``(l * d + k) * h + j`` holds grid row ``j``
of z slice ``k`` of level ``l``. Channels (HALF) ``<bin>.R/G/B`` for the bins
``px nx py ny pz nz`` (normals facing +x, -x, +y, -y, +z, -z): 18 channels. Header attributes:
``levelDims`` [v3i] (w, h, d); ``levelOrigin``, ``levelSpacing`` [v3f] world xyz;
``levelSamples`` [floatvector] L sample counts (a level with 0 brackets nothing).

A file needs at least one isovalue and one wall vertex: EXR has no empty images or lists.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import OpenEXR

from illumgrid.worker.files import write_atomic
from illumgrid.worker.grid import GridSpec, IlluminationGrid
from illumgrid.worker.levelcubes import BIN_NAMES, LevelCubes
from illumgrid.worker.volume import Volume

VERSION = 1
GRID_CHANNELS = tuple(f"{q}.{c}" for q in ("total", "indirect") for c in "RGBA")
WALL_CHANNELS = tuple(f"{q}.{c}" for q in ("total", "indirect") for c in "RGB")
LEVEL_CHANNELS = tuple(f"{b}.{c}" for b in BIN_NAMES for c in "RGB")
HALF_MAX = 65504.0
_EXACT_FLOAT32_INT = 1 << 24


class GridFileError(ValueError):
    """A grid file that is missing, corrupt, foreign, or cannot be written as asked."""


@dataclass(frozen=True, eq=False)
class WallSamples:
    """Radiance of the box walls' vertices, one row per baked isovalue.

    Attributes
    ----------
    vertices, normals : ndarray, float32, shape (n, 3)
        World xyz; unit normals into the box.
    albedo : ndarray, float32, shape (n, 3)
        RGB reflectance.
    faces : ndarray, int32, shape (m, 3)
        Vertex indices.
    total, indirect : ndarray, float32, shape (L, n, 3)
        Exitant radiance (W/(sr m^2), scene units) with the level set of isovalue ``l`` in the
        scene, and its indirect part.
    """

    vertices: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    faces: np.ndarray
    total: np.ndarray
    indirect: np.ndarray

    def __post_init__(self):
        for name in ("vertices", "normals", "albedo", "total", "indirect"):
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.float32))
        object.__setattr__(self, "faces", np.ascontiguousarray(self.faces, dtype=np.int32).reshape(-1, 3))
        n = self.vertices.shape[0]
        for name in ("vertices", "normals", "albedo"):
            if getattr(self, name).shape != (n, 3):
                raise GridFileError(f"wall {name} has shape {getattr(self, name).shape}, expected ({n}, 3)")
        if self.total.ndim != 3 or self.total.shape[1:] != (n, 3) or self.indirect.shape != self.total.shape:
            raise GridFileError(f"wall radiance shapes {self.total.shape}, {self.indirect.shape}, expected (L, {n}, 3)")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= n):
            raise GridFileError(f"wall faces index outside the {n} vertices")


@dataclass(frozen=True, eq=False)
class GridFile:
    """Everything a grid file holds.

    Attributes
    ----------
    grid : IlluminationGrid
    walls : WallSamples
    isovalues : ndarray, float32, shape (L,)
    scene_json : str
    bake_meta : dict
    volume_dims : tuple of 3 ints
        Volume sample counts (W, H, D) = x, y, z.
    volume_origin, volume_spacing : tuple of 3 floats
        World xyz.
    levels : LevelCubes or None
        The per-level ambient cubes of indirect light, when the file has them.
    error_per_level : ndarray, float64, shape (L,), or None
        The estimated viewer error around each level (NaN: no samples), when the file has it.
    error_overall : float or None
        The bake's overall estimated error, when the file has it.
    preview_version : int or None
        The version of a partial file of a running bake; None for a finished bake's file.
    scene_preset, solid : str
        The scene's preset and the object's side of the isovalue (``SceneSettings``).
    """

    grid: IlluminationGrid
    walls: WallSamples
    isovalues: np.ndarray
    scene_json: str
    bake_meta: dict
    volume_dims: tuple[int, int, int]
    volume_origin: tuple[float, float, float]
    volume_spacing: tuple[float, float, float]
    levels: LevelCubes | None = None
    error_per_level: np.ndarray | None = None
    error_overall: float | None = None
    preview_version: int | None = None
    scene_preset: str = "cornell"
    solid: str = "above"


def write_grid(
    path: str | os.PathLike,
    grid: IlluminationGrid,
    walls: WallSamples,
    meta: dict,
    *,
    isovalues=None,
    scene_json: str | None = None,
    volume: Volume | None = None,
    levels: LevelCubes | None = None,
) -> Path:
    """Write the grid file atomically (a temporary file in the same folder, then ``os.replace``).

    Parameters
    ----------
    path : path-like
    grid : IlluminationGrid
    walls : WallSamples
        ``L`` rows, one per isovalue.
    meta : dict
        Either everything: ``isovalues`` (L floats, ascending), ``scene`` (JSON str or dict),
        ``bake`` (dict or JSON str), ``volume_dims`` (W, H, D), ``volume_origin``,
        ``volume_spacing`` (xyz); or, when the keywords below are given, the bake metadata alone.
    isovalues : sequence of float, optional
    scene_json : str, optional
    volume : Volume, optional
        Together, the rest of the metadata (the volume gives its dims, origin and spacing).
    levels : LevelCubes, optional
        Written as the ``levels`` part; one level per isovalue.

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    GridFileError
        On missing metadata, inconsistent shapes, non-finite radiance, or a failed write.
    """
    path = Path(path)
    keywords = (isovalues, scene_json, volume)
    if any(k is not None for k in keywords):
        if any(k is None for k in keywords):
            raise GridFileError("isovalues, scene_json and volume go together")
        meta = {"bake": meta, "isovalues": isovalues, "scene": scene_json, "volume_dims": volume.shape_xyz,
                "volume_origin": volume.origin, "volume_spacing": volume.spacing}
    missing = {"isovalues", "scene", "bake", "volume_dims", "volume_origin", "volume_spacing"} - set(meta)
    if missing:
        raise GridFileError(f"grid file metadata lacks {sorted(missing)}")
    isovalues = np.asarray(meta["isovalues"], dtype=np.float64).ravel()
    n, m, rows = walls.vertices.shape[0], walls.faces.shape[0], walls.total.shape[0]
    if isovalues.size == 0 or n == 0 or m == 0:
        raise GridFileError(f"a grid file needs isovalues, wall vertices and faces; got {isovalues.size}, {n}, {m}")
    if rows != isovalues.size:
        raise GridFileError(f"walls have {rows} rows for {isovalues.size} isovalues")
    if n >= _EXACT_FLOAT32_INT:
        raise GridFileError(f"{n} wall vertices: indices would not be exact as float32")
    for name, a in (("grid total", grid.total), ("grid indirect", grid.indirect), ("walls total", walls.total), ("walls indirect", walls.indirect)):
        if not np.all(np.isfinite(a)):
            raise GridFileError(f"{name} holds non-finite values")

    spec = grid.spec
    w, h, d = spec.dims_xyz
    window = (np.array([0, 0], np.int32), np.array([w - 1, d * h - 1], np.int32))
    common = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, "displayWindow": window}
    grid_header = {
        **common,
        "illumgridVersion": VERSION,
        "gridDims": np.asarray(spec.dims_xyz, np.int32),
        "gridOrigin": np.asarray(spec.origin, np.float32),
        "gridSpacing": np.asarray(spec.spacing, np.float32),
        "volumeDims": np.asarray(meta["volume_dims"], np.int32).reshape(3),
        "volumeOrigin": np.asarray(meta["volume_origin"], np.float32).reshape(3),
        "volumeSpacing": np.asarray(meta["volume_spacing"], np.float32).reshape(3),
        "isovalues": [float(c) for c in isovalues],
        "scene": meta["scene"] if isinstance(meta["scene"], str) else json.dumps(meta["scene"]),
        "bake": meta["bake"] if isinstance(meta["bake"], str) else json.dumps(meta["bake"]),
        **_estimate_header(meta["bake"], isovalues.size),
        **_scene_header(meta["scene"]),
    }
    grid_channels = {}
    for q, array in (("total", grid.total), ("indirect", grid.indirect)):
        stacked = np.clip(array, -HALF_MAX, HALF_MAX).astype(np.float16).reshape(d * h, w, 4)
        for ci, c in enumerate("RGBA"):
            grid_channels[f"{q}.{c}"] = np.ascontiguousarray(stacked[..., ci])
    walls_header = {
        **common,
        "wallVertices": walls.vertices.ravel().tolist(),
        "wallNormals": walls.normals.ravel().tolist(),
        "wallAlbedo": walls.albedo.ravel().tolist(),
        "wallFaces": walls.faces.astype(np.float32).ravel().tolist(),
    }
    wall_channels = {
        f"{q}.{c}": np.ascontiguousarray(array[..., ci])
        for q, array in (("total", walls.total), ("indirect", walls.indirect))
        for ci, c in enumerate("RGB")
    }
    parts = [OpenEXR.Part(grid_header, grid_channels, "grid"), OpenEXR.Part(walls_header, wall_channels, "walls")]
    if levels is not None:
        parts.append(_levels_part(levels, isovalues, common))
    exr = OpenEXR.File(parts)

    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        write_atomic(path, lambda tmp: exr.write(str(tmp)))
    except Exception as err:
        raise GridFileError(f"could not write {path}: {err}") from err
    return path


def read_grid(path: str | os.PathLike) -> GridFile:
    """Read and check a grid file written by ``write_grid``.

    Raises
    ------
    GridFileError
        If the file is missing, not OpenEXR, truncated or corrupt, or not an illumgrid file.
    """
    path = Path(path)
    if not path.is_file():
        raise GridFileError(f"no grid file at {path}")
    try:
        exr = OpenEXR.File(str(path), separate_channels=True)
        parts = {p.name(): p for p in exr.parts}
    except Exception as err:  # the bindings raise RuntimeError for any unreadable file
        raise GridFileError(f"{path} is not a readable OpenEXR file: {err}") from err
    if set(parts) - {"levels"} != {"grid", "walls"}:
        raise GridFileError(f"{path} has parts {sorted(parts)}, expected 'grid' and 'walls' (and 'levels')")
    gh, wh = parts["grid"].header, parts["walls"].header
    if gh.get("illumgridVersion") != VERSION:
        raise GridFileError(f"{path}: illumgridVersion {gh.get('illumgridVersion')!r}, expected {VERSION}")

    dims = _vec(gh, "gridDims", np.int32, path)
    w, h, d = (int(v) for v in dims)
    spec = GridSpec((w, h, d), tuple(_vec(gh, "gridOrigin", np.float32, path)), tuple(_vec(gh, "gridSpacing", np.float32, path)))
    grid_px = _channels(parts["grid"], GRID_CHANNELS, np.float16, (d * h, w), path)
    arrays = {
        q: np.stack([grid_px[f"{q}.{c}"] for c in "RGBA"], axis=-1).astype(np.float32).reshape(d, h, w, 4)
        for q in ("total", "indirect")
    }
    grid = IlluminationGrid(arrays["total"], arrays["indirect"], spec)

    isovalues = np.asarray(_list(gh, "isovalues", path), dtype=np.float32)
    vertices = np.asarray(_list(wh, "wallVertices", path), np.float32).reshape(-1, 3)
    n = vertices.shape[0]
    wall_px = _channels(parts["walls"], WALL_CHANNELS, np.float32, (isovalues.size, n), path)
    faces = np.asarray(_list(wh, "wallFaces", path), np.float64)
    if faces.size % 3 or np.any(faces != np.round(faces)):
        raise GridFileError(f"{path}: wallFaces is not a list of vertex index triples")
    try:
        walls = WallSamples(
            vertices=vertices,
            normals=np.asarray(_list(wh, "wallNormals", path), np.float32).reshape(n, 3),
            albedo=np.asarray(_list(wh, "wallAlbedo", path), np.float32).reshape(n, 3),
            faces=faces.astype(np.int32).reshape(-1, 3),
            total=np.stack([wall_px[f"total.{c}"] for c in "RGB"], axis=-1),
            indirect=np.stack([wall_px[f"indirect.{c}"] for c in "RGB"], axis=-1),
        )
    except ValueError as err:
        raise GridFileError(f"{path}: inconsistent wall attributes: {err}") from err

    scene_json = _string(gh, "scene", path)
    try:
        json.loads(scene_json)
        bake_meta = json.loads(_string(gh, "bake", path))
    except json.JSONDecodeError as err:
        raise GridFileError(f"{path}: scene or bake attribute is not JSON: {err}") from err
    per_level, overall = gh.get("errorEstimate"), gh.get("errorEstimateOverall")
    if per_level is not None and (not isinstance(per_level, list) or len(per_level) != isovalues.size):
        raise GridFileError(f"{path}: errorEstimate is not a list of {isovalues.size} figures")
    version = gh.get("previewVersion")
    scene_header = {k: gh[k] for k in _SCENE_DEFAULTS if isinstance(gh.get(k), str)}
    return GridFile(
        scene_preset=scene_header.get("scenePreset", _SCENE_DEFAULTS["scenePreset"]),
        solid=scene_header.get("solid", _SCENE_DEFAULTS["solid"]),
        error_per_level=None if per_level is None else np.where(np.asarray(per_level) < 0, np.nan, per_level),
        error_overall=None if overall is None or overall < 0 else float(overall),
        preview_version=None if version is None else int(version),
        grid=grid,
        walls=walls,
        isovalues=isovalues,
        scene_json=scene_json,
        bake_meta=bake_meta,
        volume_dims=tuple(int(v) for v in _vec(gh, "volumeDims", np.int32, path)),
        volume_origin=tuple(float(v) for v in _vec(gh, "volumeOrigin", np.float32, path)),
        volume_spacing=tuple(float(v) for v in _vec(gh, "volumeSpacing", np.float32, path)),
        levels=_read_levels(parts["levels"], isovalues, path) if "levels" in parts else None,
    )


_SCENE_DEFAULTS = {"scenePreset": "cornell", "solid": "above"}


def _scene_header(scene) -> dict:
    """The header attributes naming the scene's preset and solid side (its settings' values; the
    defaults for a scene without them, or one that is not JSON, which `read_grid` refuses)."""
    try:
        scene = json.loads(scene) if isinstance(scene, str) else scene
    except json.JSONDecodeError:
        scene = {}
    settings = (scene.get("settings") if isinstance(scene, dict) else None) or {}
    return {"scenePreset": str(settings.get("preset", _SCENE_DEFAULTS["scenePreset"])),
            "solid": str(settings.get("solid", _SCENE_DEFAULTS["solid"]))}


def _estimate_header(bake, levels: int) -> dict:
    """The header attributes of the bake metadata's error estimate and preview version (none
    where it has neither)."""
    bake = json.loads(bake) if isinstance(bake, str) else bake
    out = {}
    est = bake.get("error_estimate") if isinstance(bake, dict) else None
    if est:
        per_level = [-1.0 if x is None or not np.isfinite(x) else float(x) for x in est["per_level"]]
        if len(per_level) != levels:
            raise GridFileError(f"the error estimate has {len(per_level)} levels, the file {levels}")
        overall = est.get("overall")
        out = {"errorEstimate": per_level,
               "errorEstimateOverall": float(overall) if overall is not None and np.isfinite(overall) else -1.0}
    if isinstance(bake, dict) and bake.get("preview_version"):
        out["previewVersion"] = int(bake["preview_version"])
    return out


def _levels_part(levels: LevelCubes, isovalues: np.ndarray, common: dict):
    """The ``levels`` part of a file with these isovalues."""
    if levels.isovalues.size != isovalues.size or not np.allclose(levels.isovalues, isovalues, rtol=1e-6, atol=0):
        raise GridFileError(f"level cubes are for {levels.isovalues.size} isovalues, the file has {isovalues.size}")
    if not np.all(np.isfinite(levels.values)):
        raise GridFileError("level cubes hold non-finite values")
    w, h, d = levels.spec.dims_xyz
    stacked = np.clip(levels.values, -HALF_MAX, HALF_MAX).astype(np.float16).reshape(-1, w, 18)
    header = {
        **common,
        "levelDims": np.asarray(levels.spec.dims_xyz, np.int32),
        "levelOrigin": np.asarray(levels.spec.origin, np.float32),
        "levelSpacing": np.asarray(levels.spec.spacing, np.float32),
        "levelSamples": [float(n) for n in levels.samples],
    }
    channels = {name: np.ascontiguousarray(stacked[..., i]) for i, name in enumerate(LEVEL_CHANNELS)}
    return OpenEXR.Part(header, channels, "levels")


def _read_levels(part, isovalues: np.ndarray, path) -> LevelCubes:
    h = part.header
    w, hh, d = (int(v) for v in _vec(h, "levelDims", np.int32, path))
    spec = GridSpec((w, hh, d), tuple(_vec(h, "levelOrigin", np.float32, path)),
                    tuple(_vec(h, "levelSpacing", np.float32, path)))
    samples = np.asarray(_list(h, "levelSamples", path), np.float64)
    if samples.size != isovalues.size:
        raise GridFileError(f"{path}: levelSamples has {samples.size} counts for {isovalues.size} isovalues")
    px = _channels(part, LEVEL_CHANNELS, np.float16, (isovalues.size * d * hh, w), path)
    values = np.stack([px[name] for name in LEVEL_CHANNELS], axis=-1).astype(np.float32)
    return LevelCubes(values=values.reshape(isovalues.size, d, hh, w, 6, 3), spec=spec,
                      isovalues=isovalues, samples=samples.astype(np.int64))


def _vec(header: dict, name: str, dtype, path) -> np.ndarray:
    v = header.get(name)
    if not isinstance(v, np.ndarray) or v.shape != (3,) or v.dtype != dtype:
        raise GridFileError(f"{path}: attribute {name} missing or not a 3-vector of {np.dtype(dtype).name}")
    return v


def _list(header: dict, name: str, path) -> list:
    v = header.get(name)
    if not isinstance(v, list) or not v:
        raise GridFileError(f"{path}: attribute {name} missing or not a float list")
    return v


def _string(header: dict, name: str, path) -> str:
    v = header.get(name)
    if not isinstance(v, str):
        raise GridFileError(f"{path}: attribute {name} missing or not a string")
    return v


def _channels(part, names, dtype, shape, path) -> dict[str, np.ndarray]:
    """The part's pixels by channel name, checked for presence, type and size."""
    got = {name: ch.pixels for name, ch in part.channels.items()}
    if set(got) != set(names):
        raise GridFileError(f"{path}: part {part.name()} has channels {sorted(got)}, expected {sorted(names)} (truncated?)")
    for name, px in got.items():
        if px is None or px.dtype != dtype or px.shape != shape:
            got_desc = None if px is None else (px.dtype, px.shape)
            raise GridFileError(f"{path}: channel {part.name()}/{name} is {got_desc}, expected {np.dtype(dtype)} {shape}")
    return got
