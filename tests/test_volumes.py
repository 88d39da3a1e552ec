"""Reading volumes: every format gives the same normal form; every bad input a typed error."""
from __future__ import annotations

import bz2
import gzip
import io
import tracemalloc
import zlib

import nibabel as nib
import nrrd
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from illumgrid.worker.formats import (
    RawLayout,
    UnknownFormatError,
    VolumeConstantError,
    VolumeDtypeError,
    VolumeError,
    VolumeFormatError,
    VolumeNonFiniteError,
    VolumeShapeError,
    VolumeSizeMismatchError,
    VolumeSpacingError,
    VolumeTooLargeError,
    detect_format,
    load_normalised,
    raw_layout_from_name,
    read_volume,
    read_volume_bytes,
    save_normalised,
)
from illumgrid.worker.volume import Volume

SPACING = (0.5, 1.5, 2.5)  # x, y, z
ORIGIN = (-1.0, 2.0, 3.0)


@pytest.fixture(scope="module")
def values() -> np.ndarray:
    """An asymmetric (z, y, x) = (5, 4, 3) volume: any axis swap or flip changes it."""
    return np.random.default_rng(7).normal(size=(5, 4, 3)).astype(np.float32)


def ras_affine(spacing=SPACING, origin=ORIGIN) -> np.ndarray:
    affine = np.eye(4)
    affine[:3, :3] = np.diag(spacing)
    affine[:3, 3] = origin
    return affine


def write_npy(path, a):
    np.save(path, a)
    return {"spacing": SPACING, "origin": ORIGIN}


def write_npy_fortran(path, a):
    np.save(path, np.asfortranarray(a))
    return {"spacing": SPACING, "origin": ORIGIN}


def write_nrrd(encoding):
    def write(path, a):
        nrrd.write(str(path), a.T, {"encoding": encoding, "space": "right-anterior-superior",
                                    "space directions": np.diag(SPACING), "space origin": ORIGIN})
        return {}
    return write


def write_nrrd_spacings(path, a):
    nrrd.write(str(path), a.T, {"spacings": list(SPACING), "space origin": ORIGIN,
                                "space dimension": 3})
    return {}


def write_nifti(klass):
    def write(path, a):
        nib.save(klass(a.T, ras_affine()), str(path))
        return {}
    return write


def write_raw(byte_order):
    def write(path, a):
        a.astype(("<" if byte_order == "little" else ">") + "f4").tofile(path)
        return {"raw": RawLayout(shape_xyz=(3, 4, 5), dtype="float32", byte_order=byte_order,
                                 spacing=SPACING, origin=ORIGIN)}
    return write


WRITERS = {
    "a.npy": write_npy,
    "fortran.npy": write_npy_fortran,
    "gzip.nrrd": write_nrrd("gzip"),
    "raw.nrrd": write_nrrd("raw"),
    "bzip2.nrrd": write_nrrd("bzip2"),
    "ascii.nrrd": write_nrrd("ascii"),
    "spacings.nrrd": write_nrrd_spacings,
    "a.nii": write_nifti(nib.Nifti1Image),
    "a.nii.gz": write_nifti(nib.Nifti1Image),
    "two.nii.gz": write_nifti(nib.Nifti2Image),
    "little.raw": write_raw("little"),
    "big.raw": write_raw("big"),
}


def assert_same_volume(vol: Volume, a: np.ndarray, spacing=SPACING, origin=ORIGIN):
    assert vol.values.dtype == np.float32 and vol.values.flags.c_contiguous
    assert vol.values.shape == a.shape, f"shape {vol.values.shape}, expected (z, y, x) {a.shape}"
    np.testing.assert_allclose(vol.values, a, rtol=1e-6, atol=1e-6,
                               err_msg="samples differ from the array written")
    np.testing.assert_allclose(vol.spacing, spacing, rtol=1e-6, err_msg="spacing (x, y, z)")
    np.testing.assert_allclose(vol.origin, origin, rtol=1e-6, atol=1e-9, err_msg="origin (x, y, z)")


