"""OME-Zarr (NGFF 0.4 on Zarr v2, 0.5 on Zarr v3): one level of an image's multiscale pyramid.

Placement: the level's `scale` and `translation` (its dataset's coordinateTransformations, then
the multiscale's own) map array index (z, y, x) to world (x, y, z) = translation + index * scale,
without flips or reordering; the spacing is in the x axis's unit (micrometres mostly; another
unit on y or z is converted to it), the origin is the world position of sample [0, 0, 0].

The level is the one asked for (0 = finest), or by default the finest whose declared size fits
the voxel and byte limits. Axes other than x, y and z (time, channel) must have length 1.
Every stored chunk of that level is read through the `Bundle`'s byte budget and checked against
its codec before zarr decodes it: blosc and zstd headers must declare no more than the chunk's
size, gzip and zlib data is inflated in bounded steps no further than it, and other codecs,
filters and sharding are refused; so a chunk that would inflate past its size never is.
"""
from __future__ import annotations

import json
from pathlib import PurePosixPath

import numpy as np

from illumgrid.worker.formats.bundles import Bundle, Member
from illumgrid.worker.formats.checks import (
    LENGTH_UNITS_M,
    Limits,
    VolumeFormatError,
    VolumeShapeError,
    VolumeSpacingError,
    VolumeTooLargeError,
    check_declared,
    check_inflates_within,
)

_METADATA = (".zattrs", ".zgroup", ".zarray", "zarr.json")
_MAX_METADATA_BYTES = 1 << 20


def read_omezarr(bundle: Bundle, name: str, limits: Limits, level: int | None = None):
    """One level of the bundle's OME-Zarr image as (values_zyx, spacing_xyz, origin_xyz).

    Parameters
    ----------
    level : int, optional
        Multiscale level, 0 the finest; by default the finest that fits ``limits``.

    Raises
    ------
    VolumeFormatError, VolumeShapeError, VolumeSpacingError, VolumeTooLargeError
    """
    files = {m.name: m for m in bundle.members}
    root, multiscale = _multiscale(bundle, files, name)
    datasets = multiscale.get("datasets")
    if not isinstance(datasets, list) or not datasets:
        raise VolumeFormatError(f"{name}: the OME-Zarr multiscale lists no datasets")
    levels = [_array_meta(bundle, files, root, d, name) for d in datasets]
    axes = _axes(multiscale, len(levels[0]["shape"]), name)
    index = _choose_level(levels, axes, level, limits, name)
    meta = levels[index]
    for a, ax in enumerate(axes):
        if ax["name"] not in ("x", "y", "z") and meta["shape"][a] != 1:
            raise VolumeShapeError(
                f"{name}: axis {ax['name']!r} has {meta['shape'][a]} entries at level {index}; "
                "a volume has one channel at one time point")
    values = _read_level(bundle, files, root, meta, name)
    order = [next(a for a, ax in enumerate(axes) if ax["name"] == n) for n in "zyx"]
    rest = [a for a in range(len(axes)) if a not in order]
    values = np.transpose(values, order + rest).reshape([meta["shape"][a] for a in order])
    scale, translation = _transform(multiscale, datasets[index], len(axes), name)
    units = [axes[a].get("unit") for a in order[::-1]]  # x, y, z
    factor = [LENGTH_UNITS_M[u] / LENGTH_UNITS_M[units[0]]
              if u in LENGTH_UNITS_M and units[0] in LENGTH_UNITS_M else 1.0 for u in units]
    spacing = tuple(float(scale[a]) * f for a, f in zip(order[::-1], factor))
    origin = tuple(float(translation[a]) * f for a, f in zip(order[::-1], factor))
    return values, spacing, origin


