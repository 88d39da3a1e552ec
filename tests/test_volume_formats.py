"""DICOM series, TIFF stacks, OME-Zarr and MetaImage: each written by its own library (VTK for
MetaImage) comes back identical,
placed in the world as docs/formats.md says; bad files are refused naming the problem, fuzzed
files only ever give a volume or a `VolumeError`, and the service takes each format zipped."""
from __future__ import annotations

import io
import json
import shutil
import zipfile
import zlib
from pathlib import Path

import nibabel as nib
import numcodecs
import numpy as np
import pydicom
import pytest
import tifffile
import zarr
from hypothesis import given
from hypothesis import strategies as st
from pydicom.uid import generate_uid

from illumgrid.worker.formats import (
    UnknownFormatError,
    VolumeDtypeError,
    VolumeError,
    VolumeFormatError,
    VolumeShapeError,
    VolumeSpacingError,
    VolumeTooLargeError,
    read_volume,
)
from tests.kit.samples import ct_slice
from tests.kit.support import FUZZ, TINY_SETTINGS, read_or_refuse

SPACING = (0.5, 1.5, 2.5)  # x, y, z
ORIGIN = (-1.0, 2.0, 3.0)
SETTINGS = {**TINY_SETTINGS, "isovalues": {"method": "uniform", "count": 2}}


@pytest.fixture(scope="module")
def values() -> np.ndarray:
    """An asymmetric (z, y, x) = (8, 10, 12) volume: any axis swap or flip changes it."""
    return np.random.default_rng(11).normal(size=(8, 10, 12)).astype(np.float32)


@pytest.fixture(scope="module")
def stored() -> np.ndarray:
    """Stored CT values (z, y, x), int16; Hounsfield units are stored * 2 - 1024."""
    return np.random.default_rng(12).integers(-300, 1800, size=(8, 10, 12)).astype(np.int16)


def zip_folder(folder: Path, out: Path) -> Path:
    """Zip a folder as a desktop does: the folder itself is the archive's top entry."""
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted(folder.rglob("*")):
            if f.is_file():
                z.write(f, f.relative_to(folder.parent).as_posix())
    return out


# --- DICOM ------------------------------------------------------------------------------------

def write_dicom_series(folder: Path, stored_zyx: np.ndarray, *, iop=(-1, 0, 0, 0, -1, 0),
                       origin_lps=(1.0, -2.0, 3.0), spacing=SPACING, positions=None,
                       series_uids=None, order=None) -> Path:
    """One file per slice, written with pydicom, in a scrambled order with scrambled names.

    Slice k's ImagePositionPatient is origin_lps + k * sz * normal unless `positions` (LPS mm)
    are given; the default orientation steps +x, +y, +z in RAS (so it reads back unflipped).
    SliceThickness is deliberately wrong: the spacing must come from the positions.
    """
    folder.mkdir(parents=True, exist_ok=True)
    iop = np.asarray(iop, float)
    normal = np.cross(iop[:3], iop[3:])
    n = len(stored_zyx)
    if positions is None:
        positions = [np.asarray(origin_lps) + k * spacing[2] * normal for k in range(n)]
    study, series = generate_uid(), generate_uid()
    order = order if order is not None else np.random.default_rng(5).permutation(n)
    for number, k in enumerate(order):
        ds = ct_slice(stored_zyx[k], position_lps=positions[k], orientation=iop,
                      pixel_spacing=(spacing[1], spacing[0]), slice_thickness=9.9, number=number + 1,
                      study=study, series=series_uids[k] if series_uids else series, rescale=(2, -1024))
        ds.save_as(folder / f"IM{(number * 7919) % 1000:04d}", enforce_file_format=True)
    return folder


def hounsfield(stored_zyx):
    return stored_zyx.astype(np.float32) * 2 - 1024


def test_dicom_series_reads_back_in_hounsfield_units_sorted_by_position(tmp_path, stored):
    vol = read_volume(write_dicom_series(tmp_path / "ct", stored))
    np.testing.assert_array_equal(vol.values, hounsfield(stored), err_msg="slices or values out of place")
    np.testing.assert_allclose(vol.spacing, SPACING, err_msg="spacing must come from the positions")
    np.testing.assert_allclose(vol.origin, (-1.0, 2.0, 3.0), err_msg="LPS (1, -2, 3) is RAS (-1, 2, 3)")


