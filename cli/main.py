"""The `illumgrid` command line: bake, demo volumes, reference renders, and the service."""
from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from illumgrid.worker.formats.checks import DEFAULT_MAX_VOXELS
from illumgrid.worker.ruler.rest import DEFAULT_BOUNCES


class CliError(Exception):
    """A problem with the command's input, reported as one line, exit status 2."""


def _add_volume_args(p: argparse.ArgumentParser, optional: bool = False) -> None:
    p.add_argument("volume", nargs="?" if optional else None, help="volume file: .npy, .nrrd, .nii, .nii.gz, raw bytes (.raw with --shape), "
                   ".tif / .tiff; or a folder (or .zip) of a DICOM series, of 2D TIFF slices, or an OME-Zarr")
    p.add_argument("--shape", help="raw only: sample counts x,y,z (e.g. 128,128,64)")
    p.add_argument("--dtype", default="float32", help="raw only: numpy dtype (default float32)")
    p.add_argument("--byte-order", choices=["little", "big"], default="little", help="raw only")
    p.add_argument("--spacing", help="voxel spacing x,y,z in world units (raw: default 1,1,1; other formats: "
                   "overrides the file's, e.g. the z step of a folder of TIFF slices)")
    p.add_argument("--level", type=int, help="OME-Zarr only: multiscale level, 0 the finest "
                   "(default: the finest within the size limit)")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"wants a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"wants a positive number, got {value}")
    return value


def _triple(text: str | None, kind, name: str):
    if text is None:
        return None
    parts = text.split(",")
    try:
        values = tuple(kind(p) for p in parts)
    except ValueError:
        raise CliError(f"--{name} wants three comma-separated numbers, got {text!r}") from None
    if len(values) != 3:
        raise CliError(f"--{name} wants three comma-separated numbers, got {text!r}")
    return values


def _load_volume(args):
    from illumgrid.worker.formats import RawLayout, read_volume

    raw = None
    shape = _triple(args.shape, int, "shape")
    if shape is not None:
        raw = RawLayout(shape_xyz=shape, dtype=args.dtype, byte_order=args.byte_order,
                        spacing=_triple(args.spacing, float, "spacing") or (1.0, 1.0, 1.0))
    path = Path(args.volume)
    if not path.exists():
        raise CliError(f"no such volume file or folder: {path}")
    spacing = _triple(args.spacing, float, "spacing") if raw is None else None
    return read_volume(path, raw=raw, spacing=spacing, level=args.level)


def _add_settings_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--settings", help="JSON file of bake settings (see `illumgrid settings`)")
    p.add_argument("--samples", type=int, help="paths per illuminated point")
    p.add_argument("--grid", type=int, help="grid points along the longest axis")
    p.add_argument("--method", choices=["bracket", "shepard"], help="interpolation into the grid")
    p.add_argument("--levels", "--max-levels", dest="max_levels", type=int,
                   help="level sets to bake (uniform: the count; adaptive: the most)")
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument("--preset", choices=["cornell", "studio"],
                   help="scene: cornell (red and green side walls, the default) or studio (neutral grey)")
    p.add_argument("--solid", choices=["above", "below"],
                   help="which side of the isovalue is the object: above (default) or below (a distance field)")


def _settings(args):
    from illumgrid.worker.bake import BakeSettings

    data = {}
    if getattr(args, "settings", None):
        try:
            data = json.loads(Path(args.settings).read_text())
        except FileNotFoundError:
            raise CliError(f"no such settings file: {args.settings}") from None
        except json.JSONDecodeError as e:
            raise CliError(f"settings file {args.settings} is not JSON: {e}") from None
    if getattr(args, "samples", None) is not None:
        data.setdefault("transport", {})["samples"] = args.samples
    if getattr(args, "grid", None) is not None:
        data.setdefault("grid", {})["resolution"] = args.grid
    if getattr(args, "method", None) is not None:
        data.setdefault("grid", {})["method"] = args.method
    if getattr(args, "max_levels", None) is not None:
        iso = data.setdefault("isovalues", {})
        iso["max_count"] = args.max_levels
        iso["count"] = args.max_levels
        iso.setdefault("min_count", min(args.max_levels, 8))
    if getattr(args, "seed", None) is not None:
        data["seed"] = args.seed
    for name in ("preset", "solid"):
        if getattr(args, name, None) is not None:
            data.setdefault("scene", {})[name] = getattr(args, name)
    return BakeSettings.model_validate(data)


