"""How the hybrid error at a held-out isovalue depends on the blend between its two baked levels.

The viewer blends the indirect light of the two baked level sets around an isovalue linearly in
value (`worker.levelcubes`). Here the blend ``t`` (weight of the upper level) is forced to fixed
values, on the default bake of a demo, at its held-out isovalues: ``t = 0`` and ``t = 1`` show how
far each neighbour's light is from the reference, the best ``t`` what any blend rule could reach.

    .venv/bin/python benchmarks/level_blend.py [--demo head-2mm] [--size 256] [--points 1024]

prints, per held-out isovalue, the two levels, the linear ``t``, and error / bias per forced ``t``.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.speed_accuracy import ASSEMBLY, LIGHT_FULL, ROOT, demo_volume, light_plan  # noqa: E402
from illumgrid.worker.ruler.accuracy import held_out_isovalues, reference_level_set, shading_error  # noqa: E402
from illumgrid.worker.bake import BakeSettings, assemble, illuminate_all, plan_bake, write_bake  # noqa: E402
from illumgrid.worker.gridfile import read_grid  # noqa: E402
from illumgrid.worker.levelcubes import bracket_levels  # noqa: E402
from illumgrid.worker.ruler.shade import shade_level_set  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--demo", default="head-2mm")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--config", default="uniform24 r64 s16")
    ap.add_argument("--blends", default="0,0.25,0.5,0.75,1")
    ap.add_argument("--cache", default=str(ROOT / "build" / "accuracy"))
    args = ap.parse_args()
    cache = Path(args.cache)
    volume = demo_volume(args.demo, args.size)
    default_plan = plan_bake(volume, BakeSettings())
    refs = [reference_level_set(volume, default_plan.scene, float(c), points=args.points,
                                cache_dir=cache / "references")
            for c in held_out_isovalues(*default_plan.report["range"])]
    plan, canon = light_plan(volume, LIGHT_FULL[args.config])
    results = illuminate_all(volume, canon, processes=2, cache_dir=cache / "levels")
    grid_over, lookup = ASSEMBLY["bracket k16"]
    p = dataclasses.replace(canon, settings=plan.settings.model_copy(
        update={"grid": plan.settings.grid.model_copy(update=grid_over)}))
    assembled = assemble(volume, p, results)
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "grid.exr"
        write_bake(f, volume, p, assembled)
        gf = read_grid(f)
        for r in refs:
            if r is None:
                continue
            lo, hi, t = bracket_levels(gf.levels.isovalues, gf.levels.samples, r.isovalue)
            cells = []
            for blend in [None] + [float(b) for b in args.blends.split(",")]:
                s = shade_level_set(gf, volume, r.isovalue, "hybrid", direct_samples=256,
                                    rng=np.random.default_rng(2), vertex_index=r.vertex_index,
                                    lookup=lookup, blend=blend)
                e = shading_error(s.radiance, r, s.radiance_stderr)
                cells.append(f"{'linear' if blend is None else f't={blend:g}'} {e.rms:.1%} ({e.bias:+.1%})")
            print(f"c = {r.isovalue:.4g}: levels {gf.levels.isovalues[lo]:.4g} / {gf.levels.isovalues[hi]:.4g}, "
                  f"linear t = {t:.2f}: " + ", ".join(cells), flush=True)


if __name__ == "__main__":
    main()
