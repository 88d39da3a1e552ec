"""export: the grid file as VTK ImageData, NRRD and NIfTI, read back with VTK's own XML reader,
pynrrd, nibabel and our own volume readers."""
from __future__ import annotations

import numpy as np
import pytest

from illumgrid.cli.main import main
from illumgrid.worker.formats.export import ExportError, export_nifti, export_nrrd, export_vti
from illumgrid.worker.formats import read_volume
from illumgrid.worker.ruler.accuracy import luminance
from illumgrid.worker.grid import GridSpec, IlluminationGrid
from illumgrid.worker.gridfile import GridFileError, WallSamples, read_grid, write_grid
from illumgrid.worker.scene import SceneSettings, build_scene, wall_points
from illumgrid.worker.volume import Volume

DIMS_XYZ = (5, 4, 3)
ORIGIN = (-1.5, 2.25, 10.0)
SPACING = (0.5, 0.75, 1.25)


@pytest.fixture(scope="module")
def grid_file(tmp_path_factory):
    """A small grid file with distinct random radiance at every point and channel."""
    rng = np.random.default_rng(9)
    W, H, D = DIMS_XYZ
    spec = GridSpec(dims_xyz=DIMS_XYZ, origin=ORIGIN, spacing=SPACING)
    total = rng.uniform(0, 4, (D, H, W, 3))
    grid = IlluminationGrid.from_rgb(total, 0.3 * total, rng.uniform(0, 1, (D, H, W)), spec)
    lo = np.asarray(ORIGIN)
    hi = lo + (np.asarray(DIMS_XYZ) - 1) * SPACING
    scene = build_scene(SceneSettings(), lo, hi)
    mesh = wall_points(scene, 2)
    L = 3
    walls = WallSamples(vertices=mesh.vertices, normals=mesh.normals, albedo=mesh.albedo, faces=mesh.faces,
                        total=np.ones((L,) + mesh.vertices.shape), indirect=np.ones((L,) + mesh.vertices.shape))
    volume = Volume(rng.uniform(0, 1, (7, 6, 9)).astype(np.float32), (0.5, 0.6, 0.7), (-1.5, 2.25, 10.0))
    path = tmp_path_factory.mktemp("export") / "grid.exr"
    write_grid(path, grid, walls, {"method": "test"}, isovalues=np.array([0.2, 0.5, 0.7], np.float32),
               scene_json=scene.to_json(), volume=volume)
    return path


def read_vti(path):
    vtk = pytest.importorskip("vtk", reason="the vtk package (optional extra 'vtk') is needed to read .vti back")
    from vtk.util.numpy_support import vtk_to_numpy

    reader = vtk.vtkXMLImageDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    image = reader.GetOutput()
    assert reader.GetErrorCode() == 0 and image.GetNumberOfPoints() > 0, "VTK could not read the .vti"
    pd, fd = image.GetPointData(), image.GetFieldData()
    arrays = {pd.GetArrayName(i): vtk_to_numpy(pd.GetArray(i)) for i in range(pd.GetNumberOfArrays())}
    fields = {fd.GetArrayName(i): vtk_to_numpy(fd.GetArray(i)) for i in range(fd.GetNumberOfArrays())}
    return image, arrays, fields, pd


def test_vti_read_by_vtk_has_the_grid_values_origin_and_spacing(grid_file, tmp_path):
    out = export_vti(grid_file, tmp_path / "grid.vti")
    image, arrays, fields, pd = read_vti(out)
    g = read_grid(grid_file)
    assert image.GetDimensions() == DIMS_XYZ
    np.testing.assert_allclose(image.GetOrigin(), ORIGIN, rtol=1e-6, err_msg="world origin differs")
    np.testing.assert_allclose(image.GetSpacing(), SPACING, rtol=1e-6, err_msg="spacing differs")
    W, H, D = DIMS_XYZ
    for name, src in (("total", g.grid.total), ("indirect", g.grid.indirect)):
        assert arrays[name].dtype == np.float32 and arrays[name].shape == (W * H * D, 3)
        np.testing.assert_array_equal(arrays[name].reshape(D, H, W, 3), src[..., :3],
                                      err_msg=f"{name} radiance differs from the grid file's")
    np.testing.assert_array_equal(arrays["confidence"].reshape(D, H, W), g.grid.total[..., 3])
    assert pd.GetVectors().GetName() == "total"
    np.testing.assert_allclose(fields["isovalues"], [0.2, 0.5, 0.7], rtol=1e-6)
    np.testing.assert_array_equal(fields["volumeDims"], [9, 6, 7])
    np.testing.assert_allclose(fields["volumeSpacing"], [0.5, 0.6, 0.7], rtol=1e-6)


