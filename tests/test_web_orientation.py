"""The viewer shows each format's volume where its placement rules put it in the world.

An asymmetric phantom, three balls of different sizes, one toward the patient's left (-x in RAS+),
one toward the head (+z) and a small marker anterior (+y), is written as a DICOM series
(pydicom, a standard axial CT zipped), a NIfTI (nibabel, stored left-to-right flipped as FSL
writes it), an OME-TIFF (tifffile) and an OME-Zarr (zarr, zipped). Each file goes through the
start page in Chromium to a real server, is baked, and opens in the viewer; there, with the walls
off, each ball must cover the pixels its world centre projects to (`illumgrid.project`) and leave
its mirror image through the volume's centre uncovered, the box must be centred on the volume's
world centre, and the DICOM and the NIfTI must give the same picture.
"""
from __future__ import annotations

import io
import json
import shutil
import zipfile
from pathlib import Path

import nibabel as nib
import numpy as np
import pydicom
import pytest

from tests.kit.samples import write_dicom_series, write_ome_tiff, write_ome_zarr
from tests.kit.servers import start_server
from illumgrid.worker.volume import Volume
from tests.kit.support import TINY_SETTINGS, open_page

pytestmark = pytest.mark.browser

DIMS_XYZ = (24, 20, 22)
SPACING = (1.25, 1.1, 1.4)        # mm (the microscopy files: µm)
ORIGIN = (-14.0, 8.0, 30.0)       # RAS+ mm of the first sample; an OME-TIFF has none (0, 0, 0)
ISO = 1000.0                      # each ball's surface: its radius from its centre
SETTINGS = {**TINY_SETTINGS, "isovalues": {"method": "explicit", "values": [ISO, 1400.0]}}
# name: (axis, side, radius mm): centre = volume centre + side * 0.6 * half extent along axis
BALLS = {"left": (0, -1, 4.0), "head": (2, +1, 3.5), "anterior": (1, +1, 2.5)}
# One camera (radians about the box centre) from behind the patient's left, a little above:
# every ball and every mirror image of one lands on its own part of the picture.
CAMERA = {"azimuth": -0.8, "elevation": 0.2}
WIDTH, HEIGHT = 200, 150


def ball_centres(origin) -> dict[str, np.ndarray]:
    """World centres of the balls in a volume whose first sample is at `origin`."""
    half = (np.asarray(DIMS_XYZ) - 1) * SPACING / 2
    centre = np.asarray(origin) + half
    out = {}
    for name, (axis, side, _) in BALLS.items():
        out[name] = centre.copy()
        out[name][axis] += side * 0.6 * half[axis]
    return out


def phantom(origin) -> Volume:
    """The balls, 2000 at their centres, ISO at their radius, 0 at twice it (whole numbers)."""
    x, y, z = (o + np.arange(n) * s for o, n, s in zip(origin, DIMS_XYZ, SPACING))
    z, y, x = np.meshgrid(z, y, x, indexing="ij")
    values = np.zeros(z.shape)
    for name, c in ball_centres(origin).items():
        r = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2)
        values = np.maximum(values, ISO * np.clip(2 - r / BALLS[name][2], 0, 2))
    return Volume(np.rint(values), SPACING, origin)


def zipped(folder: Path) -> Path:
    """The folder zipped as a desktop zips it, the folder itself its top entry."""
    return Path(shutil.make_archive(str(folder), "zip", root_dir=folder.parent, base_dir=folder.name))


def write_nifti_las(volume: Volume, path: Path) -> Path:
    """NIfTI with x stored from the patient's right to left (affine's x step negative)."""
    affine = np.diag([-SPACING[0], SPACING[1], SPACING[2], 1.0])
    affine[:3, 3] = (volume.origin[0] + (DIMS_XYZ[0] - 1) * SPACING[0], *volume.origin[1:])
    nib.save(nib.Nifti1Image(volume.values.T[::-1].astype(np.int16), affine), str(path))
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, tuple[Path, tuple]]:
    """Each format's file of the phantom and the world origin it must be placed at."""
    tmp = tmp_path_factory.mktemp("orientation")
    medical, microscopy = phantom(ORIGIN), phantom((0.0, 0.0, 0.0))
    return {
        "dicom": (zipped(write_dicom_series(medical, tmp / "phantom-ct")), ORIGIN),
        "nifti": (write_nifti_las(medical, tmp / "phantom.nii.gz"), ORIGIN),
        "tiff": (write_ome_tiff(microscopy, tmp / "phantom.ome.tif"), (0.0, 0.0, 0.0)),
        "omezarr": (zipped(write_ome_zarr(medical, tmp / "phantom.zarr", levels=2, chunks=(8, 8, 8))), ORIGIN),
    }


