"""The ruler's residuals: the path tracer against closed forms and an independent estimator.

    .venv/bin/python benchmarks/ruler.py [--scale 1.0] [--patches 20,40]

Prints, per case and channel, the tracer's relative deviation from the answer that shares none of
its code (`worker.ruler.closed_forms`, `worker.ruler.radiosity`) with its standard error, at sample counts
far above the tests'. `--scale` multiplies every sample count.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from illumgrid.worker.ruler.accuracy import luminance, luminance_stderr
from illumgrid.worker.ruler.closed_forms import EmissiveSphere, LitPlate, SphericalCavity, rectangle_irradiance
from illumgrid.worker.ruler.radiosity import solve_box
from illumgrid.worker.scene import Material, SceneSettings, build_scene, scene_geometry, wall_points
from illumgrid.worker.transport import TransportSettings, estimate_radiance


def row(case: str, quantity: str, got: np.ndarray, stderr: np.ndarray, expected: np.ndarray) -> None:
    """Print the mean relative deviation and its standard error, per RGB channel."""
    cells = []
    for c in range(3):
        bias = got[:, c].mean() / expected[:, c].mean() - 1
        sigma = np.sqrt(np.sum(np.square(stderr[:, c]))) / len(got) / expected[:, c].mean()
        cells.append(f"{100 * bias:+7.3f} +- {100 * sigma:5.3f}")
    print(f"{case:40s} {quantity:9s} " + "   ".join(cells))


def cavity(scale: float) -> None:
    cav = SphericalCavity()
    tri, geometry = cav.triangles(), cav.geometry()
    rng = np.random.default_rng(1)
    x, n = cav.wall_samples(2000, rng)
    est = estimate_radiance(geometry, x, n, Material(albedo=cav.albedo), samples=int(2048 * scale), rng=rng)
    direct = cav.direct(x, n)
    lit = direct[:, 0] > 0
    row("spherical cavity", "direct", est.direct[lit], est.direct_stderr[lit], direct[lit])
    row("spherical cavity", "indirect", est.indirect, est.indirect_stderr,
        np.broadcast_to(cav.indirect(tri), est.indirect.shape))
    row("spherical cavity", "total", est.total[lit], np.hypot(est.direct_stderr, est.indirect_stderr)[lit],
        (direct + cav.indirect(tri))[lit])


def plate(scale: float) -> None:
    plate = LitPlate()
    x = np.array([[0.0, 0.0, 0.5], [0.3, -0.2, 0.4], [-0.2, 0.1, 0.8], [0.1, 0.2, 0.3]])
    n = np.array([[0, 0, -1.0], [0.1, 0.1, -1.0], [-0.2, 0.0, -1.0], [0.0, 0.15, -1.0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    est = estimate_radiance(plate.geometry(), x, n, Material(albedo=(0.8,) * 3), samples=int(scale * (1 << 20)),
                            rng=np.random.default_rng(2))
    expected = np.repeat((0.8 / np.pi * plate.one_bounce(x, n))[:, None], 3, axis=1)
    for i in range(len(x)):
        row(f"one bounce off a plate, point {i}", "indirect", est.indirect[i:i + 1], est.indirect_stderr[i:i + 1],
            expected[i:i + 1])


def slab_and_emitter(scale: float) -> None:
    slab = LitPlate(albedo=(0.5, 0.4, 0.3), transmission=(0.3, 0.2, 0.1), light_side=0.6, light_height=1.0,
                    light_radiance=10.0)
    x = np.c_[np.random.default_rng(0).uniform(-0.9, 0.9, (500, 2)), np.zeros(500)]
    down = np.tile([0.0, 0.0, -1.0], (len(x), 1))
    est = estimate_radiance(slab.geometry(), x, down, slab.material(), samples=int(4096 * scale),
                            rng=np.random.default_rng(1))
    row("translucent slab, far side", "direct", est.direct, est.direct_stderr, slab.direct(x, facing_light=False))
    sphere = EmissiveSphere()
    rng = np.random.default_rng(5)
    x, n = sphere.viewers(200, rng, tilt=0.0)
    est = estimate_radiance(sphere.geometry(), x, n, Material(albedo=(0.7,) * 3), samples=int(16384 * scale), rng=rng)
    row("emissive sphere (1280 facets)", "indirect", est.indirect, est.indirect_stderr,
        0.7 / np.pi * sphere.irradiance(x, n))


def empty_box(scale: float, patches: list[int]) -> None:
    scene = build_scene(SceneSettings(), (0, 0, 0), (1, 1, 1))
    geometry = scene_geometry(scene, None, None)
    walls = wall_points(scene, 16)
    est = estimate_radiance(geometry, walls.points, walls.normals, walls.material(), samples=int(16384 * scale),
                            rng=np.random.default_rng(4))
    # the direct light alone (one bounce), with 4x the light samples: a per-vertex check at 1 %
    one_bounce = TransportSettings(max_bounces=1)
    direct = estimate_radiance(geometry, walls.points, walls.normals, walls.material(),
                               samples=int(65536 * scale), rng=np.random.default_rng(5), settings=one_bounce)
    light = scene.light
    E = rectangle_irradiance(walls.points, walls.normals, light.corner, light.u, light.v, light.normal)
    expected = walls.albedo / np.pi * E[:, None] * np.asarray(light.radiance)
    Y, Yref, s = luminance(direct.direct), luminance(expected), luminance_stderr(direct.direct_stderr)
    lit = Yref > 1e-3 * Yref.max()
    rel = (Y[lit] - Yref[lit]) / Yref[lit]
    print(f"{'empty box, every wall vertex':40s} direct    worst vertex {100 * np.abs(rel).max():.2f} % "
          f"(its standard error {100 * s[lit][np.argmax(np.abs(rel))] / Yref[lit][np.argmax(np.abs(rel))]:.2f} %), "
          f"RMS {100 * np.sqrt(np.mean(rel ** 2)):.2f} %, {int(lit.sum())} lit vertices")
    r = np.linspace(0, 1, 17)
    inner = np.tile(np.outer((r > 0) & (r < 1), (r > 0) & (r < 1)).ravel(), 5)
    for N in patches:
        t0 = time.perf_counter()
        _, indirect = solve_box(scene, patches=N, order=2 if N <= 20 else 1).radiance(walls.points[inner],
                                                                                     walls.wall[inner])
        seconds = time.perf_counter() - t0
        for k, name in enumerate(walls.names):
            m = walls.wall[inner] == k
            row(f"empty box vs radiosity {N}^2, {name}", "indirect", est.indirect[inner][m],
                est.indirect_stderr[inner][m], indirect[m])
        row(f"empty box vs radiosity {N}^2, all", "indirect", est.indirect[inner], est.indirect_stderr[inner],
            indirect)
        print(f"  (radiosity {N} patches per wall: {seconds:.0f} s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="multiplies every sample count")
    ap.add_argument("--patches", default="20,40", help="radiosity patches per wall side (multiples of 20)")
    args = ap.parse_args()
    print(f"{'case':40s} {'':9s} relative deviation, % (R, G, B), +- standard error")
    t0 = time.perf_counter()
    cavity(args.scale)
    plate(args.scale)
    slab_and_emitter(args.scale)
    empty_box(args.scale, [int(p) for p in args.patches.split(",")])
    print(f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