def test_vti_point_ijk_is_world_origin_plus_ijk_spacing(grid_file, tmp_path):
    image, arrays, _, _ = read_vti(export_vti(grid_file, tmp_path / "grid.vti"))
    g = read_grid(grid_file)
    i, j, k = 3, 1, 2
    pid = image.ComputePointId([i, j, k])
    np.testing.assert_allclose(image.GetPoint(pid), np.asarray(ORIGIN) + np.array([i, j, k]) * SPACING, rtol=1e-6)
    np.testing.assert_array_equal(arrays["total"][pid], g.grid.total[k, j, i, :3],
                                  err_msg="VTK point (i, j, k) should hold grid[k, j, i]")


def test_export_errors_are_typed(grid_file, tmp_path):
    with pytest.raises(ExportError, match="does not exist"):
        export_vti(grid_file, tmp_path / "no" / "such" / "grid.vti")
    with pytest.raises(GridFileError):
        export_vti(tmp_path / "missing.exr", tmp_path / "grid.vti")


def world_of_index(affine: np.ndarray, ijk) -> np.ndarray:
    return (affine @ np.array([*ijk, 1.0]))[:3]


@pytest.mark.parametrize("field", ["indirect", "total"])
def test_nrrd_read_by_pynrrd_holds_the_field_at_its_world_points(grid_file, tmp_path, field):
    import nrrd

    out = export_nrrd(grid_file, tmp_path / "grid.nrrd", field=field)
    data, header = nrrd.read(str(out))  # fastest axis first: (rgb, x, y, z)
    g = read_grid(grid_file)
    src = getattr(g.grid, field)[..., :3]
    W, H, D = DIMS_XYZ
    assert data.shape == (3, W, H, D) and data.dtype == np.float32
    np.testing.assert_array_equal(data.transpose(3, 2, 1, 0), src, err_msg=f"NRRD {field} differs from the grid's")
    assert header["space"] == "right-anterior-superior" and header["kinds"][0] == "RGB-color"
    dirs = header["space directions"]
    assert np.all(np.isnan(dirs[0])), "the RGB axis has no space direction"
    affine = np.eye(4)
    affine[:3, :3], affine[:3, 3] = dirs[1:].T, header["space origin"]
    i, j, k = 3, 1, 2
    np.testing.assert_allclose(world_of_index(affine, (i, j, k)),
                               np.asarray(ORIGIN) + np.array([i, j, k]) * SPACING, rtol=1e-12)
    assert field in header["illumgrid field"]


@pytest.mark.parametrize("suffix", [".nrrd", ".nii.gz"])
def test_luminance_read_by_our_reader_lies_on_the_grid_points(grid_file, tmp_path, suffix):
    write = export_nrrd if suffix == ".nrrd" else export_nifti
    out = write(grid_file, tmp_path / f"lum{suffix}", channels="luminance")
    volume = read_volume(out)
    g = read_grid(grid_file)
    np.testing.assert_allclose(volume.spacing, SPACING, rtol=1e-6, err_msg="spacing read back differs")
    np.testing.assert_allclose(volume.origin, ORIGIN, rtol=1e-6, err_msg="world origin read back differs")
    np.testing.assert_allclose(volume.values, luminance(g.grid.indirect[..., :3]), rtol=1e-6,
                               err_msg="luminance read back (z, y, x) differs from the grid's")


