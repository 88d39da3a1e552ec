"""One realistic sample per input format, each written by its own library and read back through
our readers: times, sizes, and whether the shape, spacing and origin came back.

    .venv/bin/python benchmarks/formats.py            # write, read, print the table
    .venv/bin/python benchmarks/formats.py --bake     # ... and bake each through the CLI

The samples (`tests/kit/samples.py` writes them):
- DICOM: a 120-slice slab of the CT demo (512 x 512 at 0.7 mm, 0.8 mm slices, int16 stored,
  RescaleSlope 1, RescaleIntercept -1024), one file per slice as a standard axial series, as a
  folder and zipped (what an upload sends).
- OME-TIFF: a uint16 confocal-like stack, 1024 x 1024 x 64 (the neuron demo resampled, its
  membrane bright over a dim background with noise), 0.15 x 0.15 x 2.3 µm, uncompressed.
- OME-Zarr: the same stack as a 3-level pyramid (blosc-zstd chunks of 64^3), as a folder and
  zipped; the finest level read, and the coarsest.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from illumgrid.worker.demos import make_demo  # noqa: E402
from tests.kit.samples import write_dicom_series, write_ome_tiff, write_ome_zarr  # noqa: E402
from illumgrid.worker.formats import read_volume  # noqa: E402
from illumgrid.worker.volume import Volume  # noqa: E402

CT_SLICES = 120
STACK_SHAPE_ZYX = (64, 1024, 1024)
# What --bake asks for: a bake of about a minute on 2 cores at these sizes.
BAKE_SETTINGS = {"isovalues": {"method": "uniform", "count": 4}, "transport": {"samples": 4},
                 "grid": {"resolution": 32}, "wall_resolution": 8, "wall_samples": 64}


def ct_slab(slices: int = CT_SLICES) -> Volume:
    """`slices` axial slices from the middle of the 512 x 512 x 600 CT demo (HU, RAS+ mm)."""
    ct = make_demo("ct")
    k0 = (ct.values.shape[0] - slices) // 2
    origin = (ct.origin[0], ct.origin[1], ct.origin[2] + k0 * ct.spacing[2])
    return Volume(ct.values[k0:k0 + slices], ct.spacing, origin)


def confocal_stack(shape_zyx=STACK_SHAPE_ZYX, seed: int = 0) -> Volume:
    """The neuron demo (signed distance to the membrane, µm) resampled to `shape_zyx` and turned
    into uint16 photon counts: a bright membrane (a 0.5 µm sigmoid) over a dim background, with
    shot-like noise."""
    from scipy.ndimage import map_coordinates

    neuron = make_demo("neuron", 128)
    n = neuron.values.shape[0]
    axes = [np.linspace(0, n - 1, m, dtype=np.float32) for m in shape_zyx]
    rng = np.random.default_rng(seed)
    out = np.empty(shape_zyx, np.float32)
    yy, xx = np.meshgrid(axes[1], axes[2], indexing="ij")
    for k, z in enumerate(axes[0]):  # slice by slice: a full coordinate grid would be ~1 GB
        d = map_coordinates(neuron.values, [np.full_like(yy, z), yy, xx], order=1)
        counts = 120 + 2400 / (1 + np.exp(-d / 0.5))
        out[k] = np.clip(np.rint(counts + rng.normal(0, 1, counts.shape) * np.sqrt(counts)), 0, 65535)
    extent = np.asarray(neuron.spacing[::-1]) * (n - 1)
    spacing_zyx = extent / (np.asarray(shape_zyx) - 1)
    return Volume(out, tuple(spacing_zyx[::-1]), (0.0, 0.0, 0.0))


def size_of(path: Path) -> tuple[int, int]:
    """(bytes, files) of a file or a folder."""
    files = [path] if path.is_file() else [f for f in path.rglob("*") if f.is_file()]
    return sum(f.stat().st_size for f in files), len(files)


def zipped(folder: Path) -> Path:
    """The folder in a .zip (stored, as `illumgrid submit` sends it)."""
    import zipfile

    out = folder.with_name(folder.name + ".zip")
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
        for f in sorted(folder.rglob("*")):
            if f.is_file():
                z.write(f, (Path(folder.name) / f.relative_to(folder)).as_posix())
    return out


def timed_read(path: Path, **kw) -> tuple[Volume, float]:
    t0 = time.perf_counter()
    vol = read_volume(path, **kw)
    return vol, time.perf_counter() - t0


def bake_cli(path: Path, out: Path, settings: Path) -> float:
    from illumgrid.cli.main import main as cli

    t0 = time.perf_counter()
    if cli(["bake", str(path), "-o", str(out), "--settings", str(settings)]) != 0:
        raise SystemExit(f"the CLI's bake of {path} failed")
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bake", action="store_true", help="also bake each sample through the CLI")
    ap.add_argument("--dir", type=Path, help="write the samples here and keep them (default: a temporary folder)")
    a = ap.parse_args(argv)
    work = a.dir or Path(tempfile.mkdtemp(prefix="illumgrid-formats-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"load average {os.getloadavg()[0]:.1f} at the start, {os.cpu_count()} cores; samples in {work}")
    try:
        t0 = time.perf_counter()
        ct, stack = ct_slab(), confocal_stack()
        print(f"made the CT slab and the confocal stack in {time.perf_counter() - t0:.1f} s")
        samples = []  # (name, path, expected volume, read options, seconds to write)
        t0 = time.perf_counter()
        folder = write_dicom_series(ct, work / "ct")
        samples.append(("DICOM folder", folder, ct, {}, time.perf_counter() - t0))
        samples.append(("DICOM .zip", zipped(folder), ct, {}, None))
        t0 = time.perf_counter()
        tif = write_ome_tiff(stack, work / "stack.ome.tif")
        samples.append(("OME-TIFF", tif, stack, {}, time.perf_counter() - t0))
        t0 = time.perf_counter()
        zarr_dir = write_ome_zarr(stack, work / "stack.zarr", levels=3)
        samples.append(("OME-Zarr level 0", zarr_dir, stack, {}, time.perf_counter() - t0))
        samples.append(("OME-Zarr .zip", zipped(zarr_dir), stack, {}, None))
        coarse = Volume(np.zeros((16, 256, 256), np.float32), tuple(s * 4 for s in stack.spacing),
                        tuple(1.5 * s for s in stack.spacing))  # what level 2 must be placed as
        samples.append(("OME-Zarr level 2", zarr_dir, coarse, {"level": 2}, None))

        print(f"\n| sample | files | MB on disk | write s | read s | read MB/s | shape x, y, z | spacing | placed |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, path, expected, kw, write_s in samples:
            nbytes, nfiles = size_of(path / str(kw["level"]) if "level" in kw else path)  # what is read
            vol, read_s = timed_read(path, **kw)
            placed = (vol.values.shape == expected.values.shape
                      and np.allclose(vol.spacing, expected.spacing, rtol=1e-5)
                      and np.allclose(vol.origin, expected.origin, atol=1e-3 * max(expected.spacing)))
            if placed and not kw:
                placed = bool(np.array_equal(vol.values, expected.values))
            print(f"| {name} | {nfiles} | {nbytes / 1e6:.0f} | {'' if write_s is None else f'{write_s:.1f}'} | "
                  f"{read_s:.2f} | {nbytes / 1e6 / read_s:.0f} | {'x'.join(map(str, vol.shape_xyz))} | "
                  f"{', '.join(f'{s:.3g}' for s in vol.spacing)} | {'yes' if placed else 'NO'} |")
            if not placed:
                print(f"  ! {name}: expected {expected.values.shape} {expected.spacing} {expected.origin}, "
                      f"got {vol.values.shape} {vol.spacing} {vol.origin}")
            del vol

        if a.bake:
            settings = work / "bake-settings.json"
            settings.write_text(json.dumps(BAKE_SETTINGS))
            print(f"\nbakes through the CLI with {json.dumps(BAKE_SETTINGS)}:")
            for name, path in (("DICOM folder", folder), ("OME-TIFF", tif), ("OME-Zarr", zarr_dir)):
                seconds = bake_cli(path, work / f"{path.stem}.exr", settings)
                print(f"  {name}: {seconds:.1f} s")
        print(f"\nload average {os.getloadavg()[0]:.1f} at the end")
    finally:
        if a.dir is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
