"""The volume as the viewer downloads it: in 8 or 16 bits, exact where the samples allow.

A job's normalised volume is float32 (worker/formats). For the page that is twice to four times
the bytes it needs: a CT's int16 or a microscope's uint8 samples come back exactly from 16 or 8
bits, and a float volume quantised to 16 bits moves a vertex by at most 1/131070 of the value
range along its edge. `encode_volume` writes the stored samples ``q`` (C-order (z, y, x), the
shape of the normalised volume) with the map back to values::

    value = offset + scale * q

Encodings (the ``encoding`` query of ``GET /jobs/{id}/volume``):

- ``f32``: the normalised float32 volume itself (no file written here).
- ``u16``: exact (``scale`` 1, ``offset`` the minimum) when every sample is a whole number and the
  range spans at most 65535; else quantised, ``scale = (max - min) / 65535``.
- ``u8``: the same in 8 bits (255 steps).
- ``auto``: ``u8`` where it is exact, else ``u16``.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from illumgrid.worker.files import write_atomic

ENCODINGS = ("f32", "u16", "u8", "auto")
"""Values of the ``encoding`` query."""

_STEPS = {"u8": 255, "u16": 65535}
_DTYPES = {"u8": np.uint8, "u16": np.uint16}
_SLAB = 1 << 22  # samples per chunk: a few MB of float64 scratch whatever the volume's size


@dataclass(frozen=True)
class Encoded:
    """An encoded volume file and the map from its stored samples to values."""

    path: Path
    encoding: str
    scale: float
    offset: float
    exact: bool


def _planes_per_chunk(shape: tuple[int, ...]) -> int:
    return max(1, _SLAB // max(1, shape[1] * shape[2]))


def _scan(values: np.ndarray) -> tuple[float, float, bool]:
    """(min, max, every sample a whole number) of a (D, H, W) array, chunk by chunk."""
    lo, hi, whole = np.inf, -np.inf, True
    step = _planes_per_chunk(values.shape)
    for k in range(0, values.shape[0], step):
        c = np.asarray(values[k:k + step], dtype=np.float64)
        lo, hi = min(lo, float(c.min())), max(hi, float(c.max()))
        whole = whole and bool(np.all(c == np.round(c)))
    return lo, hi, whole


def choose_encoding(lo: float, hi: float, whole: bool, asked: str) -> tuple[str, float, float, bool]:
    """(encoding, scale, offset, exact) of the stored samples for a volume of range [lo, hi].

    Parameters
    ----------
    lo, hi : the smallest and largest sample (value units)
    whole : whether every sample is a whole number
    asked : ``u16``, ``u8`` or ``auto``
    """
    if asked == "auto":
        asked = "u8" if whole and hi - lo <= _STEPS["u8"] else "u16"
    steps = _STEPS[asked]
    if whole and hi - lo <= steps:
        return asked, 1.0, lo, True
    return asked, (hi - lo) / steps or 1.0, lo, False


def encode_volume(npy: Path, folder: Path, asked: str) -> Encoded:
    """The volume of `npy` (float32 (D, H, W)) in 8 or 16 bits, written once into `folder`.

    The file is ``volume.<encoding>.npy`` beside ``volume.<encoding>.json`` (its scale, offset and
    exactness), both written atomically on first request and reused after. Their names carry
    `npy`'s modification time, so a volume rewritten from its copy is encoded afresh (the old
    files go with the job's folder).

    Parameters
    ----------
    npy : the normalised volume's .npy file
    folder : where the encoded file goes (the job's folder)
    asked : ``u16``, ``u8`` or ``auto``

    Returns
    -------
    Encoded
    """
    stamp = f"{npy.stat().st_mtime_ns:x}"
    meta_path = folder / f"volume.{asked}.{stamp}.json"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        return Encoded(path=Path(meta["path"]), encoding=meta["encoding"], scale=meta["scale"],
                       offset=meta["offset"], exact=meta["exact"])
    values = np.load(npy, mmap_mode="r")
    encoding, scale, offset, exact = choose_encoding(*_scan(values), asked)
    path = folder / f"volume.{encoding}.{stamp}.npy"
    steps = _STEPS[encoding]

    def write(tmp: Path) -> None:
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=_DTYPES[encoding], shape=values.shape)
        step = _planes_per_chunk(values.shape)
        for k in range(0, values.shape[0], step):
            c = (np.asarray(values[k:k + step], dtype=np.float64) - offset) / scale
            out[k:k + step] = np.clip(np.rint(c), 0, steps)
        out.flush()
        del out

    if not path.exists():
        write_atomic(path, write)
    result = Encoded(path=path, encoding=encoding, scale=scale, offset=offset, exact=exact)
    write_atomic(meta_path, lambda tmp: tmp.write_text(json.dumps({**asdict(result), "path": str(path)})))
    return result


# The headers `volume_headers` sends, as GET /jobs/{id}/volume declares them in its OpenAPI answer.
VOLUME_HEADERS = {
    "x-volume-spacing": "the volume's spacing x,y,z, world units",
    "x-volume-origin": "world x,y,z of its first sample",
    "x-volume-shape-zyx": "sample counts z,y,x (C order, the .npy's shape)",
    "x-volume-encoding": "f32, u16 or u8: the samples sent",
    "x-volume-scale": "u16 / u8 only: value = offset + scale * sample",
    "x-volume-offset": "u16 / u8 only: value = offset + scale * sample",
    "x-volume-exact": "u16 / u8 only: 1 where every value is represented exactly, else 0",
}


def volume_headers(shape_zyx, spacing, origin, encoded: Encoded | None = None) -> dict[str, str]:
    """The ``x-volume-*`` headers of ``GET /jobs/{id}/volume``: what the page reads beside the .npy.

    A published folder's manifest (cli/publish.py) carries the same dict, since a static host
    sends no headers of its own.

    Parameters
    ----------
    shape_zyx : the volume's sample counts, C order (z, y, x)
    spacing, origin : world units, xyz
    encoded : the 8- or 16-bit file sent, or None for the float32 volume

    Returns
    -------
    dict of str to str
    """
    headers = {"x-volume-spacing": ",".join(map(repr, spacing)),
               "x-volume-origin": ",".join(map(repr, origin)),
               "x-volume-shape-zyx": ",".join(map(str, shape_zyx)), "x-volume-encoding": "f32"}
    if encoded is not None:
        headers.update({"x-volume-encoding": encoded.encoding, "x-volume-scale": repr(encoded.scale),
                        "x-volume-offset": repr(encoded.offset), "x-volume-exact": "1" if encoded.exact else "0"})
    return headers