def test_standard_axial_dicom_is_placed_as_nifti_places_the_same_affine(tmp_path, stored):
    """Rows toward the patient's left, columns toward posterior, slices toward the head: the
    NIfTI of that same voxel-to-world transform (in RAS) must read back the same everywhere."""
    folder = write_dicom_series(tmp_path / "ct", stored, iop=(1, 0, 0, 0, 1, 0), origin_lps=(10.0, 20.0, 30.0))
    affine = np.diag([-SPACING[0], -SPACING[1], SPACING[2], 1.0])  # LPS steps seen in RAS
    affine[:3, 3] = (-10.0, -20.0, 30.0)
    nib.save(nib.Nifti1Image(hounsfield(stored).T, affine), str(tmp_path / "same.nii"))
    dicom, nifti = read_volume(folder), read_volume(tmp_path / "same.nii")
    np.testing.assert_array_equal(dicom.values, nifti.values)
    np.testing.assert_allclose(dicom.spacing, nifti.spacing)
    np.testing.assert_allclose(dicom.origin, nifti.origin)
    # rows run toward the patient's left and columns toward posterior, so x = 0 (the left-most
    # column in RAS) is the last column stored, and y = 0 (the most posterior) the last row
    np.testing.assert_array_equal(dicom.values[:, 0, 0], hounsfield(stored)[:, -1, -1])


def test_dicom_zip_reads_like_its_folder(tmp_path, stored):
    folder = write_dicom_series(tmp_path / "ct", stored)
    a, b = read_volume(folder), read_volume(zip_folder(folder, tmp_path / "ct.zip"))
    np.testing.assert_array_equal(a.values, b.values)
    assert a.spacing == b.spacing and a.origin == b.origin


def test_mixed_series_are_refused_naming_their_uids(tmp_path, stored):
    uids = ["1.2.3.4", "1.2.3.5"]
    write_dicom_series(tmp_path / "ct", stored, series_uids=[uids[k % 2] for k in range(len(stored))])
    with pytest.raises(VolumeFormatError, match=r"2 series.*1\.2\.3\.[45].*1\.2\.3\.[45]"):
        read_volume(tmp_path / "ct")


def test_missing_slice_is_refused(tmp_path, stored):
    folder = write_dicom_series(tmp_path / "ct", stored)
    victim = next(f for f in sorted(folder.iterdir())
                  if float(pydicom.dcmread(f).ImagePositionPatient[2]) == 3.0 + 4 * SPACING[2])
    victim.unlink()
    with pytest.raises(VolumeSpacingError, match="missing slices: about 1 between"):
        read_volume(folder)


def test_uneven_slice_spacing_is_refused(tmp_path, stored):
    steps = np.r_[0.0, np.full(len(stored) - 1, SPACING[2])]
    steps[3] *= 1.3
    positions = [(1.0, -2.0, 3.0 + z) for z in np.cumsum(steps)]
    with pytest.raises(VolumeSpacingError, match="uneven slice spacing"):
        read_volume(write_dicom_series(tmp_path / "ct", stored, positions=positions))


def test_gantry_tilt_is_refused(tmp_path, stored):
    positions = [(1.0, -2.0 + 0.3 * k, 3.0 + SPACING[2] * k) for k in range(len(stored))]
    with pytest.raises(VolumeSpacingError, match="gantry tilt"):
        read_volume(write_dicom_series(tmp_path / "ct", stored, positions=positions))


def test_folder_without_dicom_images_names_what_it_holds(tmp_path):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "readme.txt").write_text("hello")
    with pytest.raises(UnknownFormatError, match="readme.txt"):
        read_volume(tmp_path / "notes")


# --- TIFF -------------------------------------------------------------------------------------

