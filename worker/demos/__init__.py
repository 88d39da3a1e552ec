"""Demo volumes, one per discipline of the paper: medicine, chemistry, biology, astrophysics.

Each demo is synthetic, seeded (the same ``seed`` gives the same volume, bit for bit),
vectorised, and has level sets of rich shape over much of its value range:

- ``head``: an MRI-like phantom (T1-like intensities 0..255) in mm, RAS+: scalp, a bright skull
  shell, CSF, a folded cortex (gyri and deep sulci, an interhemispheric fissure) over white
  matter, two lateral ventricles and a small bright lesion; blurred, with Rician noise.
- ``fluid``: the number density (per sigma^3) of a Lennard-Jones fluid quenched into the
  liquid-vapour coexistence region, from a short molecular-dynamics run in a periodic box
  (reduced units: lengths in sigma): liquid blobs and vapour voids.
- ``neuron``: a branching neuron (soma and tapering dendrites, one axon) as a smooth signed
  distance in micrometres: positive inside the membrane, compressed to about -10 um outside.
- ``pasta``: nuclear pasta in a neutron-star crust, nucleon density in fm^-3 over a box of
  160 fm: gnocchi (spheres, bcc) at the top, then spaghetti (hexagonal rods), a gyroid-like
  waffle network, and lasagna (slabs) at the bottom, blended smoothly, with defects.
- ``folded``: a brain as folded as a T1 MRI at 2 mm, in mm, RAS+: a cortical ribbon of 3.5 mm
  cut by sulci of three depths (up to 20, 12 and 6 mm) whose CSF gaps (1.6-2.4 mm) are
  narrower than a cell of the default 64-point grid, an interhemispheric fissure, white matter
  and two ventricles, within CSF, a dark skull and a bright scalp: nested shells, their top cut
  away so that the light reaches the cortex; partial-volume edges, mild Rician noise.
- ``ct``: a clinical-size CT of head and neck in Hounsfield units (``worker.demos.ct_phantom``):
  512 x 512 x 600 samples of 0.7 x 0.7 x 0.8 mm at its default size, whole numbers within int16.

The physical extent of each demo is fixed; ``size`` sets the number of samples per axis (and so
the spacing), so a small ``size`` is a coarser view of the same object (the folded demo's sulci
close below about 100 samples). The four paper demos and ``folded`` are cubes of ``size``^3
samples; the CT has ``size`` samples along z and 512/600 of that along x and y.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from illumgrid.worker.demos.ct_phantom import make_ct
from illumgrid.worker.volume import Volume

__all__ = ["DEMO_NAMES", "DEMOS", "DemoError", "DemoInfo", "make_demo"]


class DemoError(ValueError):
    """An unknown demo name or an unusable size."""


@dataclass(frozen=True)
class DemoInfo:
    """What a demo shows and in which units."""

    name: str
    discipline: str
    description: str
    world_unit: str
    value_unit: str
    default_size: int = 100
    max_size: int = 512
    file_dtype: str = "float32"
    """The sample type its files are written in (its values are exact in it)."""


DEMOS: dict[str, DemoInfo] = {
    "head": DemoInfo("head", "medicine", "MRI-like head phantom: skull, folded cortex, ventricles, a lesion",
                     "mm", "T1-like intensity (0..255)"),
    "fluid": DemoInfo("fluid", "chemistry", "Lennard-Jones fluid near liquid-vapour coexistence (MD)",
                      "sigma (LJ diameter)", "number density (1/sigma^3)"),
    "neuron": DemoInfo("neuron", "biology", "branching neuron: soma, tapering dendrites, an axon",
                       "um", "signed distance to the membrane (um, positive inside)"),
    "pasta": DemoInfo("pasta", "astrophysics", "nuclear pasta: gnocchi, spaghetti, waffles, lasagna",
                      "fm", "nucleon density (1/fm^3)"),
    "folded": DemoInfo("folded", "medicine", "T1-like brain folded finer than a grid cell: narrow sulci, nested open shells",
                       "mm", "T1-like intensity (0..255)"),
    "ct": DemoInfo("ct", "medicine", "CT-like head and neck: skull, brain, sinuses, jaw, spine, lungs' apices",
                   "mm", "Hounsfield units (air -1000, water 0, bone 300..1500)",
                   default_size=600, max_size=1024, file_dtype="int16"),
}
DEMO_NAMES: tuple[str, ...] = tuple(DEMOS)

MIN_SIZE = 8


def make_demo(name: str, size: int | None = None, seed: int = 0) -> Volume:
    """Build a demo volume of ``size``^3 samples (the CT: ``size`` along z).

    Parameters
    ----------
    name : str
        One of `DEMO_NAMES`: 'head', 'fluid', 'neuron', 'pasta', 'folded', 'ct'.
    size : int, optional
        Samples per axis (8..512; the CT: along z, 8..1024); default the demo's `default_size`.
        The physical extent is fixed, so spacing = extent / size.
    seed : int
        Seed of the random generator; the same (name, size, seed) gives the same volume.

    Returns
    -------
    Volume
        C-order (z, y, x) float32 values; spacing and origin in world xyz, in the demo's
        world unit (see `DEMOS`).

    Raises
    ------
    DemoError
        Unknown name or size out of range.
    """
    if name not in DEMOS:
        raise DemoError(f"unknown demo {name!r}; the demos are {', '.join(DEMO_NAMES)}")
    size = DEMOS[name].default_size if size is None else size
    _check_size(name, size)
    rng = np.random.default_rng(seed)
    builders = {"head": _head, "fluid": _fluid, "neuron": _neuron, "pasta": _pasta, "folded": _folded,
                "ct": make_ct}
    return builders[name](int(size), rng)


def _check_size(name: str, size: int) -> None:
    if not (MIN_SIZE <= int(size) <= DEMOS[name].max_size):
        raise DemoError(f"demo size {size} is out of range {MIN_SIZE}..{DEMOS[name].max_size}")


def _axes(size: int, extent: float, centred: bool = True):
    """Sample positions along one axis and the spacing, for a cube of ``extent`` world units."""
    spacing = extent / size
    coords = (np.arange(size) - (size - 1) / 2) * spacing if centred else np.arange(size) * spacing
    return coords.astype(np.float32), spacing


def _grid(coords: np.ndarray):
    """Broadcastable (z, y, x) world coordinate arrays of shapes (n,1,1), (1,n,1), (1,1,n)."""
    return coords[:, None, None], coords[None, :, None], coords[None, None, :]


# ---------------------------------------------------------------------------------------------
# head: medicine
# ---------------------------------------------------------------------------------------------
def _sphere_waves(n_xyz: np.ndarray, rng, count: int, freq: tuple[float, float]) -> np.ndarray:
    """Random smooth function of unit directions (n, 3): a sum of plane waves, unit variance."""
    k = rng.normal(size=(count, 3))
    k *= (rng.uniform(*freq, size=count) / np.linalg.norm(k, axis=1))[:, None]
    phase = rng.uniform(0, 2 * np.pi, size=count)
    return np.cos(n_xyz @ k.T.astype(np.float32) + phase.astype(np.float32)).sum(axis=1) / np.sqrt(count / 2)


def make_head(size: int, seed: int = 0, *, noise_mm: float | None = None) -> Volume:
    """The head demo at ``size``^3 samples; with `noise_mm`, its blur and scanner noise are fixed in
    world units (the noise drawn on a lattice of that spacing, mm, and interpolated linearly; the
    blur 0.7 of it), so that a larger size samples the same object more finely instead of adding
    noise at every finer voxel (as `make_demo('head', size)`, a scanner's noise, does).
    At size 100 with ``noise_mm=2`` both are the same volume."""
    _check_size("head", size)
    if noise_mm is not None and not noise_mm > 0:
        raise DemoError(f"noise_mm must be > 0, got {noise_mm}")
    return _head(int(size), np.random.default_rng(seed), noise_mm)


def _lattice_noise(rng: np.random.Generator, sigma: float, extent: float, spacing: float,
                   coords: np.ndarray, count: int = 2) -> np.ndarray:
    """`count` fields of normal noise (sigma) drawn on a centred lattice of `spacing` over `extent`
    world units and interpolated linearly at `coords` along each axis: (count, n, n, n) float32."""
    m = max(int(round(extent / spacing)), 2)
    field = rng.normal(0.0, sigma, size=(count, m, m, m)).astype(np.float32)
    u = np.asarray(coords, np.float64) / spacing + (m - 1) / 2
    i0 = np.clip(np.floor(u).astype(int), 0, m - 2)
    t = np.clip(u - i0, 0.0, 1.0).astype(np.float32)
    for axis in (1, 2, 3):
        shape = [1, 1, 1, 1]
        shape[axis] = len(t)
        w = t.reshape(shape)
        field = (1 - w) * np.take(field, i0, axis=axis) + w * np.take(field, i0 + 1, axis=axis)
    return field


def _head(size: int, rng: np.random.Generator, noise_mm: float | None = None) -> Volume:
    coords, sp = _axes(size, 200.0)  # 200 mm field of view, 2 mm voxels at size 100
    z, y, x = _grid(coords)
    z = z - 8.0  # the head sits a little above the centre: room for the skull base

    # head ellipsoid (semi-axes in mm) and the depth below the scalp, approximately in mm
    a, b, c = 74.0, 92.0, 84.0
    rho = np.sqrt((x / a) ** 2 + (y / b) ** 2 + (z / c) ** 2)
    depth = (1.0 - rho) * 80.0

    # cortex: a folded radius, with sulci along the zero lines of a random field on the sphere
    ba, bb, bc = a - 15.0, b - 15.0, c - 16.0
    rb = np.sqrt((x / ba) ** 2 + (y / bb) ** 2 + (z / bc) ** 2) + 1e-6
    nx, nz = x / ba / rb, z / bc / rb
    fissure = np.exp(-((nx / 0.07) ** 2)) * (nz > -0.2)  # between the hemispheres
    base = np.clip(-nz - 0.55, 0, None) * 0.5  # a flatter base
    margin = 1.0 - 0.45 * fissure - base - rb  # > 0 inside the unfolded brain
    # sulci cut up to 0.25 deep, so the folds matter only in that shell: evaluate them there
    shell = (margin > 0) & (margin <= 0.25)
    k, j, i = np.nonzero(shell)
    n = np.stack([x[0, 0, i] / ba, y[0, j, 0] / bb, z[k, 0, 0] / bc], axis=1) / rb[shell][:, None]
    g = _sphere_waves(n, rng, count=24, freq=(9.0, 14.0))
    brain = margin > 0.25
    brain[shell] = margin[shell] > 0.25 * np.exp(-((g / 0.4) ** 2))  # narrow grooves on g = 0
    brain &= depth > 14.0

    # grey matter: the outer 4 mm of brain (true distance, so it lines the sulcal banks)
    depth_brain = ndimage.distance_transform_edt(brain, sampling=sp)
    white = depth_brain > 4.0

    # lateral ventricles: two bent ellipsoids either side of the midline
    bend = z - 10.0 - 0.006 * y**2
    ventricles = np.zeros(brain.shape, dtype=bool)
    for side in (-1.0, 1.0):
        ventricles |= ((x - side * 9.0) / 5.0) ** 2 + (y / 28.0) ** 2 + (bend / 6.0) ** 2 < 1.0

    # a lesion of 5 mm radius somewhere deep in the white matter
    deep = np.flatnonzero((depth_brain > 12.0).ravel() & ~ventricles.ravel())
    k, j, i = np.unravel_index(rng.choice(deep), brain.shape)
    lesion = (x - coords[i]) ** 2 + (y - coords[j]) ** 2 + (z - (coords[k] - 8.0)) ** 2 < 5.0**2

    # T1-like intensities, tissue by tissue (later lines win)
    t1 = np.zeros(brain.shape, dtype=np.float32)
    t1[depth > 0.0] = 95.0  # scalp
    t1[(depth > 5.0) & (depth <= 12.0)] = 150.0  # skull: a bright ring (darker than white matter)
    t1[depth > 12.0] = 28.0  # CSF
    t1[brain] = 110.0  # grey matter
    t1[white & brain] = 190.0
    t1[ventricles & brain] = 26.0
    t1[lesion] = 250.0

    t1 = ndimage.gaussian_filter(t1, sigma=0.7 if noise_mm is None else 0.7 * noise_mm / sp)
    t1 *= 1.0 + 0.08 * x / 100.0 + 0.05 * z / 100.0  # a gentle coil bias field
    if noise_mm is None:  # per voxel, as a scanner's
        noise = rng.normal(0.0, 3.5, size=(2,) + t1.shape).astype(np.float32)
    else:
        noise = _lattice_noise(rng, 3.5, 200.0, noise_mm, coords)
    t1 = np.sqrt((t1 + noise[0]) ** 2 + noise[1] ** 2)  # Rician magnitude noise
    origin = (float(coords[0]), float(coords[0]), float(coords[0]))
    return Volume(values=t1.astype(np.float32), spacing=(sp, sp, sp), origin=origin)


# ---------------------------------------------------------------------------------------------
# folded: medicine, folded as finely as a T1 MRI of the brain at 2 mm
# ---------------------------------------------------------------------------------------------
# sulci: (frequency range on the unit sphere, depth mm, CSF gap mm): primary, secondary, tertiary
_SULCI = (((12.0, 16.0), 20.0, 2.4), ((22.0, 28.0), 12.0, 2.0), ((36.0, 44.0), 6.0, 1.6))
_RIBBON_MM = 3.5  # cortical thickness
_CUT_MM = 25.0  # scalp, skull and CSF end at this height (z above the head's centre)
_T1 = {"scalp": 205.0, "skull": 22.0, "csf": 38.0, "grey": 118.0, "white": 170.0}


def _sphere_waves_with_gradient(n_xyz: np.ndarray, rng, count: int, freq: tuple[float, float]):
    """`_sphere_waves` (float32) and its gradient along the sphere (n, 3), per unit direction."""
    k = rng.normal(size=(count, 3))
    k = (k * (rng.uniform(*freq, size=count) / np.linalg.norm(k, axis=1))[:, None]).astype(np.float32)
    phase = n_xyz @ k.T + rng.uniform(0, 2 * np.pi, size=count).astype(np.float32)
    norm = np.float32(np.sqrt(count / 2))
    grad = -(np.sin(phase) @ k) / norm
    grad -= np.sum(grad * n_xyz, axis=1, keepdims=True) * n_xyz  # tangential part
    return np.cos(phase).sum(axis=1) / norm, grad


def _ellipsoid_radius(n_xyz: np.ndarray, axes: tuple[float, float, float]) -> np.ndarray:
    """Radius (mm) along unit directions (..., 3) of an ellipsoid with semi-axes ``axes`` (mm, xyz)."""
    return 1.0 / np.sqrt(sum((n_xyz[..., i] / a) ** 2 for i, a in enumerate(axes)))


def _partial(phi_mm: np.ndarray, spacing: float) -> np.ndarray:
    """Fraction of a voxel inside a surface at signed distance ``phi_mm`` (positive inside)."""
    return np.clip(0.5 + phi_mm / spacing, 0.0, 1.0).astype(np.float32)


def _folded(size: int, rng: np.random.Generator) -> Volume:
    coords, sp = _axes(size, 200.0)  # 200 mm field of view, 2 mm voxels at size 100
    z, y, x = _grid(coords)
    z = z - 8.0
    p = np.stack(np.broadcast_arrays(x, y, z), axis=-1).reshape(-1, 3).astype(np.float32)
    r = np.linalg.norm(p, axis=1) + 1e-6
    n = p / r[:, None]

    # radial depth (mm) below the scalp's surface and below the brain's unfolded hull
    depth_scalp = _ellipsoid_radius(n, (74.0, 92.0, 84.0)) - r
    lump = _sphere_waves(n, rng, count=12, freq=(2.0, 4.0))
    base = 12.0 * np.clip(-n[:, 2] - 0.6, 0.0, None)  # a flatter base
    depth = _ellipsoid_radius(n, (74.0, 92.0, 84.0)) - 15.0 - 1.5 * (1.0 + np.tanh(lump)) - base - r

    # the brain's signed distance (mm, > 0 inside): the hull less every sulcus, a slot of CSF
    # along the zero line of a random field on the sphere, as deep as a second field allows
    phi = depth.copy()
    deepest = max(d for _, d, _ in _SULCI) + _RIBBON_MM + 2 * sp
    band = np.flatnonzero((depth > -2 * sp) & (depth < deepest))
    nb, rb, db = n[band], r[band], depth[band]
    for freq, sulcus_depth, gap in _SULCI:
        g, grad = _sphere_waves_with_gradient(nb, rng, count=24, freq=freq)
        m = _sphere_waves(nb, rng, count=8, freq=(2.0, 4.0))
        across = rb * g / np.maximum(np.linalg.norm(grad, axis=1), 0.3 * freq[0])  # mm to the zero line
        reach = sulcus_depth * np.clip(0.8 + 0.5 * m, 0.2, 1.0)  # sulci end where m is low
        phi[band] = np.minimum(phi[band], np.maximum(np.abs(across) - gap / 2, db - reach))
    fissure = 40.0 * np.clip((n[:, 2] + 0.35) / 0.3, 0.0, 1.0)  # between the hemispheres, above the base
    phi = np.minimum(phi, np.maximum(np.abs(p[:, 0]) - 1.2, depth - fissure))

    # lateral ventricles: two bent ellipsoids either side of the midline (approximate distance)
    bend = p[:, 2] - 10.0 - 0.006 * p[:, 1] ** 2
    ventricle = np.maximum(*(5.0 * (1.0 - np.sqrt(((p[:, 0] - s * 9.0) / 5.0) ** 2 + (p[:, 1] / 28.0) ** 2
                                                  + (bend / 6.0) ** 2)) for s in (-1.0, 1.0)))

    # T1-like intensities with partial-volume edges, outside in (each layer over the last)
    t1 = np.zeros(r.shape, np.float32)
    # the calvaria is cut away above z = 25 mm: a closed scalp would leave every shell within it
    # in the dark, as an MRI's does not (and a skull-stripped one has none)
    below = _CUT_MM - p[:, 2]
    for tissue, inside in (("scalp", np.minimum(depth_scalp, below)), ("skull", np.minimum(depth_scalp - 5.0, below)),
                           ("csf", np.minimum(depth_scalp - 11.0, below)), ("grey", phi),
                           ("white", phi - _RIBBON_MM), ("csf", ventricle)):
        f = _partial(inside, sp)
        t1 += f * (_T1[tissue] - t1)
    t1 = ndimage.gaussian_filter(t1.reshape((size,) * 3), sigma=0.5)
    t1 *= 1.0 + 0.06 * x / 100.0 + 0.04 * z / 100.0  # a gentle coil bias field
    noise = rng.normal(0.0, 2.5, size=(2,) + t1.shape).astype(np.float32)
    t1 = np.sqrt((t1 + noise[0]) ** 2 + noise[1] ** 2)  # Rician magnitude noise
    origin = (float(coords[0]),) * 3
    return Volume(values=t1.astype(np.float32), spacing=(sp, sp, sp), origin=origin)


# ---------------------------------------------------------------------------------------------
# fluid: chemistry
# ---------------------------------------------------------------------------------------------
_LJ_CUTOFF = 2.5  # sigma


def _lj_forces(pos, box, pairs):
    """Truncated Lennard-Jones forces (reduced units) on all particles from a pair list."""
    i, j = pairs[:, 0], pairs[:, 1]
    d = pos[i] - pos[j]
    d -= box * np.round(d / box)  # minimum image
    r2 = np.einsum("ij,ij->i", d, d)
    inside = r2 < _LJ_CUTOFF**2
    d, r2, i, j = d[inside], r2[inside], i[inside], j[inside]
    inv6 = 1.0 / r2**3
    f = (24.0 * (2.0 * inv6**2 - inv6) / r2)[:, None] * d
    forces = np.zeros_like(pos)
    for axis in range(3):
        forces[:, axis] = np.bincount(i, f[:, axis], len(pos)) - np.bincount(j, f[:, axis], len(pos))
    return forces


def _fluid(size: int, rng: np.random.Generator, n_particles: int = 500, density: float = 0.3,
           temperature: float = 0.7, steps: int = 900, dt: float = 0.005) -> Volume:
    box = (n_particles / density) ** (1.0 / 3.0)  # sigma

    # start on a jittered cubic lattice (no overlaps), hot velocities from Maxwell-Boltzmann
    m = int(np.ceil(n_particles ** (1.0 / 3.0)))
    sites = np.stack(np.meshgrid(*(np.arange(m),) * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = (sites[rng.choice(len(sites), n_particles, replace=False)] + 0.5) * (box / m)
    pos += rng.normal(0.0, 0.05, size=pos.shape)
    vel = rng.normal(0.0, np.sqrt(temperature), size=pos.shape)
    vel -= vel.mean(axis=0)

    skin, rebuild_every = 0.4, 10
    frames = []
    pairs = None
    forces = None
    for step in range(steps):  # velocity Verlet with a Berendsen thermostat
        if step % rebuild_every == 0:
            pos %= box
            pairs = cKDTree(pos, boxsize=box).query_pairs(_LJ_CUTOFF + skin, output_type="ndarray")
            if forces is None:
                forces = _lj_forces(pos, box, pairs)
        vel += 0.5 * dt * forces
        pos += dt * vel
        forces = _lj_forces(pos, box, pairs)
        vel += 0.5 * dt * forces
        t_now = (vel**2).sum() / (3 * n_particles)
        vel *= np.sqrt(1.0 + (dt / 0.1) * (temperature / t_now - 1.0))
        if step >= steps - 100 and step % 10 == 0:
            frames.append(pos % box)  # a short time average smooths the thermal jitter

    # cloud-in-cell deposit on the periodic grid, then a Gaussian splat of 0.5 sigma
    spacing = box / size
    pts = np.concatenate(frames) / spacing
    base = np.floor(pts).astype(np.int64)
    frac = pts - base
    counts = np.zeros(size**3, dtype=np.float64)
    for corner in np.ndindex(2, 2, 2):  # eight corners of the cell, each for all points at once
        w = np.prod(np.where(corner, frac, 1.0 - frac), axis=1)
        idx = (base + corner) % size
        counts += np.bincount((idx[:, 2] * size + idx[:, 1]) * size + idx[:, 0], w, size**3)
    rho = counts.reshape(size, size, size) / (len(frames) * spacing**3)
    rho = ndimage.gaussian_filter(rho, sigma=0.5 / spacing, mode="wrap")
    return Volume(values=rho.astype(np.float32), spacing=(spacing,) * 3, origin=(0.0, 0.0, 0.0))


# ---------------------------------------------------------------------------------------------
# neuron: biology
# ---------------------------------------------------------------------------------------------
def _branch_tree(rng, soma_centre, soma_radius, extent):
    """Centreline points (n, 3) um and radii (n,) of a random dendritic tree and an axon."""
    points, radii = [], []
    n_primary = int(rng.integers(5, 8))
    dirs = rng.normal(size=(n_primary + 1, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # (start, direction, radius, generation, is_axon)
    stack = [(soma_centre + d * soma_radius * 0.8, d, 3.2, 0, False) for d in dirs[:-1]]
    stack.append((soma_centre + dirs[-1] * soma_radius * 0.8, dirs[-1], 1.4, 0, True))
    half = extent / 2
    while stack:
        start, direction, r0, gen, axon = stack.pop()
        n_steps = int(rng.integers(90, 120)) if axon else int(rng.integers(14, 30))
        step = 1.5  # um
        # a persistent random walk of the direction, all steps at once
        wiggle = rng.normal(0.0, 0.06 if axon else 0.15, size=(n_steps, 3)).cumsum(axis=0)
        d = direction + wiggle
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        path = start + np.cumsum(d * step, axis=0)
        r = np.linspace(r0, r0 * (0.9 if axon else 0.85), n_steps)
        keep = np.all(np.abs(path) < half - 2.0, axis=1)  # stay inside the box
        stop = np.argmin(keep) if not keep.all() else n_steps
        points.append(path[:stop])
        radii.append(r[:stop])
        if stop < n_steps or axon or gen >= 4 or r[-1] < 1.0:
            continue
        # bifurcate: two children spread about the parent's last direction
        tip, last = path[-1], d[-1]
        ortho = np.cross(last, rng.normal(size=3))
        ortho /= np.linalg.norm(ortho)
        angle = rng.uniform(0.35, 0.7)
        for sign in (-1.0, 1.0):
            child = np.cos(angle) * last + sign * np.sin(angle) * ortho
            stack.append((tip, child, r[-1] * 0.8, gen + 1, False))
    return np.concatenate(points), np.concatenate(radii)


def _smooth_min(a, b, k):
    """Polynomial smooth minimum: blends two distance fields over a width ``k``."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _neuron(size: int, rng: np.random.Generator) -> Volume:
    extent = 150.0  # um
    coords, sp = _axes(size, extent)
    soma_centre = rng.uniform(-10.0, 10.0, size=3)
    soma_radius = 9.0
    centre_pts, centre_r = _branch_tree(rng, soma_centre, soma_radius, extent)

    # distance to the tubes: for each voxel, min over its nearest centreline points of (d - r)
    far = 12.0  # um: beyond this the exact distance does not matter, it is compressed away
    # only voxels near the centreline need the exact query: find them with a distance transform
    kji = np.clip(np.round((centre_pts[:, ::-1] - coords[0]) / sp).astype(np.int64), 0, size - 1)
    off_tree = np.ones((size, size, size), dtype=bool)
    off_tree[tuple(kji.T)] = False
    radius_at = np.zeros((size, size, size), dtype=np.float32)
    np.maximum.at(radius_at, tuple(kji.T), centre_r.astype(np.float32))
    # far from the tree: distance to the nearest centreline voxel, less its radius
    edt, nearest = ndimage.distance_transform_edt(off_tree, sampling=sp, return_indices=True)
    tube = (edt - radius_at[tuple(nearest)]).astype(np.float32)
    near = edt < far + 4.0 + sp
    k, j, i = np.nonzero(near)
    voxels = np.stack([coords[i], coords[j], coords[k]], axis=1)  # world xyz, um
    dist, idx = cKDTree(centre_pts).query(voxels, k=6, distance_upper_bound=far + 4.0 + 2 * sp)
    found = np.isfinite(dist)
    exact = np.where(found, dist - centre_r[np.minimum(idx, len(centre_r) - 1)], np.inf).min(axis=1)
    tube[near] = np.minimum(exact, tube[near])  # the exact distance where the query found points
    zz, yy, xx = _grid(coords)
    soma = np.sqrt((xx - soma_centre[0]) ** 2 + (yy - soma_centre[1]) ** 2
                   + (zz - soma_centre[2]) ** 2) - soma_radius
    sdf = _smooth_min(tube, soma, k=4.0)

    # distance-like values: linear inside (up to the soma radius), compressed outside
    values = np.where(sdf < 0, -sdf, -10.0 * np.tanh(sdf / 10.0))
    values = ndimage.gaussian_filter(values.astype(np.float32), sigma=0.6)
    origin = (float(coords[0]),) * 3
    return Volume(values=values.astype(np.float32), spacing=(sp, sp, sp), origin=origin)


# ---------------------------------------------------------------------------------------------
# pasta: astrophysics
# ---------------------------------------------------------------------------------------------
def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _pasta(size: int, rng: np.random.Generator) -> Volume:
    extent = 160.0  # fm
    coords, sp = _axes(size, extent)
    z, y, x = _grid(coords)
    x, y, z = np.broadcast_arrays(x, y, z)
    p = np.stack([x, y, z]).astype(np.float32)  # (3, n, n, n) world xyz, fm

    # defects: a smooth random displacement of a few fm
    warp = np.zeros_like(p)
    for _ in range(6):
        k = rng.normal(size=3) * (2 * np.pi / 70.0)
        amp = rng.normal(size=3) * 1.6
        warp += amp[:, None, None, None] * np.cos(np.tensordot(k, p, axes=1) + rng.uniform(0, 2 * np.pi))
    p = p + warp

    period = 26.0  # fm, lattice scale of the pasta
    kk = 2 * np.pi / period

    def rotated(r):
        return np.tensordot(r, p, axes=1)

    # each phase as a field that is 0 on the nuclear surface, > 0 inside nuclear matter, ~[-1, 1]
    q = rotated(_random_rotation(rng)) * kk
    gnocchi = (np.cos(q[0]) * np.cos(q[1]) + np.cos(q[1]) * np.cos(q[2])
               + np.cos(q[2]) * np.cos(q[0]) - 1.1) / 1.9  # spheres on a bcc lattice
    axis_rot = _random_rotation(rng)
    q = rotated(axis_rot) * (kk * 2 / np.sqrt(3))
    spaghetti = sum(np.cos(q[0] * np.cos(t) + q[1] * np.sin(t))
                    for t in (0.0, 2 * np.pi / 3, 4 * np.pi / 3))  # hexagonal rods along q[2]
    spaghetti = (spaghetti - 0.9) / 2.1
    q = rotated(_random_rotation(rng)) * kk
    waffle = (np.sin(q[0]) * np.cos(q[1]) + np.sin(q[1]) * np.cos(q[2])
              + np.sin(q[2]) * np.cos(q[0])) / 1.5  # a gyroid-like network
    normal = rng.normal(size=3) * 0.25 + np.array([0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal)
    lasagna = np.cos(np.tensordot(normal, p, axes=1) * kk * 0.8)  # slabs

    # deeper (lower z) is denser: lasagna at the bottom, gnocchi at the top, blended smoothly
    zone_centres = np.array([60.0, 20.0, -20.0, -60.0])  # gnocchi, spaghetti, waffle, lasagna
    w = np.exp(-(((z[None] - zone_centres[:, None, None, None]) / 22.0) ** 2))
    w /= w.sum(axis=0, keepdims=True)
    f = w[0] * gnocchi + w[1] * spaghetti + w[2] * waffle + w[3] * lasagna
    f += ndimage.gaussian_filter(rng.normal(0, 1, size=f.shape).astype(np.float32), 1.5) * 0.15

    rho_gas, rho_nuclear = 0.01, 0.08  # fm^-3: drip neutrons and nuclear matter
    rho = rho_gas + (rho_nuclear - rho_gas) / (1.0 + np.exp(-f / 0.3))
    origin = (float(coords[0]),) * 3
    return Volume(values=rho.astype(np.float32), spacing=(sp, sp, sp), origin=origin)