@pytest.mark.parametrize("filename", list(WRITERS))
def test_every_format_reads_the_same_asymmetric_volume(tmp_path, values, filename):
    path = tmp_path / filename
    kwargs = WRITERS[filename](path, values)
    assert_same_volume(read_volume(path, **kwargs), values)


@pytest.mark.parametrize("filename", ["a.npy", "gzip.nrrd", "a.nii.gz", "little.raw"])
def test_bytes_read_like_the_file(tmp_path, values, filename):
    path = tmp_path / filename
    kwargs = WRITERS[filename](path, values)
    fmt = detect_format(path)
    assert_same_volume(read_volume_bytes(path.read_bytes(), fmt, **kwargs), values)


@pytest.mark.parametrize("filename", ["a.npy", "gzip.nrrd", "a.nii", "a.nii.gz"])
def test_format_is_sniffed_from_content_without_a_suffix(tmp_path, values, filename):
    path = tmp_path / filename
    WRITERS[filename](path, values)
    bare = tmp_path / "upload"
    bare.write_bytes(path.read_bytes())
    expected = {"npy": "npy", "nrrd": "nrrd", "nii": "nifti", "gz": "nifti"}[filename.rsplit(".", 1)[1]]
    assert read_volume(bare, spacing=SPACING, origin=ORIGIN).values.shape == values.shape
    assert detect_format(bare, bare.read_bytes()[:544]) == expected


def test_nrrd_lps_space_is_converted_to_ras(tmp_path, values):
    # the same voxel positions written in LPS: x and y of every world vector change sign
    lps_dirs = np.diag([-SPACING[0], -SPACING[1], SPACING[2]])
    lps_origin = [-ORIGIN[0], -ORIGIN[1], ORIGIN[2]]
    path = tmp_path / "lps.nrrd"
    nrrd.write(str(path), values.T, {"space": "left-posterior-superior",
                                     "space directions": lps_dirs, "space origin": lps_origin})
    assert_same_volume(read_volume(path), values)


def test_nifti_flipped_axis_is_flipped_back_to_positive_spacing(tmp_path, values):
    nx = values.shape[2]
    affine = ras_affine()
    affine[0, 0] = -SPACING[0]  # x runs backwards (radiological order)
    affine[0, 3] = ORIGIN[0] + (nx - 1) * SPACING[0]
    path = tmp_path / "las.nii.gz"
    nib.save(nib.Nifti1Image(values[:, :, ::-1].T, affine), str(path))
    assert_same_volume(read_volume(path), values)


def test_nifti_permuted_axes_are_reordered_to_xyz(tmp_path, values):
    # stored with file axes (y, x, z): file axis 0 steps along world y, file axis 1 along world x
    stored = values.transpose(2, 1, 0).transpose(1, 0, 2)  # (y, x, z)
    affine = np.zeros((4, 4))
    affine[1, 0], affine[0, 1], affine[2, 2], affine[3, 3] = SPACING[1], SPACING[0], SPACING[2], 1
    affine[:3, 3] = ORIGIN
    path = tmp_path / "perm.nii"
    nib.save(nib.Nifti1Image(np.ascontiguousarray(stored), affine), str(path))
    assert_same_volume(read_volume(path), values)


def test_oblique_affine_keeps_axis_step_lengths_as_spacing(tmp_path, values):
    angle = np.deg2rad(10)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    affine = ras_affine()
    affine[:3, :3] = rot @ np.diag(SPACING)
    path = tmp_path / "oblique.nii"
    nib.save(nib.Nifti1Image(values.T, affine), str(path))
    assert_same_volume(read_volume(path), values)


def test_nifti_4d_with_one_time_point_is_squeezed(tmp_path, values):
    path = tmp_path / "t1.nii"
    nib.save(nib.Nifti1Image(values.T[..., None], ras_affine()), str(path))
    assert_same_volume(read_volume(path), values)


def test_nifti_scaling_is_applied(tmp_path, values):
    img = nib.Nifti1Image(np.round(values.T * 100).astype(np.int16), ras_affine())
    img.header.set_slope_inter(0.01, 0.5)
    path = tmp_path / "scaled.nii"
    nib.save(img, str(path))
    np.testing.assert_allclose(read_volume(path).values, np.round(values * 100) * 0.01 + 0.5,
                               atol=1e-5, err_msg="scl_slope / scl_inter not applied")