def _bar(desc: str):
    from tqdm import tqdm

    state = {}

    def progress(done: int, total: int):
        if "bar" not in state:
            state["bar"] = tqdm(total=total, desc=desc, unit="level set", file=sys.stderr)
        bar = state["bar"]
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    return progress


def cmd_bake(args) -> int:
    from illumgrid.worker.bake import write_bake
    from illumgrid.worker.rounds import Budget, BudgetError, parse_tolerance
    from illumgrid.worker.driver import bake_to_tolerance

    try:
        tolerance = None if args.tolerance is None else parse_tolerance(args.tolerance)
        budget = Budget.parse(args.budget)
    except BudgetError as e:
        raise CliError(str(e)) from None
    volume = _load_volume(args)
    settings = _settings(args)
    out = bake_to_tolerance(volume, settings, tolerance=tolerance, budget=budget, processes=args.processes,
                            cache_dir=args.cache, progress=_bar("illuminating"))
    plan, m = out.plan, out.assembled.meta
    write_bake(args.output, volume, plan, out.assembled)
    said = "" if out.estimate is None else f", estimated error {out.estimate.overall:.1%}"
    if tolerance is not None:
        why = {"met": "met", "budget": "not met: the budget would run out",
               "rounds": f"not met in {len(out.rounds)} rounds", "converged": "not met: nothing left to add"}
        said += f" (tolerance {tolerance:.1%} {why[out.stopped]}, {len(out.rounds)} round(s))"
    print(f"wrote {args.output}: {len(plan.isovalues)} level sets, grid "
          f"{'x'.join(map(str, plan.grid.dims_xyz))}, {m['rays'] / 1e6:.1f} M rays, "
          f"{m['seconds_total']:.1f} s{said}")
    for warning in m.get("warnings", []):
        print(f"warning: {warning}", file=sys.stderr)
    return 0


def cmd_demo_volume(args) -> int:
    from illumgrid.worker.demos import DEMO_NAMES, DEMOS, make_demo
    from illumgrid.worker.formats import write_volume

    if args.name not in DEMO_NAMES:
        raise CliError(f"unknown demo {args.name!r}; choose one of {', '.join(DEMO_NAMES)}")
    out = Path(args.output)
    if not out.name.endswith((".npy", ".nrrd", ".nii", ".nii.gz")):
        raise CliError("write demo volumes as .nrrd, .nii or .nii.gz (spacing kept) or .npy (values only)")
    volume = make_demo(args.name, size=args.size, seed=args.seed)
    write_volume(volume, out, dtype=DEMOS[args.name].file_dtype)
    print(f"wrote {out}: {args.name}, {'x'.join(map(str, volume.shape_xyz))} (x, y, z), "
          f"spacing {', '.join(f'{s:g}' for s in volume.spacing)}")
    return 0