def test_imagej_stack_reads_back_with_its_spacing(tmp_path, values):
    tifffile.imwrite(tmp_path / "s.tif", values, imagej=True, resolution=(1 / SPACING[0], 1 / SPACING[1]),
                     metadata={"spacing": SPACING[2], "unit": "um", "axes": "ZYX"})
    vol = read_volume(tmp_path / "s.tif")
    np.testing.assert_array_equal(vol.values, values)
    np.testing.assert_allclose(vol.spacing, SPACING, rtol=1e-6)
    assert vol.origin == (0.0, 0.0, 0.0)


def test_ome_tiff_reads_back_with_its_physical_sizes(tmp_path, values):
    tifffile.imwrite(tmp_path / "s.ome.tif", values, ome=True, compression="zlib", metadata={
        "axes": "ZYX", "PhysicalSizeX": SPACING[0], "PhysicalSizeY": SPACING[1],
        "PhysicalSizeZ": SPACING[2] / 1000, "PhysicalSizeZUnit": "mm"})
    vol = read_volume(tmp_path / "s.ome.tif")
    np.testing.assert_array_equal(vol.values, values)
    np.testing.assert_allclose(vol.spacing, SPACING, err_msg="z in mm must be converted to x's µm")


def test_folder_of_slices_is_stacked_in_natural_name_order(tmp_path, values):
    (tmp_path / "slices").mkdir()
    for k in range(len(values)):
        tifffile.imwrite(tmp_path / "slices" / f"z{k + 1}.tif", values[k])  # z10 after z9
    vol = read_volume(tmp_path / "slices")
    np.testing.assert_array_equal(vol.values, values)
    zipped = read_volume(zip_folder(tmp_path / "slices", tmp_path / "slices.zip"))
    np.testing.assert_array_equal(zipped.values, values)


def test_colour_and_multichannel_tiffs_are_refused(tmp_path, values):
    tifffile.imwrite(tmp_path / "rgb.tif", np.zeros((4, 6, 5, 3), np.uint8) + np.arange(3, dtype=np.uint8),
                     photometric="rgb")
    with pytest.raises(VolumeDtypeError, match="samples per pixel"):
        read_volume(tmp_path / "rgb.tif")
    tifffile.imwrite(tmp_path / "czyx.ome.tif", np.stack([values, values + 1]), ome=True,
                     metadata={"axes": "CZYX"})
    with pytest.raises(VolumeShapeError, match="channels or time points"):
        read_volume(tmp_path / "czyx.ome.tif")


def deflate_bomb_tiff(path: Path) -> Path:
    """A 2-page 16 x 16 uint8 TIFF whose first page's one strip inflates to 64 MiB."""
    bomb = zlib.compress(bytes(64 << 20), 9)
    with tifffile.TiffWriter(path) as tw:
        tw.write(iter([bomb, zlib.compress(bytes(256))]), shape=(2, 16, 16), dtype=np.uint8,
                 compression="zlib", rowsperstrip=16)
    return path


def test_tiff_deflate_bomb_is_refused_while_inflating(tmp_path):
    with pytest.raises(VolumeTooLargeError, match="expands past its 256 bytes"):
        read_volume(deflate_bomb_tiff(tmp_path / "bomb.tif"))


# --- OME-Zarr ---------------------------------------------------------------------------------

def write_omezarr(path: Path, values_zyx: np.ndarray, zarr_format: int = 2) -> Path:
    """Two levels (the volume, and every second sample) written with zarr, NGFF 0.4 (Zarr v2,
    zlib) or 0.5 (Zarr v3, zstd), with scale and translation per level."""
    group = zarr.open_group(path, mode="w", zarr_format=zarr_format)
    compressors = numcodecs.Zlib() if zarr_format == 2 else None  # v3: zarr's default, zstd
    scale = np.asarray(SPACING[::-1])
    datasets = []
    for level, step in enumerate((1, 2)):
        data = values_zyx[::step, ::step, ::step]
        group.create_array(str(level), shape=data.shape, chunks=(4, 5, 6), dtype=data.dtype,
                           compressors=compressors)[...] = data
        datasets.append({"path": str(level), "coordinateTransformations": [
            {"type": "scale", "scale": (scale * step).tolist()},
            {"type": "translation", "translation": list(ORIGIN[::-1])}]})
    multiscale = {"axes": [{"name": n, "type": "space", "unit": "micrometer"} for n in "zyx"],
                  "datasets": datasets}
    if zarr_format == 2:
        group.attrs["multiscales"] = [{"version": "0.4", **multiscale}]
    else:
        group.attrs["ome"] = {"version": "0.5", "multiscales": [multiscale]}
    return path


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_omezarr_reads_its_finest_level_placed_by_its_transformations(tmp_path, values, zarr_format):
    vol = read_volume(write_omezarr(tmp_path / "img.zarr", values, zarr_format))
    np.testing.assert_array_equal(vol.values, values)
    np.testing.assert_allclose(vol.spacing, SPACING)
    np.testing.assert_allclose(vol.origin, ORIGIN)