def test_boolean_mask_reads_as_zero_and_one(tmp_path):
    mask = np.zeros((4, 4, 4), dtype=bool)
    mask[1:3, 1:3, 1:3] = True
    np.save(tmp_path / "mask.npy", mask)
    vol = read_volume(tmp_path / "mask.npy")
    assert set(np.unique(vol.values)) == {0.0, 1.0}


def test_raw_layout_parsed_from_scivis_file_name(tmp_path, values):
    assert raw_layout_from_name("skull_256x128x64_uint16.raw") == RawLayout((256, 128, 64), "uint16")
    assert raw_layout_from_name("notes.raw") is None
    path = tmp_path / "blob_3x4x5_float32.raw"
    values.astype("<f4").tofile(path)
    assert_same_volume(read_volume(path), values, spacing=(1, 1, 1), origin=(0, 0, 0))


def test_overrides_win_over_the_file(tmp_path, values):
    path = tmp_path / "a.nii"
    write_nifti(nib.Nifti1Image)(path, values)
    vol = read_volume(path, spacing=(2, 2, 2), origin=(0, 0, 0))
    assert vol.spacing == (2.0, 2.0, 2.0) and vol.origin == (0.0, 0.0, 0.0)


# --- bad inputs: each gets its typed error, and the message names the problem -------------------
def raises(exc_type, match, path, **kwargs):
    with pytest.raises(exc_type, match=match) as info:
        read_volume(path, **kwargs)
    assert isinstance(info.value, VolumeError) and isinstance(info.value, ValueError)
    return info.value


def test_unknown_format_is_named(tmp_path):
    path = tmp_path / "volume.txt"
    path.write_text("hello, not a volume" * 30)
    raises(UnknownFormatError, r"unknown volume format.*\.nrrd", path)
    raises(UnknownFormatError, r"unknown volume format 'vtk'", path, fmt="vtk")


def test_detached_nrrd_header_is_refused(tmp_path, values):
    path = tmp_path / "a.nhdr"
    path.write_text("NRRD0004\ntype: float\ndimension: 3\nsizes: 3 4 5\nencoding: raw\n"
                    "endian: little\ndata file: /etc/passwd\n\n")
    raises(VolumeFormatError, r"detached NRRD", path)
    other = tmp_path / "b.nrrd"
    other.write_bytes(path.read_bytes())
    raises(VolumeFormatError, r"detached NRRD data", other)


def test_raw_without_layout_says_what_it_needs(tmp_path):
    path = tmp_path / "scan.raw"
    path.write_bytes(bytes(64))
    raises(VolumeFormatError, r"raw file needs its layout", path)


@pytest.mark.parametrize("shape, match", [((4, 4), r"not a 3D volume: 2 dimensions"),
                                          ((2, 3, 4, 5), r"not a 3D volume: 4 dimensions")])
def test_not_3d_is_refused(tmp_path, shape, match):
    np.save(tmp_path / "a.npy", np.arange(np.prod(shape), dtype=np.float32).reshape(shape))
    raises(VolumeShapeError, match, tmp_path / "a.npy")


def test_nifti_4d_with_several_time_points_is_refused(tmp_path, values):
    path = tmp_path / "t2.nii.gz"
    nib.save(nib.Nifti1Image(np.stack([values.T, values.T], axis=-1), ras_affine()), str(path))
    raises(VolumeShapeError, r"not a 3D volume: 4 dimensions, sizes \(3, 4, 5, 2\)", path)


def test_axis_with_one_voxel_is_refused(tmp_path):
    np.save(tmp_path / "a.npy", np.arange(16, dtype=np.float32).reshape(1, 4, 4))
    raises(VolumeShapeError, r"fewer than 2 voxels along z", tmp_path / "a.npy")
    nib.save(nib.Nifti1Image(np.arange(16, dtype=np.float32).reshape(4, 4, 1), np.eye(4)),
             str(tmp_path / "slice.nii"))
    raises(VolumeShapeError, r"fewer than 2 voxels along z", tmp_path / "slice.nii")


