"""The bake extracts its level sets at the grid's resolution: the plan's step, its hash, the stats of
each stage, and the order the level sets are handed to the processes."""
import dataclasses
import os
import time

import numpy as np
import pytest

from illumgrid.worker.bake import (BakePlan, BakeSettings, costliest_first, extraction_volume, illuminate_all,
                                   illuminate_level, plan_bake)
from illumgrid.worker.volume import Volume

TINY = BakeSettings.model_validate({
    "transport": {"samples": 2, "max_bounces": 2},
    "grid": {"resolution": 8},
    "isovalues": {"method": "uniform", "count": 3, "range": [2.0, 8.0]},
    "wall_resolution": 2,
    "wall_samples": 4,
})


def proc_status_mb(field: str) -> float:
    """A memory figure of this process from /proc/self/status (VmRSS: now; VmHWM: its peak), MiB."""
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith(field + ":")) / 1024.0


def fine_ball(n=48, spacing=0.25):
    """f = 10 - r (voxel units) on samples 0.25 apart: far finer than an 8-point grid needs."""
    k, j, i = np.mgrid[:n, :n, :n].astype(np.float32)
    c = (n - 1) / 2
    return Volume(10.0 - np.sqrt((i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2), spacing=(spacing,) * 3)


def test_the_head_demo_at_100_cubed_is_extracted_at_full_resolution():
    from illumgrid.worker.demos import make_demo

    plan = plan_bake(make_demo("head", size=100))
    assert plan.extraction_step == (1, 1, 1), "2 mm samples are no finer than half a 3.2 mm cell"


def test_a_fine_volume_is_coarsened_and_its_plan_named_apart():
    plan = plan_bake(fine_ball(), TINY)
    cell = np.asarray(plan.grid.spacing)
    assert plan.extraction_step == (3, 3, 3) and np.all(3 * 0.25 <= 0.5 * cell), (plan.extraction_step, cell)
    assert BakePlan.from_json(plan.to_json()).extraction_step == (3, 3, 3)
    full = dataclasses.replace(plan, extraction_step=(1, 1, 1))
    assert full.hash != plan.hash and full.light_hash != plan.light_hash
    assert dataclasses.replace(full).hash == full.hash


def test_a_level_result_reports_each_stage_and_lies_on_the_coarse_surface():
    volume = fine_ball()
    plan = plan_bake(volume, TINY)
    k = 1  # isovalue 5: a sphere of radius 5 voxels, 1.25 world units
    rss_before = proc_status_mb("VmRSS")
    t0 = time.perf_counter()
    r = illuminate_level(volume, plan, k)
    elapsed = time.perf_counter() - t0
    s = r.stats
    source = extraction_volume(volume, plan)
    level_set = source.extract(plan.isovalues[k])
    assert s["extraction_step"] == [3, 3, 3] and s["points"] == len(r.points) > 0
    assert (s["vertices"], s["faces"]) == (len(level_set.vertices), len(level_set.faces)) and s["vertices"] > s["points"]
    assert s["bricks_crossed"] == source.expected_cost(plan.isovalues[k]) > 0 and s["pid"] == os.getpid()
    walls = 5 * (TINY.wall_resolution + 1) ** 2
    assert s["rays"] >= TINY.transport.samples * s["points"] + TINY.wall_samples * walls, "a ray at least per path"
    assert rss_before <= s["peak_rss_mb"] <= proc_status_mb("VmHWM"), \
        f"peak {s['peak_rss_mb']:.1f} MiB outside the process's resident {rss_before:.1f} MiB before and its peak after"
    stages = [s[f"seconds_{x}"] for x in ("extract", "scene", "trace", "walls")]
    assert all(0 < t for t in stages) and sum(stages) == pytest.approx(s["seconds"]) and s["seconds"] <= elapsed, \
        f"stages {stages} should add up to {s['seconds']:.3f} s, within the call's {elapsed:.3f} s"
    centre = (np.asarray(volume.shape_xyz) - 1) / 2 * 0.25
    radius = np.linalg.norm(r.points - centre, axis=1)
    assert np.abs(radius - 5 * 0.25).max() < 0.5 * 0.75, f"points at radius {radius.min():.3f}..{radius.max():.3f}"
    again = illuminate_level(extraction_volume(volume, plan), plan, k)
    assert np.array_equal(again.points, r.points) and np.array_equal(again.direct, r.direct), \
        "the prepared volume and the plain one should illuminate alike"


def test_level_sets_are_started_costliest_first_and_results_come_back_in_plan_order():
    volume = fine_ball()
    plan = plan_bake(volume, TINY)
    source = extraction_volume(volume, plan)
    order = costliest_first(source, plan, list(range(len(plan.isovalues))))
    costs = [source.expected_cost(plan.isovalues[k]) for k in order]
    assert costs == sorted(costs, reverse=True) and costs[0] > costs[-1], costs
    assert order[0] == 0, "the lowest isovalue (the largest sphere) crosses the most bricks"
    results = illuminate_all(volume, plan, processes=1)
    assert [r.index for r in results] == list(range(len(plan.isovalues)))