def test_omezarr_level_chosen_or_the_finest_that_fits(tmp_path, values):
    path = write_omezarr(tmp_path / "img.zarr", values)
    coarse = read_volume(path, level=1)
    np.testing.assert_array_equal(coarse.values, values[::2, ::2, ::2])
    np.testing.assert_allclose(coarse.spacing, np.multiply(SPACING, 2))
    fits = read_volume(path, max_voxels=values.size // 2)
    assert fits.values.shape == (4, 5, 6), "the finest level over the limit must be passed over"
    fits = read_volume(path, max_bytes=values.nbytes - 1)  # the whole pyramid's files are larger
    assert fits.values.shape == (4, 5, 6), "only the chosen level's files count against the byte limit"
    with pytest.raises(VolumeFormatError, match="no level 2; the multiscale has levels 0 to 1"):
        read_volume(path, level=2)
    with pytest.raises(VolumeTooLargeError, match="every level is over the limit"):
        read_volume(path, max_voxels=100)


def test_omezarr_zip_reads_like_its_folder(tmp_path, values):
    path = write_omezarr(tmp_path / "img.zarr", values, 3)
    vol = read_volume(zip_folder(path, tmp_path / "img.zip"))
    np.testing.assert_array_equal(vol.values, values)
    np.testing.assert_allclose(vol.origin, ORIGIN)


def test_omezarr_gzip_chunk_bomb_is_refused_while_inflating(tmp_path, values):
    path = write_omezarr(tmp_path / "img.zarr", values)
    (path / "0" / "0.0.0").write_bytes(zlib.compress(bytes(64 << 20), 9))
    with pytest.raises(VolumeTooLargeError, match="expands past its 480 bytes"):
        read_volume(path)


# --- MetaImage --------------------------------------------------------------------------------

def write_metaimage(path: Path, values_zyx: np.ndarray, *, compressed=False, spacing=SPACING,
                    origin=(1.0, -2.0, 3.0), directions=None) -> Path:
    """Write with VTK's vtkMetaImageWriter (identity directions; `directions`, 9 numbers, are
    then put into its header's TransformMatrix line)."""
    vtk = pytest.importorskip("vtk", reason="the vtk package (optional extra 'vtk') writes MetaImage")
    from vtk.util.numpy_support import numpy_to_vtk

    image = vtk.vtkImageData()
    image.SetDimensions(*values_zyx.shape[::-1])
    image.SetSpacing(*spacing)
    image.SetOrigin(*origin)
    image.GetPointData().SetScalars(numpy_to_vtk(values_zyx.ravel(), deep=True))
    writer = vtk.vtkMetaImageWriter()
    writer.SetFileName(str(path))
    writer.SetCompression(compressed)
    writer.SetInputData(image)
    writer.Write()
    if directions is not None:
        data = path.read_bytes().replace(b"TransformMatrix = 1 0 0 0 1 0 0 0 1",
                                         b"TransformMatrix = " + " ".join(map(str, directions)).encode(), 1)
        path.write_bytes(data)
    return path


@pytest.mark.parametrize("name, compressed", [("v.mha", False), ("v.mha", True), ("v.mhd", False)])
def test_metaimage_is_placed_as_nifti_places_the_same_lps_transform(tmp_path, values, name, compressed):
    vol = read_volume(write_metaimage(tmp_path / name, values, compressed=compressed))
    affine = np.diag([-SPACING[0], -SPACING[1], SPACING[2], 1.0])  # LPS steps seen in RAS
    affine[:3, 3] = (-1.0, 2.0, 3.0)
    nib.save(nib.Nifti1Image(values.T, affine), str(tmp_path / "same.nii"))
    nifti = read_volume(tmp_path / "same.nii")
    np.testing.assert_array_equal(vol.values, nifti.values)
    np.testing.assert_allclose(vol.spacing, nifti.spacing)
    np.testing.assert_allclose(vol.origin, nifti.origin)


def test_metaimage_with_ras_aligned_directions_reads_back_identical(tmp_path, values):
    vol = read_volume(write_metaimage(tmp_path / "v.mha", values, directions=(-1, 0, 0, 0, -1, 0, 0, 0, 1)))
    np.testing.assert_array_equal(vol.values, values)
    np.testing.assert_allclose(vol.spacing, SPACING)
    np.testing.assert_allclose(vol.origin, ORIGIN, err_msg="LPS (1, -2, 3) is RAS (-1, 2, 3)")


def test_metaimage_zlib_bomb_is_refused_while_inflating(tmp_path):
    header = (b"ObjectType = Image\nNDims = 3\nDimSize = 4 4 4\nElementType = MET_UCHAR\n"
              b"CompressedData = True\nElementDataFile = LOCAL\n")
    (tmp_path / "bomb.mha").write_bytes(header + zlib.compress(bytes(64 << 20), 9))
    with pytest.raises(VolumeTooLargeError, match="expand past the 64 bytes"):
        read_volume(tmp_path / "bomb.mha")


# --- archives ---------------------------------------------------------------------------------

def test_zip_whose_files_expand_past_the_limit_is_refused_before_inflating(tmp_path):
    with zipfile.ZipFile(tmp_path / "bomb.zip", "w", zipfile.ZIP_DEFLATED) as z:
        for k in range(4):
            z.writestr(f"ct/IM{k}.dcm", bytes(32 << 20))
    with pytest.raises(VolumeTooLargeError, match="refused before inflating any"):
        read_volume(tmp_path / "bomb.zip", max_bytes=64 << 20)


def test_zip_member_inflating_past_its_declared_size_is_refused(tmp_path, stored):
    """A member whose directory entry says 1 KiB but whose data inflates to 16 MiB."""
    folder = write_dicom_series(tmp_path / "ct", stored)
    archive = zip_folder(folder, tmp_path / "ct.zip")
    lying = tmp_path / "lying.zip"
    with zipfile.ZipFile(archive) as src, zipfile.ZipFile(lying, "w", zipfile.ZIP_DEFLATED) as out:
        for info in src.infolist():
            out.writestr(info, src.read(info))
        out.writestr("ct/zz", bytes(16 << 20))
    data = bytearray(lying.read_bytes())
    entry = data.rfind(b"PK\x01\x02")  # the last central-directory entry: ct/zz
    data[entry + 24:entry + 28] = (1024).to_bytes(4, "little")  # its uncompressed size
    lying.write_bytes(bytes(data))
    with pytest.raises(VolumeError, match="ct/zz"):
        read_volume(lying)


# --- fuzz -------------------------------------------------------------------------------------

def good_files(tmp: Path) -> dict[str, bytes]:
    rng = np.random.default_rng(3)
    small = rng.normal(size=(3, 4, 5)).astype(np.float32)
    ct = rng.integers(0, 100, size=(3, 4, 5)).astype(np.int16)
    files = {}
    buf = io.BytesIO()
    tifffile.imwrite(buf, small, imagej=True, metadata={"spacing": 2.0})
    files["s.tif"] = buf.getvalue()
    buf = io.BytesIO()
    tifffile.imwrite(buf, small, ome=True, compression="zlib")
    files["s.ome.tif"] = buf.getvalue()
    files["ct.zip"] = zip_folder(write_dicom_series(tmp / "ct", ct), tmp / "ct.zip").read_bytes()
    files["v.mha"] = write_metaimage(tmp / "v.mha", small).read_bytes()
    files["c.mha"] = write_metaimage(tmp / "c.mha", small, compressed=True).read_bytes()
    for fmt in (2, 3):
        files[f"z{fmt}.zip"] = zip_folder(write_omezarr(tmp / f"z{fmt}.zarr", small, fmt),
                                          tmp / f"z{fmt}.zip").read_bytes()
    return files


@pytest.fixture(scope="module")
def fuzz_files(tmp_path_factory) -> dict[str, bytes]:
    files = good_files(tmp_path_factory.mktemp("fuzz"))
    for name, data in files.items():
        assert read_or_refuse(data, None, name) is not None, f"the good {name} must read"
    return files


def rezip(data: bytes, member: int, cut: float, flips: list[tuple[float, int]]) -> bytes:
    """The archive with one member truncated and some of its bytes changed (a valid zip)."""
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        infos = src.infolist()
        for i, info in enumerate(infos):
            body = bytearray(src.read(info))
            if i == member % len(infos):
                body = body[: int(len(body) * cut)]
                for at, byte in flips:
                    if body:
                        body[int(at * (len(body) - 1))] = byte
            z.writestr(info.filename, bytes(body))
    return out.getvalue()


@FUZZ
@given(name=st.sampled_from(["s.tif", "s.ome.tif", "v.mha", "c.mha", "ct.zip", "z2.zip", "z3.zip"]),
       keep=st.floats(0, 1), tail=st.binary(max_size=64))
def test_truncated_files_of_the_new_formats_are_refused_or_read(fuzz_files, name, keep, tail):
    data = fuzz_files[name]
    read_or_refuse(data[: int(len(data) * keep)] + tail, None, name)


@pytest.mark.filterwarnings("ignore::UserWarning")  # pydicom warns of each invalid value it reads
@FUZZ
@given(name=st.sampled_from(["ct.zip", "z2.zip", "z3.zip"]), member=st.integers(0, 64),
       cut=st.floats(0, 1), flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=8))