def test_truncated_raw_is_refused(tmp_path, values):
    path = tmp_path / "cut.raw"
    values.astype("<f4").tofile(path)
    layout = RawLayout((3, 4, 5), "float32")
    path.write_bytes(path.read_bytes()[:-4])
    raises(VolumeSizeMismatchError, r"needs 240 bytes.*has 236 \(truncated\)", path, raw=layout)
    path.write_bytes(bytes(300))
    raises(VolumeSizeMismatchError, r"needs 240 bytes.*has 300", path, raw=layout)


def test_truncated_npy_is_refused(tmp_path, values):
    np.save(tmp_path / "a.npy", values)
    (tmp_path / "cut.npy").write_bytes((tmp_path / "a.npy").read_bytes()[:-10])
    raises(VolumeSizeMismatchError, r"truncated: the header declares 240 bytes", tmp_path / "cut.npy")


@pytest.mark.parametrize("encoding", ["raw", "gzip", "bzip2"])
def test_truncated_nrrd_is_refused(tmp_path, values, encoding):
    path = tmp_path / "a.nrrd"
    write_nrrd(encoding)(path, values)
    (tmp_path / "cut.nrrd").write_bytes(path.read_bytes()[:-12])
    raises(VolumeSizeMismatchError, r"truncated", tmp_path / "cut.nrrd")


def test_nrrd_with_more_data_than_declared_is_refused(tmp_path, values):
    path = tmp_path / "a.nrrd"
    write_nrrd("raw")(path, values)
    path.write_bytes(path.read_bytes() + bytes(8))
    raises(VolumeSizeMismatchError, r"declares 240 bytes of samples, the file holds more", path)


@pytest.mark.parametrize("name", ["a.nii", "a.nii.gz"])
def test_truncated_nifti_is_refused(tmp_path, values, name):
    path = tmp_path / name
    write_nifti(nib.Nifti1Image)(path, values)
    cut = tmp_path / ("cut" + name[1:])
    cut.write_bytes(path.read_bytes()[: -20 if name.endswith(".gz") else -7])
    raises(VolumeSizeMismatchError, r"truncated", cut)


def test_nan_and_inf_are_refused_with_count_and_first_voxel(tmp_path, values):
    bad = values.copy()
    bad[2, 1, 0] = np.nan
    bad[3, 0, 2] = np.inf
    bad[4, 3, 1] = np.nan
    np.save(tmp_path / "a.npy", bad)
    raises(VolumeNonFiniteError, r"3 voxels are not finite \(2 NaN, 1 Inf\).*\(k, j, i\) = \(2, 1, 0\)",
           tmp_path / "a.npy")


def test_float64_beyond_float32_range_is_refused(tmp_path, values):
    big = values.astype(np.float64)
    big[1, 1, 1] = 1e300
    np.save(tmp_path / "a.npy", big)
    raises(VolumeNonFiniteError, r"1 voxels are not finite.*after conversion to float32", tmp_path / "a.npy")


def test_constant_volume_is_refused(tmp_path):
    np.save(tmp_path / "a.npy", np.full((4, 4, 4), 7, dtype=np.uint8))
    raises(VolumeConstantError, r"every voxel has the value 7.*no level set", tmp_path / "a.npy")


def test_volume_over_the_voxel_limit_is_refused_from_the_header(tmp_path):
    path = tmp_path / "big.raw"
    path.write_bytes(bytes(10))  # the header (the layout) alone must decide
    raises(VolumeTooLargeError, r"2097152 voxels .* over the limit of 1000000 voxels", path,
           raw=RawLayout((128, 128, 128), "uint8"), max_voxels=1_000_000)


def test_volume_over_the_byte_limit_is_refused_from_the_header(tmp_path, values):
    path = tmp_path / "a.nii.gz"
    write_nifti(nib.Nifti1Image)(path, values)
    raises(VolumeTooLargeError, r"240 bytes, over the limit of 100 bytes", path, max_bytes=100)