def test_dicom_files_put_the_left_ball_at_the_patients_left(files):
    """The DICOM as written, read by the standard's own rule (PS3.3 C.7.6.2.1.1): pixel (r, c)
    lies at ImagePositionPatient + c * row direction * PixelSpacing[1] + r * column direction *
    PixelSpacing[0], in LPS+ (+x the patient's left)."""
    with zipfile.ZipFile(files["dicom"][0]) as z:
        slices = [pydicom.dcmread(io.BytesIO(z.read(n))) for n in z.namelist() if n.endswith(".dcm")]
    left = ball_centres(ORIGIN)["left"]
    ds = min(slices, key=lambda s: abs(float(s.ImagePositionPatient[2]) - left[2]))
    hu = ds.pixel_array * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    ipp, iop = np.asarray(ds.ImagePositionPatient, float), np.asarray(ds.ImageOrientationPatient, float)
    r, c = np.mgrid[0:ds.Rows, 0:ds.Columns]
    lps = (ipp + c[..., None] * iop[:3] * float(ds.PixelSpacing[1])
           + r[..., None] * iop[3:] * float(ds.PixelSpacing[0]))
    mirror = mirrored({"left": left}, ORIGIN)["left"]
    at = lambda ras: hu.flat[np.argmin(np.linalg.norm(lps - ras * (-1, -1, 1), axis=-1))]
    assert at(left) > 1.5 * ISO and at(mirror) == 0, \
        f"the left ball should be at LPS x = {-left[0]:.1f}: {at(left):.0f} HU there, {at(mirror):.0f} at its mirror"


@pytest.fixture(scope="module")
def baked(files, browser, tmp_path_factory) -> dict:
    """Each file picked on the start page and baked: the server's URL and, by format, the job id the
    page opened the viewer of once the bake was done."""
    server = start_server(tmp_path_factory.mktemp("orientation-server") / "data", workers=2)
    pages = {}
    try:
        for fmt, (path, _) in files.items():
            page = browser.new_page()
            # The start page's own visit to the viewer gets an empty page: four viewers drawing at
            # once would starve the machine; `viewed` opens each for real, one at a time.
            page.route("**/view/*", lambda route: route.fulfill(body="<title>viewer</title>", content_type="text/html"))
            page.goto(f"{server.url}/")
            page.wait_for_selector("body[data-ready='1']", timeout=15_000)
            page.set_input_files("#file", str(path))
            page.click("details summary")
            page.fill("#settings", json.dumps(SETTINGS))
            page.click("#submit")
            pages[fmt] = page
        jobs = {}
        for fmt, page in pages.items():
            page.wait_for_url("**/view/*", timeout=90_000)
            jobs[fmt] = page.url.rsplit("/view/", 1)[1]
        yield {"url": server.url, "jobs": jobs}
    finally:
        for page in pages.values():
            page.close()
        server.stop()


def test_start_page_lists_each_format_baked_with_its_size(baked, files, browser):
    page = browser.new_page()
    try:
        page.goto(f"{baked['url']}/")
        rows = {}
        for fmt, job_id in baked["jobs"].items():
            row = page.locator(f"tr[data-job='{job_id}'][data-state='done']")
            row.wait_for(timeout=15_000)
            rows[fmt] = row.locator("td").all_inner_texts()
    finally:
        page.close()
    for fmt, cells in rows.items():
        assert files[fmt][0].name in cells[0] and "24×20×22" in cells[3], f"{fmt}: {cells}"