# ---------------------------------------------------------------------------------------------
# Metadata
# ---------------------------------------------------------------------------------------------
def _json(bundle: Bundle, member: Member, name: str) -> dict:
    try:
        doc = json.loads(bundle.read(member, max_bytes=_MAX_METADATA_BYTES))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise VolumeFormatError(f"{name}: {member.name} is not JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise VolumeFormatError(f"{name}: {member.name} is not a JSON object")
    return doc


def _multiscale(bundle: Bundle, files: dict[str, Member], name: str) -> tuple[str, dict]:
    """The image group's folder inside the bundle ('' or 'x.zarr/') and its first multiscale."""
    candidates = sorted((m for m in files.values() if m.base in (".zattrs", "zarr.json")),
                        key=lambda m: (m.name.count("/"), m.name))
    for m in candidates[:16]:
        doc = _json(bundle, m, name)
        attrs = doc.get("attributes", {}) if m.base == "zarr.json" else doc
        attrs = attrs.get("ome", attrs) if isinstance(attrs, dict) else {}
        found = attrs.get("multiscales") if isinstance(attrs, dict) else None
        if isinstance(found, list) and found and isinstance(found[0], dict):
            parent = str(PurePosixPath(m.name).parent)
            return ("" if parent == "." else parent + "/"), found[0]
    raise VolumeFormatError(f"{name}: a Zarr hierarchy without OME 'multiscales' metadata "
                            "(an OME-Zarr image's .zattrs or zarr.json says how its levels are placed)")


def _array_meta(bundle: Bundle, files, root: str, dataset, name: str) -> dict:
    """A level's array metadata: path, zarr format, shape, dtype, chunk shape, codec."""
    path = dataset.get("path") if isinstance(dataset, dict) else None
    if not isinstance(path, str) or not path or ".." in PurePosixPath(path).parts:
        raise VolumeFormatError(f"{name}: an OME-Zarr dataset without a valid 'path': {dataset!r}"[:300])
    path = path.strip("/")
    v2, v3 = files.get(f"{root}{path}/.zarray"), files.get(f"{root}{path}/zarr.json")
    if v2 is None and v3 is None:
        raise VolumeFormatError(f"{name}: the level {path!r} has no array metadata (.zarray or zarr.json)")
    doc = _json(bundle, v2 or v3, name)
    try:
        if v2 is not None:
            if doc.get("filters"):
                raise VolumeFormatError(f"{name}: level {path!r} uses Zarr filters {doc['filters']!r}; not read here")
            meta = dict(format=2, shape=doc["shape"], dtype=np.dtype(doc["dtype"]), chunks=doc["chunks"],
                        codec=_v2_codec(doc.get("compressor"), path, name), crc=False)
        else:
            chunks = doc["chunk_grid"]["configuration"]["chunk_shape"]
            codec, crc = _v3_codec(doc.get("codecs", []), path, name)
            meta = dict(format=3, shape=doc["shape"], dtype=np.dtype(doc["data_type"]), chunks=chunks,
                        codec=codec, crc=crc)
        meta["shape"] = [int(n) for n in meta["shape"]]
        meta["chunks"] = [int(n) for n in meta["chunks"]]
    except VolumeFormatError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise VolumeFormatError(f"{name}: level {path!r} has unreadable array metadata: "
                                f"{type(exc).__name__}: {exc}") from exc
    if len(meta["chunks"]) != len(meta["shape"]) or min(meta["chunks"], default=0) < 1:
        raise VolumeFormatError(f"{name}: level {path!r}: chunks {meta['chunks']} do not fit shape {meta['shape']}")
    meta["path"] = path
    return meta


_COMPRESSORS = ("blosc", "zstd", "gzip", "zlib")


def _v2_codec(compressor, path: str, name: str) -> str | None:
    if compressor is None:
        return None
    codec = compressor.get("id") if isinstance(compressor, dict) else None
    if codec not in _COMPRESSORS:
        raise VolumeFormatError(f"{name}: level {path!r} is compressed with {codec!r}; "
                                f"expected one of {', '.join(_COMPRESSORS)}")
    return codec


def _v3_codec(codecs, path: str, name: str) -> tuple[str | None, bool]:
    names = [c.get("name") if isinstance(c, dict) else c for c in codecs]
    if "sharding_indexed" in names:
        raise VolumeFormatError(f"{name}: level {path!r} is sharded; sharded OME-Zarr is not read here")
    crc = bool(names) and names[-1] == "crc32c"
    body = [n for n in (names[:-1] if crc else names) if n not in ("bytes", "transpose")]
    if len(body) > 1 or (body and body[0] not in _COMPRESSORS):
        raise VolumeFormatError(f"{name}: level {path!r} uses codecs {names}; expected bytes and at "
                                f"most one of {', '.join(_COMPRESSORS)}")
    return (body[0] if body else None), crc


def _axes(multiscale: dict, ndim: int, name: str) -> list[dict]:
    axes = multiscale.get("axes")
    if axes is None:  # before NGFF 0.3: always (t, c, z, y, x), the last ndim of them
        axes = ["t", "c", "z", "y", "x"][-ndim:]
    axes = [{"name": a} if isinstance(a, str) else a for a in axes]
    names = [a.get("name") if isinstance(a, dict) else None for a in axes]
    if len(axes) != ndim or sorted(n for n in names if n in ("x", "y", "z")) != ["x", "y", "z"]:
        raise VolumeShapeError(f"{name}: OME-Zarr axes {names} for a {ndim}-D array; expected x, y "
                               "and z (and optionally t and c of length 1)")
    return axes


def _choose_level(levels, axes, level: int | None, limits: Limits, name: str) -> int:
    def check(i: int) -> None:
        shape = levels[i]["shape"]
        xyz = [shape[next(a for a, ax in enumerate(axes) if ax["name"] == n)] for n in "xyz"]
        check_declared(xyz, levels[i]["dtype"], f"{name} (level {i})", limits)
        if int(np.prod(shape)) != int(np.prod(xyz)):
            raise VolumeShapeError(f"{name}: level {i} of shape {shape} (axes "
                                   f"{[a['name'] for a in axes]}) holds several channels or time points")

    if level is not None:
        if not 0 <= level < len(levels):
            raise VolumeFormatError(f"{name}: no level {level}; the multiscale has levels 0 to {len(levels) - 1}")
        check(level)
        return level
    for i in range(len(levels)):
        try:
            check(i)
            return i
        except VolumeTooLargeError:
            continue
    shapes = "; ".join(f"{i}: {lv['shape']}" for i, lv in enumerate(levels))
    raise VolumeTooLargeError(f"{name}: every level is over the limit of {limits.max_voxels} voxels "
                              f"or {limits.max_bytes} bytes (levels {shapes})")


def _transform(multiscale: dict, dataset: dict, ndim: int, name: str):
    """Scale and translation (array axis order) of a level: its own, then the multiscale's."""
    scale, translation = np.ones(ndim), np.zeros(ndim)
    for transforms in (dataset.get("coordinateTransformations"), multiscale.get("coordinateTransformations")):
        s, t = np.ones(ndim), np.zeros(ndim)
        for tr in transforms or []:
            kind = tr.get("type") if isinstance(tr, dict) else None
            if kind == "identity":
                continue
            if kind not in ("scale", "translation") or kind not in tr:
                raise VolumeFormatError(f"{name}: unsupported OME-Zarr coordinate transformation {tr!r}"[:300])
            try:
                v = np.asarray(tr[kind], np.float64)
            except (TypeError, ValueError):
                v = np.zeros(0)
            if v.shape != (ndim,) or not np.all(np.isfinite(v)):
                raise VolumeSpacingError(f"{name}: OME-Zarr {kind} {tr[kind]!r} needs {ndim} finite numbers"[:300])
            if kind == "scale":
                s = s * v
            else:
                t = t + v
        scale, translation = scale * s, translation * s + t
    return scale, translation


# ---------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------
def _read_level(bundle: Bundle, files, root: str, meta: dict, name: str) -> np.ndarray:
    """The level's samples: its chunks read and checked, then decoded by zarr from memory."""
    import zarr
    from zarr.core.buffer import cpu
    from zarr.storage import MemoryStore

    prefix = f"{root}{meta['path']}/"
    expected = int(np.prod(meta["chunks"])) * meta["dtype"].itemsize
    store = {}
    bundle.reserve([m for key, m in files.items() if key.startswith(prefix)], f"the files of level {meta['path']!r}")
    for key, m in files.items():
        if not key.startswith(prefix):
            continue
        rel = key[len(prefix):]
        data = bundle.read(m)
        if m.base not in _METADATA:
            _check_chunk(data[:-4] if meta["crc"] else data, meta["codec"], expected, f"{name}: {key}")
        elif "/" in rel:
            continue  # metadata of a nested group
        store[f"{meta['path']}/{rel}"] = cpu.Buffer.from_bytes(data)
    try:
        array = zarr.open_array(store=MemoryStore(store, read_only=True), path=meta["path"], mode="r",
                                zarr_format=meta["format"])
        return np.asarray(array[...])
    except (MemoryError, VolumeTooLargeError):
        raise
    except Exception as exc:  # zarr and its codecs raise many types on corrupt chunks
        raise VolumeFormatError(f"{name}: unreadable OME-Zarr level {meta['path']!r}: "
                                f"{type(exc).__name__}: {exc}") from exc


def _check_chunk(data: bytes, codec: str | None, expected: int, what: str) -> None:
    """Refuse a stored chunk that would decode to more than `expected` bytes."""
    if codec in ("gzip", "zlib"):
        check_inflates_within(data, expected, what, "chunk")
        return
    if codec == "blosc":
        declared = int.from_bytes(data[4:8], "little") if len(data) >= 16 else None
    elif codec == "zstd":
        declared = _zstd_content_size(data)
    else:
        declared = len(data)
    if declared is None:
        raise VolumeFormatError(f"{what}: a {codec} chunk that does not declare its decoded size")
    if declared > expected:
        raise VolumeTooLargeError(f"{what}: a {codec or 'raw'} chunk of {declared} bytes, over the "
                                  f"{expected} bytes of a chunk; refused before decoding it")


def _zstd_content_size(data: bytes) -> int | None:
    """The decoded size a zstd frame header declares, or None (absent or not zstd)."""
    if len(data) < 6 or data[:4] != b"\x28\xb5\x2f\xfd":
        return None
    descriptor = data[4]
    single_segment = (descriptor >> 5) & 1
    size = (single_segment, 2, 4, 8)[descriptor >> 6]
    at = 5 + (0 if single_segment else 1) + (0, 1, 2, 4)[descriptor & 3]
    if size == 0 or len(data) < at + size:
        return None
    value = int.from_bytes(data[at:at + size], "little")
    return value + 256 if size == 2 else value