@pytest.mark.parametrize("array, match", [
    (np.ones((3, 3, 3), dtype=np.complex64), r"complex64 are not real numbers"),
    (np.zeros((3, 3, 3), dtype=[("a", "f4"), ("b", "f4")]), r"not real numbers"),
    (np.full((3, 3, 3), "ab"), r"<U2 are not real numbers"),
])
def test_non_real_dtypes_are_refused(tmp_path, array, match):
    np.save(tmp_path / "a.npy", array)
    raises(VolumeDtypeError, match, tmp_path / "a.npy")


def test_object_npy_is_refused_without_unpickling(tmp_path):
    np.save(tmp_path / "a.npy", np.empty((3, 3, 3), dtype=object), allow_pickle=True)
    raises(VolumeDtypeError, r"object.*Python objects", tmp_path / "a.npy")


def test_complex_nifti_is_refused(tmp_path):
    nib.save(nib.Nifti1Image(np.ones((3, 3, 3), dtype=np.complex64), np.eye(4)), str(tmp_path / "c.nii"))
    raises(VolumeDtypeError, r"complex64 are not real numbers", tmp_path / "c.nii")


def test_non_positive_spacing_is_refused(tmp_path, values):
    np.save(tmp_path / "a.npy", values)
    raises(VolumeSpacingError, r"spacing \(x, y, z\) = \(1.0, 0.0, 1.0\) must be finite and positive",
           tmp_path / "a.npy", spacing=(1, 0, 1))
    raises(VolumeSpacingError, r"origin .* must be finite", tmp_path / "a.npy", origin=(0, np.nan, 0))
    nrrd.write(str(tmp_path / "s.nrrd"), values.T, {"spacings": [1, -2, 1]})
    raises(VolumeSpacingError, r"'spacings' \[1.0, -2.0, 1.0\] must be 3 finite, positive", tmp_path / "s.nrrd")
    nrrd.write(str(tmp_path / "d.nrrd"), values.T, {"space dimension": 3, "space directions": np.diag([1, 0, 1])})
    raises(VolumeSpacingError, r"singular", tmp_path / "d.nrrd")


def test_corrupt_headers_are_format_errors(tmp_path):
    (tmp_path / "a.nrrd").write_bytes(b"NRRD0004\ntype: float\nsizes: nope\n\n")
    raises(VolumeFormatError, r"not a readable NRRD header", tmp_path / "a.nrrd")
    (tmp_path / "a.nii").write_bytes(bytes(400))
    raises(VolumeFormatError, r"not a NIfTI file", tmp_path / "a.nii")
    (tmp_path / "a.npy").write_bytes(b"PK\x03\x04 not numpy")
    raises(VolumeFormatError, r"not a readable .npy file", tmp_path / "a.npy")
    (tmp_path / "b.nii.gz").write_bytes(b"\x1f\x8b\x08\x00" + bytes(60))
    raises(VolumeFormatError, r"gzip", tmp_path / "b.nii.gz")


# --- gzip bombs ------------------------------------------------------------------------------------
BOMB_BYTES = 256 << 20  # what the bombs below would inflate to


def gzip_of_zeros(nbytes: int, prefix: bytes = b"") -> bytes:
    comp = zlib.compressobj(9, zlib.DEFLATED, zlib.MAX_WBITS | 16)
    out = [comp.compress(prefix)]
    zeros = bytes(1 << 20)
    out += [comp.compress(zeros) for _ in range(nbytes >> 20)]
    out.append(comp.flush())
    return b"".join(out)


def peak_bytes_while(fn) -> int:
    tracemalloc.start()
    try:
        fn()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak


@pytest.fixture(scope="module")
def bomb() -> bytes:
    return gzip_of_zeros(BOMB_BYTES)


def test_gzip_nrrd_bomb_is_refused_while_inflating(tmp_path, bomb):
    # byte skip -1: the samples are the last bytes of the inflated stream, so it must be inflated
    header = (b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 64 64 64\nencoding: gzip\n"
              b"byte skip: -1\n\n")
    path = tmp_path / "bomb.nrrd"
    path.write_bytes(header + bomb)
    peak = peak_bytes_while(lambda: raises(
        VolumeTooLargeError, r"gzip data expands past the limit of 8388608 bytes", path,
        max_bytes=8 << 20))
    assert peak < 40 << 20, f"peak memory {peak / 2**20:.0f} MiB: the bomb was inflated"