def mirrored(centres: dict[str, np.ndarray], origin) -> dict[str, np.ndarray]:
    """Each ball's centre reflected through the volume's centre along the ball's own axis."""
    middle = np.asarray(origin) + (np.asarray(DIMS_XYZ) - 1) * SPACING / 2
    out = {}
    for name, c in centres.items():
        axis = BALLS[name][0]
        out[name] = c.copy()
        out[name][axis] = 2 * middle[axis] - c[axis]
    return out


def viewed(browser, url: str, job_id: str, origin) -> dict:
    """The job's viewer at ISO from CAMERA, walls off: its coverage picture, the pixels each ball's
    centre and its mirror image project to, the box the page draws, and console errors."""
    centres = ball_centres(origin)
    points = [p.tolist() for p in (*centres.values(), *mirrored(centres, origin).values())]
    page, errors = open_page(browser, f"{url}/view/{job_id}?frames=1")
    try:
        page.add_style_tag(content=f"#view {{ width: {WIDTH}px !important; height: {HEIGHT}px !important; }}")
        page.wait_for_selector("body[data-ready='1']", timeout=60_000)
        page.evaluate("(c) => window.illumgrid.setIsovalue(c)", ISO)
        page.evaluate("window.illumgrid.setOptions({ walls: false, specular: false })")
        page.evaluate("(c) => window.illumgrid.setCamera(c)", CAMERA)
        page.evaluate("window.illumgrid.converged()")
        f = page.evaluate("window.illumgrid.readFrame()")
        xy = np.asarray(page.evaluate("(p) => window.illumgrid.project(p)", points))
        return {"coverage": np.asarray(f["coverage"]).reshape(f["height"], f["width"]),
                "at": dict(zip(BALLS, xy[:len(BALLS)])), "mirror": dict(zip(BALLS, xy[len(BALLS):])),
                "bounds": page.evaluate("window.illumgrid.state().bounds"), "errors": errors}
    finally:
        page.close()


def covered(coverage: np.ndarray, xy, radius: int = 2) -> float:
    """Mean coverage of the pixels within `radius` of canvas point `xy` (CSS px = frame px here)."""
    x, y = np.round(xy).astype(int)
    return float(coverage[max(y - radius, 0):y + radius + 1, max(x - radius, 0):x + radius + 1].mean())


@pytest.fixture(scope="module")
def views(baked, files, browser) -> dict[str, dict]:
    return {fmt: viewed(browser, baked["url"], job_id, files[fmt][1]) for fmt, job_id in baked["jobs"].items()}


@pytest.mark.parametrize("fmt", ["dicom", "nifti", "tiff", "omezarr"])
def test_viewer_shows_each_ball_where_the_format_places_it(views, files, fmt):
    seen = views[fmt]
    origin = files[fmt][1]
    middle = np.asarray(origin) + (np.asarray(DIMS_XYZ) - 1) * SPACING / 2
    box = (np.asarray(seen["bounds"]["lo"]) + seen["bounds"]["hi"]) / 2
    np.testing.assert_allclose(box, middle, atol=1e-3, err_msg=f"{fmt}: the box is not centred on the volume")
    coverage = seen["coverage"]
    assert coverage.shape == (HEIGHT, WIDTH), coverage.shape
    for name in BALLS:
        at, mirror = covered(coverage, seen["at"][name]), covered(coverage, seen["mirror"][name])
        assert at > 0.9 and mirror < 0.1, (
            f"{fmt}: the {name} ball should cover its world centre's pixels and leave its mirror "
            f"image's empty; covered {at:.2f} there and {mirror:.2f} at the mirror")
    assert not seen["errors"], seen["errors"]


def test_dicom_and_nifti_of_one_phantom_look_the_same(views):
    dicom, nifti = views["dicom"], views["nifti"]
    np.testing.assert_allclose(dicom["bounds"]["lo"], nifti["bounds"]["lo"], atol=1e-4)
    np.testing.assert_allclose(dicom["bounds"]["hi"], nifti["bounds"]["hi"], atol=1e-4)
    a, b = dicom["coverage"], nifti["coverage"]
    assert 0.01 < a.mean() < 0.5, f"the balls cover {a.mean():.1%} of the picture"
    assert np.abs(a - b).mean() < 0.002, f"the DICOM's picture and the NIfTI's differ on {np.abs(a - b).mean():.2%}"