def cmd_render_levelset(args) -> int:
    from illumgrid.worker.bake import render_level_set

    volume = _load_volume(args)
    settings = _settings(args)
    t0 = time.perf_counter()
    r = render_level_set(volume, args.iso, settings, samples=args.samples_ref,
                         rng=np.random.default_rng(settings.seed))
    if r is None:
        raise CliError(f"the level set at isovalue {args.iso} is empty")
    np.savez(args.output, **r.arrays())
    rel = float(np.mean(r.radiance_stderr) / max(np.mean(r.radiance), 1e-12))
    print(f"wrote {args.output}: {len(r.vertices)} vertices, mean relative standard error "
          f"{100 * rel:.2f} %, {r.rays / 1e6:.1f} M rays, {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_shade(args) -> int:
    from illumgrid.worker.gridfile import GridFileError, read_grid
    from illumgrid.worker.ruler.rest import shade_at_rest
    from illumgrid.worker.ruler.shade import ShadeError, shade_level_set

    if not Path(args.grid).exists():
        raise CliError(f"no such grid file: {args.grid}")
    volume = _load_volume(args)
    rng = np.random.default_rng(args.seed or 0)
    if args.paths < 1 or args.bounces < 1:
        raise CliError(f"--paths and --bounces must be at least 1, got {args.paths} and {args.bounces}")
    try:
        if args.mode == "converged":
            r = shade_at_rest(read_grid(args.grid), volume, args.iso, paths=args.paths, bounces=args.bounces,
                              rng=rng, direct_samples=args.direct_samples)
        else:
            r = shade_level_set(read_grid(args.grid), volume, args.iso, args.mode,
                                direct_samples=args.direct_samples, rng=rng, indirect=args.indirect)
    except (GridFileError, ShadeError) as e:
        raise CliError(str(e)) from None
    if r is None:
        raise CliError(f"the level set at isovalue {args.iso} is empty")
    np.savez(args.output, **r.arrays())
    rel = float(np.mean(r.radiance_stderr) / max(np.mean(r.radiance), 1e-12))
    print(f"wrote {args.output}: {len(r.vertices)} vertices shaded in {args.mode} mode, "
          f"mean relative standard error {100 * rel:.2f} %")
    return 0


def cmd_export(args) -> int:
    from illumgrid.worker.formats.export import ExportError, export_nifti, export_nrrd, export_vti
    from illumgrid.worker.gridfile import GridFileError

    if not (args.vti or args.nrrd or args.nifti):
        raise CliError("export wants at least one of --vti, --nrrd, --nifti")
    if not Path(args.grid).exists():
        raise CliError(f"no such grid file: {args.grid}")
    field = {"field": args.field, "channels": args.channels}
    writes = [(args.vti, export_vti, {}), (args.nrrd, export_nrrd, field), (args.nifti, export_nifti, field)]
    try:
        for out, write, options in writes:
            if out:
                print(f"wrote {write(args.grid, out, **options)}")
    except (GridFileError, ExportError) as e:
        raise CliError(str(e)) from None
    return 0


def cmd_settings(args) -> int:
    from illumgrid.worker.bake import BakeSettings

    print(BakeSettings().model_dump_json(indent=2))
    return 0


def _view(args):
    """The first view `--iso`, `--mode` and `--camera AZIMUTH,ELEVATION[,ZOOM]` (degrees) ask for."""
    from illumgrid.cli.publish import PublishedCamera, PublishedView

    camera = None
    if args.camera:
        try:
            parts = [float(t) for t in args.camera.split(",")]
        except ValueError:
            parts = []
        if len(parts) not in (2, 3):
            raise CliError(f"--camera wants AZIMUTH,ELEVATION[,ZOOM] in degrees, got {args.camera!r}")
        camera = PublishedCamera(azimuth_deg=parts[0], elevation_deg=parts[1], zoom=parts[2] if len(parts) == 3 else 1.0)
    return PublishedView(isovalue=args.iso, mode=args.mode, camera=camera)


def _bake_files(args, folder: Path):
    """(grid, gzipped compact volume, its x-volume-* headers) of GRID VOLUME or `--server --job`."""
    from illumgrid.cli.publish import check_volume_matches, encoded_volume, fetch_job

    if args.job:
        if args.grid or args.volume:
            raise CliError("give either GRID.exr VOLUME or --job (with --server), not both")
        import httpx

        from illumgrid.cli.client import ClientError, connect

        try:
            with connect(args.server) as client:
                return fetch_job(client, args.job, folder)
        except ClientError as e:
            raise CliError(str(e)) from None
        except httpx.HTTPError as e:
            raise CliError(f"{args.server}: {e}") from None
    if not (args.grid and args.volume):
        raise CliError("give GRID.exr and VOLUME, or --job ID with --server URL")
    if not Path(args.grid).is_file():
        raise CliError(f"no such grid file: {args.grid}")
    volume = _load_volume(args)
    check_volume_matches(Path(args.grid), volume)
    volume_gz, headers = encoded_volume(volume, folder)
    return Path(args.grid), volume_gz, headers


def _add_bake_source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("grid", nargs="?", help="grid file (.exr) from a bake (or give --job)")
    _add_volume_args(p, optional=True)
    p.add_argument("--server", default="http://127.0.0.1:8000", help="with --job: the service")
    p.add_argument("--job", help="a finished job on --server instead of GRID.exr VOLUME")


def cmd_publish(args) -> int:
    from illumgrid.cli.publish import folder_bytes, prepare_folder, publish
    from illumgrid.webserver import web_dir

    out = Path(args.output)
    view = _view(args)
    prepare_folder(out)
    grid, volume_gz, headers = _bake_files(args, out)
    publish(out, grid, volume_gz, headers, web_dir(), view=view, title=args.title or "", caption=args.caption or "")
    print(f"wrote {out}: {folder_bytes(out) / 1e6:.1f} MB (volume {volume_gz.stat().st_size / 1e6:.1f} MB "
          f"{headers['x-volume-encoding']} gzipped); serve it with `python -m http.server -d {out}` and open "
          "http://127.0.0.1:8000/")
    return 0


def cmd_movie(args) -> int:
    from tqdm import tqdm

    from illumgrid.cli.movie import CODECS, WAITS, frame_views, parse_size, parse_sweep, render_movie

    out = Path(args.output)
    if out.suffix.lower() not in CODECS:
        raise CliError(f"{out.name}: movies are written as .mp4 (H.264) or .webm (VP9)")
    if not (args.fps > 0 and args.seconds > 0):
        raise CliError(f"--fps and --seconds must be positive, got {args.fps} and {args.seconds}")
    if args.wait not in WAITS:
        raise CliError(f"--wait is one of {', '.join(WAITS)}")
    size = parse_size(args.size)
    view = _view(args)
    views = frame_views(round(args.fps * args.seconds), parse_sweep(args.sweep) if args.sweep else None,
                        args.iso, args.orbit, view.camera.azimuth_deg if view.camera else 0.0)
    # The page's own options: ?frames=N light sets a view at rest averages, ?paths=N at-rest paths.
    query = "&".join(f"{k}={v}" for k, v in (("frames", args.light_sets), ("paths", args.paths)) if v)
    query = f"?{query}" if query else ""
    with _served_viewer(args, view, "illumgrid-movie-") as url, \
            tqdm(total=len(views), desc="drawing", unit="frame", file=sys.stderr) as bar:
        n = render_movie(url + query, views, out, args.fps, size, args.wait, progress=lambda k: bar.update(k - bar.n))
    print(f"wrote {out}: {n} frames, {size[0]}x{size[1]}, {args.fps:g} fps, {out.stat().st_size / 1e6:.2f} MB")
    return 0


@contextmanager
def _served_viewer(args, view, prefix: str):
    """The viewer page's URL for GRID VOLUME or `--server --job`: the bake published into a
    temporary folder (cli/publish.py) and served from a loopback port while in use."""
    import tempfile

    from illumgrid.cli.movie import serve_folder
    from illumgrid.cli.publish import publish
    from illumgrid.webserver import web_dir

    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        folder = Path(tmp)
        grid, volume_gz, headers = _bake_files(args, folder)
        publish(folder, grid, volume_gz, headers, web_dir(), view=view)
        with serve_folder(folder) as url:
            yield url


def _image_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> (width, height) in pixels, each 8 to 4096."""
    try:
        w, h = (int(t) for t in text.lower().split("x"))
    except ValueError:
        raise CliError(f"--size wants WIDTHxHEIGHT in pixels, e.g. 320x240, got {text!r}") from None
    if not (8 <= w <= 4096 and 8 <= h <= 4096):
        raise CliError(f"--size wants widths and heights from 8 to 4096, got {w}x{h}")
    return w, h


def _exr_output(path: str) -> Path:
    out = Path(path)
    if out.suffix.lower() != ".exr":
        raise CliError(f"{out.name}: images are written as OpenEXR (.exr)")
    return out


def _write_image(path: str, image, info: dict) -> Path:
    from illumgrid.worker.ruler.imagefile import ImageFileError, write_image

    out = _exr_output(path)
    try:
        return write_image(out, image, info)
    except ImageFileError as e:
        raise CliError(str(e)) from None


def cmd_render_image(args) -> int:
    from tqdm import tqdm

    from illumgrid.cli.publish import check_volume_matches
    from illumgrid.worker.bake import BakeSettings
    from illumgrid.worker.ruler.camera import default_camera, frame_offsets
    from illumgrid.worker.gridfile import GridFileError, read_grid
    from illumgrid.worker.ruler.image import page_exposure, render_image
    from illumgrid.worker.levelset import extract_level_set
    from illumgrid.worker.scene import Scene, build_scene
    from illumgrid.worker.transport import TransportSettings

    size = _image_size(args.size)
    _exr_output(args.output)
    if args.grid and not Path(args.grid).is_file():
        raise CliError(f"no such grid file: {args.grid}")
    volume = _load_volume(args)
    exposure = None
    if args.grid:
        check_volume_matches(Path(args.grid), volume)
        try:
            gf = read_grid(args.grid)
        except GridFileError as e:
            raise CliError(str(e)) from None
        scene, exposure = Scene.from_json(gf.scene_json), page_exposure(gf.walls.total)
    else:
        asked = {k: getattr(args, k) for k in ("preset", "solid") if getattr(args, k) is not None}
        scene = build_scene(BakeSettings.model_validate({"scene": asked}).scene, *volume.bounds())
    level_set = extract_level_set(volume, args.iso, solid=scene.settings.solid)
    if level_set is None:
        raise CliError(f"the level set at isovalue {args.iso} is empty")
    t0 = time.perf_counter()
    with tqdm(total=args.frames, desc="tracing", unit="sub-pixel point", file=sys.stderr) as bar:
        image = render_image(scene, level_set, default_camera(scene), *size, args.samples,
                             np.random.default_rng(args.seed), offsets=frame_offsets(args.frames),
                             settings=TransportSettings(threads=args.threads),
                             progress=lambda done, total: bar.update(done - bar.n))
    info = dict(source="render-image", isovalue=args.iso, samples=args.samples, frames=args.frames,
                scene_hash=scene.hash(), seconds=round(time.perf_counter() - t0, 1))
    if exposure is not None:
        info["exposure"] = exposure
    out = _write_image(args.output, image, info)
    from illumgrid.worker.ruler.accuracy import luminance, luminance_stderr

    seen = image.light == 0
    noise = float(np.sqrt(np.sum(luminance_stderr(image.stderr)[seen] ** 2) / np.sum(luminance(image.radiance)[seen] ** 2)))
    print(f"wrote {out}: {size[0]}x{size[1]}, {args.frames} x {args.samples} paths per pixel, relative noise "
          f"{100 * noise:.2f} % (RMS of luminance), {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_snapshot(args) -> int:
    from tqdm import tqdm

    from illumgrid.cli.movie import movie_page
    from illumgrid.cli.snapshot import SnapshotError, page_query, page_snapshot

    if args.grid and not (args.volume or args.job) and not args.grid.lower().endswith(".exr"):
        args.job, args.grid = args.grid, None  # `snapshot JOB --server URL`
    size = _image_size(args.size)
    _exr_output(args.output)
    try:
        query = page_query(args.mode, args.paths, args.frames)
    except SnapshotError as e:
        raise CliError(str(e)) from None
    bar = tqdm(total=args.paths, desc="paths at rest", unit="pass", file=sys.stderr) if args.mode == "rest" else None
    try:
        view = _view(argparse.Namespace(iso=args.iso, mode="hybrid" if args.mode == "rest" else args.mode,
                                        camera=args.camera))
        with _served_viewer(args, view, "illumgrid-snapshot-") as url, movie_page(url + query, size) as page:
            image, info = page_snapshot(page, args.iso, args.mode, args.paths,
                                        progress=(lambda k, n: bar.update(k - bar.n)) if bar else None)
    except SnapshotError as e:
        raise CliError(str(e)) from None
    finally:
        if bar:
            bar.close()
    if image.coverage.shape != (size[1], size[0]):
        raise CliError(f"the page's frame is {image.coverage.shape[1]}x{image.coverage.shape[0]}, "
                       f"not the asked {size[0]}x{size[1]}")
    out = _write_image(args.output, image, info)
    said = f", {info['paths']} paths per vertex at rest" if args.mode == "rest" else ""
    print(f"wrote {out}: the page's {args.mode} frame at isovalue {args.iso:g}, {size[0]}x{size[1]}, "
          f"{info['frames']} light sets{said}, {info['seconds']:.0f} s")
    return 0


def cmd_compare_images(args) -> int:
    from illumgrid.worker.ruler.image import ImageError, display, flip_error, luminance_error
    from illumgrid.worker.ruler.imagefile import ImageFileError, read_image
    from illumgrid.worker.ruler.accuracy import luminance

    try:
        (a, info_a), (b, info_b) = read_image(args.a), read_image(args.b)
    except ImageFileError as e:
        raise CliError(str(e)) from None
    if a.coverage.shape != b.coverage.shape:
        raise CliError(f"{args.a} is {a.coverage.shape[1]}x{a.coverage.shape[0]}, {args.b} "
                       f"{b.coverage.shape[1]}x{b.coverage.shape[0]}: compare images of one size")
    error = luminance_error(a.radiance, b, stderr=a.stderr, light=a.light)
    noisy = [name for name, im in ((args.a, a), (args.b, b)) if np.isfinite(im.stderr).any()]
    exposure, said = args.exposure, "--exposure"
    for name, info in ((args.a, info_a), (args.b, info_b)):
        if exposure is None and info.get("exposure"):
            exposure, said = float(info["exposure"]), f"the page's, from {name}"
    if exposure is None:
        seen = (b.light == 0) & (b.coverage > 0)
        mean = float(luminance(b.radiance / np.maximum(b.coverage, 1e-12)[..., None])[seen].mean()) if seen.any() else 0.0
        exposure, said = (0.6 / mean if mean > 0 else 1.0), f"0.6 / the mean luminance of {args.b}"
    try:
        flip, _ = flip_error(display(b.radiance, exposure, b.coverage), display(a.radiance, exposure, a.coverage))
    except ImageError as e:
        raise CliError(str(e)) from None
    print(f"relative RMS of luminance {100 * error:.2f} % ({args.a} against {args.b}; "
          f"{'noise of ' + ' and '.join(noisy) + ' subtracted' if noisy else 'no standard error to subtract'}; "
          "pixels on the light left out)")
    print(f"mean FLIP {flip:.4f} (LDR, the page's tone curve at exposure {exposure:.4g}: {said})")
    return 0


def cmd_serve(args) -> int:
    from illumgrid.service.app import serve

    serve(host=args.host, port=args.port, data_dir=args.data_dir, workers=args.workers,
          scheduler=args.scheduler, max_upload_bytes=int(args.max_upload_mb * 2**20),
          max_voxels=args.max_voxels, expire_after_s=args.expire_after_days * 86400.0, log_level=args.log_level)
    return 0


def cmd_submit(args) -> int:
    import tempfile

    from illumgrid.cli.client import submit

    with tempfile.TemporaryDirectory(prefix="illumgrid-") as tmp:
        path = Path(args.volume)
        if path.is_dir():  # a DICOM series, TIFF slices or an OME-Zarr: uploaded as one .zip
            path = _zip_folder(path, Path(tmp) / f"{path.resolve().name}.zip")
        return submit(path, server=args.server, wait=args.wait, settings_path=args.settings,
                      shape=args.shape, dtype=args.dtype if args.shape else None,
                      byte_order=args.byte_order if args.shape else None, spacing=args.spacing,
                      level=args.level, tolerance=args.tolerance, budget=args.budget)


def _zip_folder(folder: Path, out: Path) -> Path:
    """Zip a folder's files (stored as they are: DICOM and zarr chunks rarely shrink much more)."""
    import zipfile

    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
        for f in sorted(folder.rglob("*")):
            if f.is_file():
                z.write(f, (Path(folder.resolve().name) / f.relative_to(folder)).as_posix())
    print(f"zipped {folder} into {out.stat().st_size} bytes for the upload", file=sys.stderr)
    return out


def cmd_status(args) -> int:
    from illumgrid.cli.client import status

    return status(args.id, server=args.server)


def cmd_demo(args) -> int:
    from illumgrid.cli.client import run_demo

    return run_demo(host=args.host, port=args.port, data_dir=args.data_dir, demo=args.name,
                    size=args.size)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="illumgrid", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("bake", help="bake a volume into an illumination grid (OpenEXR)")
    _add_volume_args(p)
    _add_settings_args(p)
    p.add_argument("-o", "--output", required=True, help="grid file to write (.exr)")
    p.add_argument("--processes", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--cache", help="folder that keeps finished level sets, to resume a bake")
    p.add_argument("--tolerance", help="bake in rounds until the estimated error of the view meets this "
                   "(e.g. 3%%): level sets added in value where it is over, paths where noise dominates")
    p.add_argument("--budget", help="with --tolerance: stop before a round that would overrun this: "
                   "seconds (300, 300s, 5min) or rays (2e9rays)")
    p.set_defaults(func=cmd_bake)

    p = sub.add_parser("demo-volume", help="write one of the demo volumes")
    p.add_argument("name", help="head, fluid, neuron, pasta, folded (a T1-like brain as folded as an MRI at "
                                "2 mm) or ct (512 x 512 x 600 int16 in HU)")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--size", type=int, help="samples along the longest axis (default 100; the ct 600)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo_volume)

    p = sub.add_parser("render-levelset", help="illuminate every vertex of one level set (reference)")
    _add_volume_args(p)
    _add_settings_args(p)
    p.add_argument("--iso", type=float, required=True, help="isovalue")
    p.add_argument("--samples-ref", "--paths", dest="samples_ref", type=int, default=256,
                   help="paths per vertex (default 256)")
    p.add_argument("-o", "--output", required=True, help=".npz to write")
    p.set_defaults(func=cmd_render_levelset)

    p = sub.add_parser("shade", help="what the viewer shows on one level set, from a baked grid")
    p.add_argument("grid", help="grid file (.exr) from a bake")
    _add_volume_args(p)
    p.add_argument("--iso", type=float, required=True, help="isovalue (need not be a baked one)")
    p.add_argument("--mode", choices=["grid", "hybrid", "converged"], default="hybrid",
                   help="grid: the grid's total; hybrid: indirect light plus traced direct light; "
                        "converged: what the viewer shows at rest after --paths paths per vertex")
    p.add_argument("--paths", type=int, default=256, help="converged: paths per vertex (the page's passes)")
    p.add_argument("--bounces", type=int, default=DEFAULT_BOUNCES,
                   help="converged: bounces traced before a path reads the bake (the page's K)")
    p.add_argument("--indirect", choices=["auto", "grid", "levels"], default="auto",
                   help="hybrid: indirect light from the per-level cubes (auto: when the file has them) "
                        "or from the grid")
    p.add_argument("--direct-samples", type=int, default=64, help="hybrid: light samples per vertex")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-o", "--output", required=True, help=".npz to write (same arrays as render-levelset)")
    p.set_defaults(func=cmd_shade)

    p = sub.add_parser("export", help="write a grid file as a VTK image (ParaView, PyVista), NRRD or NIfTI")
    p.add_argument("grid", help="grid file (.exr) from a bake")
    p.add_argument("--vti", help="VTK ImageData file to write (.vti): total, indirect and confidence")
    p.add_argument("--nrrd", help="NRRD file to write (.nrrd), in the volume's world frame")
    p.add_argument("--nifti", help="NIfTI-1 file to write (.nii or .nii.gz), in the volume's world frame")
    p.add_argument("--field", choices=["indirect", "total"], default="indirect",
                   help="NRRD / NIfTI: the radiance field (default indirect)")
    p.add_argument("--channels", choices=["rgb", "luminance"], default="rgb",
                   help="NRRD / NIfTI: RGB radiance or its scalar luminance (default rgb)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("publish", help="write a bake as a folder any static file server opens in the viewer")
    _add_bake_source_args(p)
    p.add_argument("-o", "--output", required=True, help="folder to write (new, empty or published before)")
    p.add_argument("--iso", type=float, help="the isovalue shown first (default: the page's)")
    p.add_argument("--mode", choices=["hybrid", "grid", "local"], help="the lighting shown first")
    p.add_argument("--camera", help="the first camera: AZIMUTH,ELEVATION[,ZOOM], degrees about the box's "
                   "centre from its open front, zoom a factor on the default distance")
    p.add_argument("--title", help="shown as the page's heading and title")
    p.add_argument("--caption", help="shown under the title")
    p.set_defaults(func=cmd_publish)

    p = sub.add_parser("movie", help="a movie of an isovalue sweep or a camera orbit, drawn by the viewer's page "
                       "in headless Chromium (.mp4 H.264 or .webm VP9)")
    _add_bake_source_args(p)
    p.add_argument("-o", "--output", required=True, help="movie to write: .mp4 or .webm")
    p.add_argument("--sweep", help="LO:HI, the isovalue from the first frame to the last")
    p.add_argument("--orbit", type=float, help="degrees the camera turns about the up axis over the movie")
    p.add_argument("--seconds", type=float, default=4.0, help="length (default 4)")
    p.add_argument("--fps", type=int, default=24, help="frames per second (default 24)")
    p.add_argument("--size", default="640x480", help="WIDTHxHEIGHT in pixels, even (default 640x480)")
    p.add_argument("--wait", default="converged", help="each frame waits for: drawn (its first drawing), settled "
                   "(one whole light set) or converged (default: the view at rest, every light set averaged)")
    p.add_argument("--light-sets", type=_positive_int, help="light sets a converged frame averages (the page's "
                   "?frames=N, default 32: 512 points on the light)")
    p.add_argument("--paths", type=_positive_int, help="at-rest paths per vertex the page traces (its ?paths=N)")
    p.add_argument("--iso", type=float, help="the isovalue without --sweep")
    p.add_argument("--mode", choices=["hybrid", "grid", "local"], help="the lighting (default hybrid)")
    p.add_argument("--camera", help="the first camera: AZIMUTH,ELEVATION[,ZOOM] as for publish")
    p.set_defaults(func=cmd_movie)

    p = sub.add_parser("render-image", help="path-trace the viewer's default camera on one level set to a "
                       "linear OpenEXR image (float32 RGB, coverage, standard error)")
    _add_volume_args(p)
    p.add_argument("--preset", choices=["cornell", "studio"], help="without --grid: the scene preset")
    p.add_argument("--solid", choices=["above", "below"], help="without --grid: the object's side of the isovalue")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--iso", type=float, required=True, help="isovalue")
    p.add_argument("--grid", help="grid file (.exr) of a bake of this volume: its scene and the page's exposure "
                   "(default: the default scene, or --preset / --solid)")
    p.add_argument("--size", default="320x240", help="WIDTHxHEIGHT in pixels (default 320x240)")
    p.add_argument("--frames", type=_positive_int, default=32, help="sub-pixel points per pixel, the page's "
                   "jittered frames (default 32, as its ?frames=)")
    p.add_argument("--samples", "--paths", dest="samples", type=_positive_int, default=8,
                   help="paths per sub-pixel point (default 8)")
    p.add_argument("--threads", type=_positive_int, default=2, help="threads per ray query (default 2)")
    p.add_argument("-o", "--output", required=True, help="image to write (.exr)")
    p.set_defaults(func=cmd_render_image)

    p = sub.add_parser("snapshot", help="the viewer page's own linear frame (headless Chromium) as OpenEXR: "
                       "GRID.exr VOLUME, or JOB (or --job ID) with --server URL")
    _add_bake_source_args(p)
    p.add_argument("--iso", type=float, required=True, help="isovalue")
    p.add_argument("--mode", choices=["hybrid", "grid", "rest"], default="hybrid",
                   help="hybrid: the baked view; grid: the grid alone; rest: hybrid at rest, after --paths "
                        "traced paths per vertex (the page's ?paths=N)")
    p.add_argument("--paths", type=_positive_int, help="rest: paths per vertex to wait for")
    p.add_argument("--size", default="320x240", help="WIDTHxHEIGHT of the canvas in pixels (default 320x240)")
    p.add_argument("--frames", type=_positive_int, default=32, help="light sets the resting view averages "
                   "(the page's ?frames=, default 32)")
    p.add_argument("--camera", help="AZIMUTH,ELEVATION[,ZOOM] as for publish (default: the page's default view)")
    p.add_argument("-o", "--output", required=True, help="image to write (.exr)")
    p.set_defaults(func=cmd_snapshot)

    p = sub.add_parser("compare-images", help="image error of A against the reference B: noise-corrected "
                       "relative RMS of luminance and mean FLIP")
    p.add_argument("a", help="image (.exr), e.g. from snapshot")
    p.add_argument("b", help="reference image (.exr), e.g. from render-image")
    p.add_argument("--exposure", type=float, help="exposure of the tone curve FLIP sees (default: the page's, "
                   "from either file)")
    p.set_defaults(func=cmd_compare_images)

    p = sub.add_parser("settings", help="print the default bake settings as JSON")
    p.set_defaults(func=cmd_settings)

    p = sub.add_parser("serve", help="run the baking service")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--data-dir", default="data")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--scheduler", help="Dask scheduler address (tcp://HOST:8786) to run level sets on, "
                   "or 'local' for an embedded 2-process cluster; --data-dir must then be a path "
                   "every Dask worker reads and writes")
    p.add_argument("--max-upload-mb", type=float, default=2048, help="largest accepted upload (default 2048)")
    p.add_argument("--max-voxels", type=_positive_int, default=DEFAULT_MAX_VOXELS,
                   help=f"largest accepted volume in samples, x*y*z (default {DEFAULT_MAX_VOXELS} = 512*512*1024)")
    p.add_argument("--expire-after-days", type=float, default=7, help="finished jobs are deleted after this")
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    p.epilog = "Set ILLUMGRID_TOKEN to require a bearer token on every route."
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("submit", help="send a volume to a running service")
    _add_volume_args(p)
    p.add_argument("--server", default="http://127.0.0.1:8000")
    p.add_argument("--settings", help="JSON file of bake settings")
    p.add_argument("--tolerance", help="bake in rounds until the estimated error meets this (e.g. 3%%)")
    p.add_argument("--budget", help="with --tolerance: stop before a round that would overrun this: trace "
                   "seconds (300, 300s, 5min) or rays (2e9rays)")
    p.add_argument("--wait", action="store_true", help="poll with a progress bar until done")
    p.set_defaults(func=cmd_submit)

    p = sub.add_parser("status", help="show a job's state")
    p.add_argument("id")
    p.add_argument("--server", default="http://127.0.0.1:8000")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("demo", help="start the service, bake a demo volume through it, print the viewer URL")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--data-dir", default="data")
    p.add_argument("--name", default="head")
    p.add_argument("--size", type=int, default=100)
    p.set_defaults(func=cmd_demo)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from pydantic import ValidationError

    from illumgrid.service.errors import validation_message
    from illumgrid.worker.formats import VolumeError
    from illumgrid.service.tasks import RunnerError
    from illumgrid.worker.bake import BakeError
    from illumgrid.cli.movie import MovieError
    from illumgrid.cli.publish import PublishError

    try:
        return args.func(args)
    except (CliError, VolumeError, BakeError, RunnerError, PublishError, MovieError) as e:
        print(f"illumgrid {args.command}: {e}", file=sys.stderr)
        return 2
    except ValidationError as e:
        print(f"illumgrid {args.command}: invalid settings: {validation_message(e.errors())}",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
