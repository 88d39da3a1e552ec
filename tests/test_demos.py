"""Demo volumes: reproducible, of the requested size, finite, with level sets worth baking."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from skimage.measure import marching_cubes, mesh_surface_area

from illumgrid.worker.demos import DEMO_NAMES, DEMOS, DemoError, make_demo, make_head
from illumgrid.worker.formats import validate_volume
from illumgrid.worker.ruler.accuracy import held_out_isovalues
from illumgrid.worker.grid import grid_spec_for
from illumgrid.worker.levelset import extract_level_set

SIZE = 48
EXTENT = {"head": 200.0, "fluid": (500 / 0.3) ** (1 / 3), "neuron": 150.0, "pasta": 160.0, "folded": 200.0}
CUBES = tuple(EXTENT)  # the paper's four disciplines and the folded brain, cubes of SIZE^3 samples


@pytest.fixture(scope="module")
def demos() -> dict:
    return {name: make_demo(name, size=SIZE, seed=0) for name in CUBES}


def faces_at(values: np.ndarray, fraction: float) -> int:
    """Triangle count of the level set at ``fraction`` of the way from the minimum to the maximum."""
    lo, hi = float(values.min()), float(values.max())
    _, faces, _, _ = marching_cubes(values, lo + fraction * (hi - lo))
    return len(faces)


def test_every_discipline_of_the_paper_has_a_demo():
    assert set(DEMO_NAMES) == set(CUBES) | {"ct"}
    assert {DEMOS[n].discipline for n in CUBES} == {"medicine", "chemistry", "biology", "astrophysics"}
    assert DEMOS["folded"].discipline == "medicine"


@pytest.mark.parametrize("name", CUBES)
def test_demo_has_the_requested_size_and_finite_float32_values(demos, name):
    vol = demos[name]
    assert vol.values.shape == (SIZE, SIZE, SIZE)
    assert vol.values.dtype == np.float32 and vol.values.flags.c_contiguous
    assert np.all(np.isfinite(vol.values)), f"{name} has non-finite values"
    validate_volume(vol.values, vol.spacing, vol.origin)  # what an upload would have to pass


@pytest.mark.parametrize("name", CUBES)
def test_demo_keeps_its_physical_extent_whatever_the_size(demos, name):
    vol = demos[name]
    np.testing.assert_allclose(np.asarray(vol.spacing) * SIZE, EXTENT[name], rtol=1e-6,
                               err_msg=f"{name}: spacing x size should be the fixed extent")


@pytest.mark.parametrize("name", CUBES)
def test_demo_is_deterministic_for_a_seed_and_varies_with_it(demos, name):
    again = make_demo(name, size=SIZE, seed=0)
    assert np.array_equal(again.values, demos[name].values), f"{name} differs for the same seed"
    assert again.spacing == demos[name].spacing and again.origin == demos[name].origin
    other = make_demo(name, size=SIZE, seed=1)
    assert not np.array_equal(other.values, demos[name].values), f"{name} ignores its seed"


@pytest.mark.parametrize("name", CUBES)
def test_mid_range_level_set_is_not_empty(demos, name):
    assert faces_at(demos[name].values, 0.5) > 1000, f"{name}: the mid-range level set is (nearly) empty"


@pytest.mark.parametrize("name", CUBES)
def test_level_sets_exist_over_most_of_the_value_range(demos, name):
    counts = {q: faces_at(demos[name].values, q) for q in (0.2, 0.35, 0.5, 0.65, 0.8)}
    assert all(n >= 100 for n in counts.values()), f"{name}: triangles per level {counts}"


def test_fluid_density_integrates_to_the_particle_count(demos):
    vol = demos["fluid"]
    particles = float(vol.values.sum(dtype=np.float64)) * np.prod(vol.spacing)
    assert particles == pytest.approx(500, rel=1e-4), "the density splat should conserve particles"
    assert vol.values.min() >= 0


def test_fluid_has_liquid_and_vapour(demos):
    rho = demos["fluid"].values
    assert np.mean(rho < 0.05) > 0.1, "no vapour voids"
    assert np.mean(rho > 0.5) > 0.05, "no liquid blobs"


def test_head_has_dark_air_a_bright_lesion_and_mri_like_intensities(demos):
    t1 = demos["head"].values
    assert t1.min() >= 0 and 200 < t1.max() < 300
    assert np.median(t1[:, :3, :]) < 15, "the air in front of the face should be dark"


def test_neuron_is_positive_inside_and_negative_outside(demos):
    d = demos["neuron"].values
    inside = np.mean(d > 0)
    assert 0.0005 < inside < 0.2, f"{inside:.3%} of the box inside the neuron"
    assert d[0, 0, 0] < -5, "a box corner should be far outside"


def test_pasta_density_lies_between_gas_and_nuclear_matter(demos):
    rho = demos["pasta"].values
    assert 0.01 <= rho.min() and rho.max() <= 0.08
    top, bottom = rho[-8:], rho[:8]
    assert bottom.mean() > top.mean(), "the deeper layer (lasagna) should be denser than gnocchi"


@pytest.fixture(scope="module")
def at_100() -> dict:
    """The folded demo and the head at their default size (the folded one's sulci need it)."""
    return {name: make_demo(name, size=100, seed=0) for name in ("folded", "head")}


def pial_isovalue(values: np.ndarray) -> float:
    """The lower mid-range held-out isovalue of the benchmarks (35 % of the range): the folded
    demo's CSF-grey boundary."""
    return float(held_out_isovalues(float(values.min()), float(values.max()))[1])


def test_folded_pial_surface_has_over_2_5_times_the_area_of_a_sphere_of_its_volume(at_100):
    vol = at_100["folded"]
    c, sp = pial_isovalue(vol.values), vol.spacing[0]
    labels, _ = ndimage.label(vol.values > c)
    brain = labels == labels[tuple(s // 2 for s in labels.shape)]  # the component at the centre
    only = np.where(ndimage.binary_dilation(brain, iterations=2), vol.values, vol.values.min())
    verts, faces, _, _ = marching_cubes(only, c, spacing=(sp,) * 3)
    area, volume = mesh_surface_area(verts, faces), brain.sum() * sp**3
    ratio = area / (36 * np.pi * volume**2) ** (1 / 3)
    # measured: 3.6 (1.71e5 mm^2 around 9.6e5 mm^3); a human brain's pial surface is ~3.5 times
    assert 0.6e6 < volume < 1.4e6 and ratio > 2.5, f"area {ratio:.2f} x a sphere's, volume {volume:.3g} mm^3"


def opposite_facing_cells(vol) -> float:
    """Fraction of the default grid's cells crossed by the pial level set that hold vertices whose
    normals face opposite ways (n . n0 < -0.5 against the cell's first vertex): two sheets within
    one cell."""
    ls = extract_level_set(vol, pial_isovalue(vol.values))
    spec = grid_spec_for(vol)  # the default grid: 64 points along the longest axis
    (w, h, _), cell = spec.dims_xyz, np.floor((ls.vertices - spec.origin) / spec.spacing).astype(np.int64)
    key = (cell[:, 2] * h + cell[:, 1]) * w + cell[:, 0]
    order = np.argsort(key, kind="stable")
    key, normals = key[order], ls.normals[order].astype(np.float64)
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    first = np.repeat(normals[start], np.diff(np.r_[start, key.size]), axis=0)
    return float(np.mean(np.minimum.reduceat(np.sum(normals * first, axis=1), start) < -0.5))


def test_folded_has_sheets_closer_than_a_cell_of_the_default_grid(at_100):
    folded, head = (opposite_facing_cells(at_100[n]) for n in ("folded", "head"))
    # measured: 7.6 % of the crossed cells against the head's 1.0 %
    assert folded > 0.05 and folded > 4 * head, f"two sheets in {folded:.1%} of cells (head {head:.1%})"


def test_folded_rays_from_the_centre_cross_nested_shells_with_t1_contrast(at_100):
    vol = at_100["folded"]
    t1, c = vol.values, pial_isovalue(vol.values)
    k, j, i = np.round(vol.world_to_index(np.array([[0.0, 0.0, 8.0]]))[0]).astype(int)
    sideways = [t1[k, j, i:], t1[k, j, i::-1], t1[k, j:, i + 20], t1[k, j::-1, i + 20]]
    crossings = [int(np.count_nonzero(np.diff(np.sign(r - c)))) for r in sideways]
    # brain (pial surface), inside and outside of the scalp: at least three shells on every ray
    assert min(crossings) >= 3, f"crossings of the level set {c:.0f} along four rays: {crossings}"
    for r in sideways:
        scalp = np.flatnonzero(r > 175)[-1]  # the bright scalp, the last thing before the air
        skull = int(np.argmin(r[scalp - 6:scalp])) + scalp - 6
        assert r[scalp + 3:].max() < 25 and r[skull] < 40, f"air {r[scalp + 3:].max():.0f}, skull {r[skull]:.0f}"
    up = t1[k:, j, i + 8]  # 16 mm right of the fissure; the top is cut away: the cortex meets the air
    top = np.flatnonzero(up > c)[-1]
    assert top < len(up) - 5 and up[top + 4:].max() < 25, f"above the brain: {up[top:].round()}"
    white = np.median(t1[k - 3:k + 4, j - 3:j + 4, i + 12:i + 16])  # 24-32 mm right of the centre
    ventricles = vol.sample_trilinear(np.array([[-9.0, 0.0, 18.0], [9.0, 0.0, 18.0]]))
    assert white > 150 and ventricles.max() < 60, f"white matter {white:.0f}, ventricles {ventricles}"


def test_ct_is_clinical_sized_int16_hounsfield_units_with_a_skull_around_soft_tissue():
    from illumgrid.worker.demos.ct_phantom import ct_shape_xyz

    assert ct_shape_xyz(600) == (512, 512, 600)
    vol = make_demo("ct", size=120)
    hu = vol.values
    assert vol.shape_xyz == ct_shape_xyz(120) and np.allclose(np.asarray(vol.spacing) * vol.shape_xyz, (358.4, 358.4, 480))
    assert np.array_equal(hu, hu.astype(np.int16)), "CT values should be whole HU within int16"
    assert hu.min() >= -1024 and 1500 < hu.max() <= 3071
    air = hu[:, :3, :]  # in front of the face, past the table
    assert abs(np.median(air) + 1000) < 5 and 8 < air.std() < 25, "air should read -1000 HU with noise"
    fractions = {name: np.mean((hu > lo) & (hu < hi)) for name, lo, hi in
                 (("air", -1100, -900), ("fat", -160, -40), ("soft", -10, 90), ("bone", 300, 3000))}
    assert fractions["air"] > 0.5 and all(f > 0.003 for f in fractions.values()), fractions
    # a ray up from the brain's centre meets soft tissue, then bone (the skull), then air
    k, j, i = np.round(vol.world_to_index(np.array([[0.0, 0.0, 120.0]]))[0]).astype(int)
    column = hu[k:, j, i]
    bone = np.flatnonzero(column > 300)
    assert 0 < hu[k, j, i] < 60 and bone.size and np.all(column[bone[-1] + 3:] < -900), column


def test_demo_volume_cli_writes_the_ct_as_int16_with_its_spacing(tmp_path):
    import nibabel as nib

    from illumgrid.cli.main import main

    out = tmp_path / "ct.nii"
    assert main(["demo-volume", "ct", "--size", "40", "-o", str(out)]) == 0
    img = nib.load(out)
    assert img.get_data_dtype() == np.int16 and img.shape == (34, 34, 40)
    np.testing.assert_allclose(img.header.get_zooms(), (358.4 / 34, 358.4 / 34, 12.0), rtol=1e-5)


@pytest.mark.parametrize("kwargs, match", [({"name": "brain"}, "unknown demo 'brain'"),
                                           ({"name": "head", "size": 4}, "size 4 is out of range"),
                                           ({"name": "head", "size": 600}, "out of range 8..512")])
def test_bad_demo_requests_raise_demo_error(kwargs, match):
    with pytest.raises(DemoError, match=match):
        make_demo(**kwargs)


def _area(volume, isovalue: float) -> float:
    ls = extract_level_set(volume, isovalue)
    return float(mesh_surface_area(ls.vertices, ls.faces))


def test_head_with_noise_fixed_in_mm_is_the_same_object_at_every_size():
    """`make_head(noise_mm=...)` draws its noise on a world lattice: a finer volume keeps the level
    sets' area (within 6 %), where the scanner's per-voxel noise roughens them (+15 % and more)."""
    lattice = 200.0 / 32
    np.testing.assert_allclose(make_head(32, noise_mm=lattice).values, make_demo("head", 32).values, atol=1e-3)
    for c in (92.0, 158.0):
        fixed = _area(make_head(96, noise_mm=lattice), c) / _area(make_head(64, noise_mm=lattice), c)
        assert abs(fixed - 1) <= 0.06, f"at c = {c} the fixed-noise head's area changes {fixed - 1:+.1%} from 64^3 to 96^3"
    per_voxel = _area(make_demo("head", 96), 158.0) / _area(make_demo("head", 64), 158.0)
    assert per_voxel >= 1.15, f"the per-voxel noise should roughen the level set, its area changes {per_voxel - 1:+.1%}"
    with pytest.raises(DemoError, match="noise_mm must be > 0"):
        make_head(32, noise_mm=0.0)