def test_corrupt_files_inside_archives_are_refused_or_read(fuzz_files, name, member, cut, flips):
    read_or_refuse(rezip(fuzz_files[name], member, cut, flips), None, name)


@FUZZ
@given(data=st.binary(max_size=2048), magic=st.sampled_from(
    [b"II*\x00", b"MM\x00*", b"II+\x00\x08\x00\x00\x00", b"PK\x03\x04", b"\x00" * 128 + b"DICM",
     b"ObjectType = Image\nNDims = 3\nDimSize = 4 3 2\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n"]),
       suffix=st.sampled_from([".tif", ".zip", ".dcm", ".mha", ""]))
def test_random_bytes_behind_the_new_magics_are_refused(data, magic, suffix):
    assert read_or_refuse(magic + data, None, f"x{suffix}") is None, "random bytes were read as a volume"


# --- command line and service -----------------------------------------------------------------

def test_cli_bakes_a_dicom_folder(tmp_path, stored):
    from illumgrid.cli.main import main
    from illumgrid.worker.gridfile import read_grid

    folder = write_dicom_series(tmp_path / "ct", stored)
    (tmp_path / "s.json").write_text(json.dumps(SETTINGS))
    assert main(["bake", str(folder), "-o", str(tmp_path / "ct.exr"), "--settings",
                 str(tmp_path / "s.json"), "--processes", "1"]) == 0
    grid = read_grid(tmp_path / "ct.exr")
    hu = hounsfield(stored)
    assert len(grid.isovalues) == 2 and all(hu.min() < v < hu.max() for v in grid.isovalues), grid.isovalues
    assert min(grid.isovalues) < stored.min(), "the isovalues must be in Hounsfield units, not stored values"