def test_nifti_read_by_nibabel_holds_the_field_at_its_world_points(grid_file, tmp_path):
    import nibabel as nib

    img = nib.load(str(export_nifti(grid_file, tmp_path / "grid.nii.gz", field="total")))
    data = np.asarray(img.dataobj)
    g = read_grid(grid_file)
    W, H, D = DIMS_XYZ
    assert data.shape == (W, H, D, 1, 3) and img.header.get_intent()[0] == "vector"
    assert int(img.header["sform_code"]) == 1 and int(img.header["qform_code"]) == 1
    i, j, k = 4, 2, 1
    np.testing.assert_allclose(world_of_index(img.affine, (i, j, k)),
                               np.asarray(ORIGIN) + np.array([i, j, k]) * SPACING, rtol=1e-6)
    np.testing.assert_allclose(world_of_index(img.header.get_qform(), (i, j, k)),
                               world_of_index(img.affine, (i, j, k)), rtol=1e-6)
    np.testing.assert_array_equal(data[i, j, k, 0], g.grid.total[k, j, i, :3],
                                  err_msg="NIfTI voxel (i, j, k) should hold grid[k, j, i]")
    np.testing.assert_array_equal(data[..., 0, :].transpose(2, 1, 0, 3), g.grid.total[..., :3])


def test_cli_export_writes_every_format_asked_and_names_bad_input(grid_file, tmp_path, capsys):
    outs = [tmp_path / "g.vti", tmp_path / "g.nrrd", tmp_path / "g.nii"]
    assert main(["export", str(grid_file), "--vti", str(outs[0]), "--nrrd", str(outs[1]),
                 "--nifti", str(outs[2]), "--channels", "luminance"]) == 0
    assert all(p.is_file() for p in outs), capsys.readouterr()
    assert read_volume(outs[2]).values.shape == (DIMS_XYZ[2], DIMS_XYZ[1], DIMS_XYZ[0])
    capsys.readouterr()
    assert main(["export", str(grid_file)]) == 2
    assert "at least one of --vti, --nrrd, --nifti" in capsys.readouterr().err
    assert main(["export", str(grid_file), "--nifti", str(tmp_path / "g.nrrd")]) == 2
    assert ".nii or .nii.gz" in capsys.readouterr().err
    assert main(["export", str(grid_file), "--nrrd", str(tmp_path / "no" / "g.nrrd")]) == 2
    assert "does not exist" in capsys.readouterr().err


def png_text_chunks(data: bytes) -> dict[str, str]:
    """The tEXt chunks of a PNG, each one's CRC checked (PNG spec 5.3)."""
    import struct
    import zlib

    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    out, at = {}, 8
    while at < len(data):
        (n,), kind = struct.unpack(">I", data[at:at + 4]), data[at + 4:at + 8]
        body, (crc,) = data[at + 8:at + 8 + n], struct.unpack(">I", data[at + 8 + n:at + 12 + n])
        assert zlib.crc32(kind + body) == crc, f"chunk {kind!r} at byte {at} fails its CRC"
        if kind == b"tEXt":
            key, _, text = body.partition(b"\0")
            out[key.decode("latin-1")] = text.decode("latin-1")
        at += 12 + n
    assert kind == b"IEND", "the PNG does not end with IEND"
    return out


@pytest.mark.browser
def test_viewer_screenshot_names_and_carries_its_isovalue_and_mode(shared_server, browser, tmp_path):
    from PIL import Image

    from tests.kit.support import bake_tiny_job

    with shared_server.client() as c:
        job_id = bake_tiny_job(c, n=16)
    page = browser.new_page(viewport={"width": 400, "height": 300}, accept_downloads=True)
    try:
        page.goto(f"{shared_server.url}/view/{job_id}")
        page.wait_for_selector("body[data-ready='1']", timeout=90_000)
        page.check("input[name=mode][value=grid]")
        page.evaluate("window.illumgrid.setIsovalue(6.25, { until: 'drawn' })")
        size = page.evaluate("[document.getElementById('view').width, document.getElementById('view').height]")
        with page.expect_download(timeout=30_000) as shot:
            page.click("#screenshot")
        download = shot.value
        path = tmp_path / download.suggested_filename
        download.save_as(path)
    finally:
        page.close()
    assert download.suggested_filename == f"illumgrid-{job_id}-iso6.25-grid.png"
    text = png_text_chunks(path.read_bytes())
    assert text == {"isovalue": "6.25", "mode": "grid", "job": job_id, "Software": "illumgrid viewer"}, text
    with Image.open(path) as img:
        assert img.text == text, "PIL reads other metadata than the chunks hold"
        assert list(img.size) == size
        pixels = np.asarray(img.convert("RGB"))
    assert pixels.std() > 1, "the screenshot is blank"