def test_gzip_nrrd_with_more_than_declared_stops_at_the_declared_size(tmp_path, bomb):
    header = b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 64 64 64\nencoding: gzip\n\n"
    path = tmp_path / "bomb.nrrd"
    path.write_bytes(header + bomb)
    peak = peak_bytes_while(lambda: raises(
        VolumeSizeMismatchError, r"holds more than the 262144 bytes .* refused before inflating", path))
    assert peak < 40 << 20, f"peak memory {peak / 2**20:.0f} MiB: the bomb was inflated"


def test_bzip2_nrrd_bomb_is_refused_while_inflating(tmp_path):
    header = (b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 64 64 64\nencoding: bzip2\n"
              b"byte skip: -1\n\n")
    comp = bz2.BZ2Compressor(9)
    payload = b"".join([comp.compress(bytes(1 << 20)) for _ in range(64)] + [comp.flush()])
    path = tmp_path / "bomb.nrrd"
    path.write_bytes(header + payload)
    peak = peak_bytes_while(lambda: raises(
        VolumeTooLargeError, r"bzip2 data expands past the limit of 4194304 bytes", path, max_bytes=4 << 20))
    assert peak < 30 << 20, f"peak memory {peak / 2**20:.0f} MiB: the bomb was inflated"


def test_nifti_gzip_bomb_is_read_no_further_than_its_header_declares(tmp_path, values):
    header = nib.Nifti1Image(values.T, ras_affine()).header
    bio = io.BytesIO()
    header.write_to(bio)
    prefix = bio.getvalue() + bytes(352 - len(bio.getvalue())) + values.T.tobytes(order="F")
    path = tmp_path / "bomb.nii.gz"
    path.write_bytes(gzip_of_zeros(BOMB_BYTES, prefix))
    vol = {}
    peak = peak_bytes_while(lambda: vol.setdefault("v", read_volume(path)))
    assert_same_volume(vol["v"], values)
    assert peak < 20 << 20, f"peak memory {peak / 2**20:.0f} MiB: inflated past the declared data"


def test_nifti_claiming_more_than_the_byte_limit_is_refused_before_inflating(tmp_path):
    img = nib.Nifti1Image(np.zeros((2, 2, 2), np.float32), np.eye(4))
    img.header.set_data_shape((1024, 1024, 512))
    bio = io.BytesIO()
    img.header.write_to(bio)
    path = tmp_path / "claim.nii.gz"
    path.write_bytes(gzip.compress(bio.getvalue() + bytes(4)))
    raises(VolumeTooLargeError, rf"536870912 voxels .* over the limit of {512 * 512 * 1024} voxels", path)
    raises(VolumeTooLargeError, r"over the limit of 1000 bytes", path, max_bytes=1000,
           max_voxels=2**40)


# --- corrupt files raise VolumeError, never a library's own exception ------------------------------
@pytest.fixture(scope="module")
def good_files(tmp_path_factory, values) -> dict[str, bytes]:
    d = tmp_path_factory.mktemp("good")
    files = {}
    for filename in ["a.npy", "gzip.nrrd", "raw.nrrd", "a.nii", "a.nii.gz"]:
        WRITERS[filename](d / filename, values)
        files[filename] = (d / filename).read_bytes()
    return files


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(["a.npy", "gzip.nrrd", "raw.nrrd", "a.nii", "a.nii.gz"]),
       cut=st.integers(0, 2000), flips=st.lists(st.tuples(st.integers(0, 2000), st.integers(1, 255)),
                                                max_size=4))
def test_corrupt_files_raise_only_volume_errors(good_files, which, cut, flips):
    data = bytearray(good_files[which])
    for pos, xor in flips:
        if pos < len(data):
            data[pos] ^= xor
    data = bytes(data[: len(data) - cut % (len(data) + 1)])
    fmt = detect_format(which)
    try:
        vol = read_volume_bytes(data, fmt, name=which)
    except VolumeError:
        return
    assert vol.values.ndim == 3 and np.all(np.isfinite(vol.values))