def test_cli_refuses_a_bad_folder_in_one_line(tmp_path, stored, capsys):
    from illumgrid.cli.main import main

    write_dicom_series(tmp_path / "ct", stored, series_uids=["1.2.9"] * 4 + ["1.2.8"] * 4)
    assert main(["bake", str(tmp_path / "ct"), "-o", str(tmp_path / "x.exr")]) == 2
    err = capsys.readouterr().err
    assert "1.2.9" in err and "1.2.8" in err and "Traceback" not in err, err


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from tests.kit.servers import start_server

    tmp = tmp_path_factory.mktemp("formats-server")
    s = start_server(tmp / "data", workers=0, log_dir=tmp)
    yield s
    s.stop()


def post(server, path: Path, **fields):
    with server.client() as c, open(path, "rb") as f:
        return c.post("/jobs", files={"file": (path.name, f)},
                      data={"settings": json.dumps(SETTINGS), **fields})


def volume_of(server, job_id: str) -> np.ndarray:
    with server.client() as c:
        r = c.get(f"/jobs/{job_id}/volume")
    assert r.status_code == 200, r.text
    return np.load(io.BytesIO(r.content))


def uploads(tmp: Path, values, stored) -> dict[str, tuple[Path, np.ndarray, dict]]:
    tifffile.imwrite(tmp / "s.ome.tif", values, ome=True, metadata={"axes": "ZYX"})
    (tmp / "slices").mkdir()
    for k in range(len(values)):
        tifffile.imwrite(tmp / "slices" / f"{k:02d}.tif", values[k])
    return {
        "dicom": (zip_folder(write_dicom_series(tmp / "ct", stored), tmp / "ct.zip"), hounsfield(stored), {}),
        "tiff": (tmp / "s.ome.tif", values, {}),
        "tiff slices": (zip_folder(tmp / "slices", tmp / "slices.zip"), values, {}),
        "omezarr": (zip_folder(write_omezarr(tmp / "img.zarr", values), tmp / "img.zarr.zip"), values, {}),
        "omezarr level 1": (tmp / "img.zarr.zip", values[::2, ::2, ::2], {"level": "1"}),
        "metaimage": (write_metaimage(tmp / "v.mha", values, directions=(-1, 0, 0, 0, -1, 0, 0, 0, 1)),
                      values, {}),
    }


def test_each_format_uploaded_is_accepted_with_its_volume(server, tmp_path, values, stored):
    for what, (path, expected, fields) in uploads(tmp_path, values, stored).items():
        r = post(server, path, **fields)
        assert r.status_code == 202, f"{what}: {r.text}"
        got = volume_of(server, r.json()["id"])
        assert got.shape == expected.shape, f"{what}: shape {got.shape}, expected {expected.shape}"
        np.testing.assert_array_equal(got, expected, err_msg=what)


def test_cli_submits_a_folder_zipped(server, tmp_path, stored, capsys):
    from illumgrid.cli.main import main

    folder = write_dicom_series(tmp_path / "ct", stored)
    (tmp_path / "s.json").write_text(json.dumps(SETTINGS))
    assert main(["submit", str(folder), "--server", server.url, "--settings", str(tmp_path / "s.json")]) == 0
    job_id = capsys.readouterr().out.split()[1].rstrip(":")
    np.testing.assert_array_equal(volume_of(server, job_id), hounsfield(stored))


def test_bad_uploads_of_each_format_get_4xx_naming_the_problem(server, tmp_path, values, stored):
    write_dicom_series(tmp_path / "mixed", stored, series_uids=["1.2.7"] * 4 + ["1.2.6"] * 4)
    tifffile.imwrite(tmp_path / "one.tif", values[0])
    zarr_zip = zip_folder(write_omezarr(tmp_path / "img.zarr", values), tmp_path / "img.zip")
    shutil.rmtree(tmp_path / "img.zarr" / "1")
    with zipfile.ZipFile(tmp_path / "junk.zip", "w") as z:
        z.writestr("notes.txt", "no volume here")
    write_metaimage(tmp_path / "v.mhd", values)
    cases = [(zip_folder(tmp_path / "mixed", tmp_path / "mixed.zip"), {}, 422, "1.2.7"),
             (tmp_path / "one.tif", {}, 422, "at least 2 pages"),
             (zarr_zip, {"level": "7"}, 422, "no level 7"),
             (zarr_zip, {"level": "fine"}, 422, "level"),
             (tmp_path / "junk.zip", {}, 415, "notes.txt"),
             (tmp_path / "v.mhd", {}, 422, "send a .mha")]
    for path, fields, status, words in cases:
        r = post(server, path, **fields)
        assert r.status_code == status and words in r.json()["detail"], f"{path.name} {fields}: {r.text}"