# --- the canonical on-disk form --------------------------------------------------------------------
def test_normalised_round_trip_is_exact_and_checked_against_the_hash(tmp_path, values):
    vol = Volume(values, SPACING, ORIGIN)
    path = tmp_path / "jobs" / "volume.npy"
    save_normalised(vol, path)
    back = load_normalised(path, SPACING, ORIGIN, content_hash=vol.content_hash())
    assert_same_volume(back, values)
    assert back.content_hash() == vol.content_hash()
    with pytest.raises(VolumeFormatError, match="damaged"):  # the placement is part of the hash
        load_normalised(path, SPACING, (0.0, 0.0, 0.0), content_hash=vol.content_hash())


def test_normalised_write_replaces_atomically_and_leaves_no_temp(tmp_path, values):
    path = tmp_path / "volume.npy"
    save_normalised(Volume(values), path)
    save_normalised(Volume(values * 2, SPACING, ORIGIN), path)
    assert [p.name for p in tmp_path.iterdir()] == ["volume.npy"]
    assert_same_volume(load_normalised(path, SPACING, ORIGIN), values * 2)


def test_load_normalised_refuses_other_files(tmp_path, values):
    (tmp_path / "x.npy").write_bytes(b"junk")
    with pytest.raises(VolumeFormatError, match="not a normalised volume file"):
        load_normalised(tmp_path / "x.npy")
    np.save(tmp_path / "y.npy", values.astype(np.float64))
    with pytest.raises(VolumeFormatError, match="not a normalised volume file"):
        load_normalised(tmp_path / "y.npy")
    np.save(tmp_path / "z.npy", values[0].astype(np.float32))
    with pytest.raises(VolumeFormatError, match="not a normalised volume file"):
        load_normalised(tmp_path / "z.npy")
    with pytest.raises(VolumeFormatError, match="not a normalised volume file"):
        load_normalised(tmp_path / "missing.npy")


@pytest.mark.parametrize("name", ["out.nrrd", "out.nii", "out.nii.gz"])
def test_written_volume_reads_back_identical(tmp_path, values, name):
    from illumgrid.worker.formats import write_volume

    path = write_volume(Volume(values, SPACING, ORIGIN), tmp_path / name)
    assert_same_volume(read_volume(path), values)


def test_format_aliases_are_accepted(tmp_path, values):
    write_nifti(nib.Nifti1Image)(tmp_path / "a.nii", values)
    path = tmp_path / "upload.bin"
    path.write_bytes((tmp_path / "a.nii").read_bytes())
    assert_same_volume(read_volume(path, fmt="nii"), values)


def test_nifti_without_qform_or_sform_uses_pixdim_unflipped(tmp_path, values):
    img = nib.Nifti1Image(values.T, None)
    img.header.set_zooms(SPACING)
    img.header.set_qform(None, code=0)
    img.header.set_sform(None, code=0)
    path = tmp_path / "method1.nii"
    nib.save(img, str(path))
    assert_same_volume(read_volume(path), values, origin=(0, 0, 0))


def test_nrrd_with_non_finite_space_fields_names_them(tmp_path):
    data = np.arange(24, dtype=np.float32).tobytes()
    for field, value, exc, words in (
            ("space directions", "(nan,0,0) (0,1,0) (0,0,1)", VolumeSpacingError, "space directions"),
            ("space origin", "(0,inf,0)", VolumeError, "space origin")):
        other = "space origin: (0,0,0)" if field == "space directions" else "space directions: (1,0,0) (0,1,0) (0,0,1)"
        header = (f"NRRD0004\ntype: float\ndimension: 3\nsizes: 2 3 4\nspace: right-anterior-superior\n"
                  f"{field}: {value}\n{other}\nencoding: raw\nendian: little\n\n")
        path = tmp_path / f"{field.replace(' ', '_')}.nrrd"
        path.write_bytes(header.encode() + data)
        raises(exc, words, path)
