"""Command line: ``ibmgpu VERB SCENE [options] --out FILE`` (DESIGN.md).

Verbs: ``hull``, ``color``, ``carve``, ``stereo``, ``graphcut``, ``levelset`` (reconstructions of a scene folder),
``calibrate`` (Zhang, from chessboards), ``demo`` (the bundled scene), ``info`` (versions, backends, devices),
``bench`` (the perf runner). Each verb parses, checks its outputs, calls one library function
(:mod:`ibmgpu.pipelines`) and prints.
The output's extension picks the format. Bad input prints one line and exits 2, before any work where it can be
known then; an output is never half-written, never one of the run's inputs; Ctrl-C exits 130 with one line.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.metadata
import importlib.resources
import inspect
import os
import platform
import re
import sys
import traceback
from pathlib import Path

import numpy as np

from . import backends
from .errors import BackendUnavailableError, InputError, MemoryBudgetError
from .mesh import DEFAULT_SMOOTH_ITERATIONS, MAX_SMOOTH_ITERATIONS, MESH_SUFFIXES, volume_surface
from .outputs import WriteError, check_output, check_outputs, install_signal_handlers, report_write_error
from .pipelines import Execution

DEMO_SCENE = "dinoSparseRing"
# The published tight bounding box of the bundled dino (its README.txt).
DEMO_BBOX = ((-0.061897, -0.018874, -0.057845), (0.010897, 0.068227, 0.015495))
VOLUME_SUFFIXES = (".npz", *MESH_SUFFIXES)
TSDF_RESOLUTION = 128  # stereo --fuse tsdf's grid unless --resolution says otherwise
NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
MAX_BOARD = 100  # inner corners along one side of a chessboard


def bundled_scene_path(name: str = DEMO_SCENE) -> Path:
    """Folder of a scene shipped inside the package (``ibmgpu/data/<name>``)."""
    path = Path(str(importlib.resources.files("ibmgpu") / "data" / name))
    if not path.is_dir():
        raise FileNotFoundError(f"bundled scene {name!r} is missing from the installation ({path})")
    return path


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def cmd_info(args: argparse.Namespace) -> int:
    """Print versions, the backends that start here and their devices."""
    from . import __version__

    print(f"ibmgpu {__version__}  Python {platform.python_version()}  {platform.machine()} {platform.system()}")
    for package in (
        "numpy",
        "warp-lang",
        "taichi",
        "opencv-python-headless",
        "trimesh",
        "scipy",
        "scikit-image",
        "PyMaxflow",
    ):
        print(f"  {package:24s} {_version(package)}")
    print(f"CUDA devices (driver): {backends.cuda_device_count()}")
    print("backends:")
    for backend, devices in backends.available().items():
        started = []
        for device in devices:
            try:
                backends.start_backend(backend, device)
                started.append(device)
            except BackendUnavailableError as error:
                started.append(f"{device} (unavailable: {error})")
        print(f"  {backend:8s} {', '.join(started)}")
    cpu_auto = backends.choose_backend("auto", "cpu")
    print(f"auto on cpu -> {cpu_auto}")
    return 0


VIEW_ITEM = re.compile(r"^([0-9]+)(?:-([0-9]+))?$")


def parse_views(text: str | None, n_views: int, option: str = "--views", of: str = "the scene has") -> list[int] | None:
    """``"0,3,5"`` or ``"0-7,9"`` -> view indices (checked against ``n_views``; ranges ascending, no repeats).

    ``of`` names what the indices count in messages ("the scene has", "the views used are")."""
    if text is None:
        return None
    views: list[int] = []
    for part in text.split(","):
        match = VIEW_ITEM.match(part.strip())
        if match is None:
            raise InputError(f"{option} must be a list like 0,3,5 or 0-7 (ASCII digits), got {text!r}")
        first, last = int(match.group(1)), int(match.group(2) or match.group(1))
        if last < first:
            raise InputError(f"{option} {text!r}: the range {part} runs backwards; write {last}-{first}")
        if last >= n_views:  # checked before the range is expanded: 0-100000000 is one bad range
            raise InputError(f"{option} {part.strip()} does not exist: {of} views 0..{n_views - 1}")
        views.extend(range(first, last + 1))
    repeated = sorted({v for v in views if views.count(v) > 1})
    if repeated:
        raise InputError(
            f"{option} {text!r} names views {repeated[:5]}{'...' if len(repeated) > 5 else ''} more than once"
        )
    return views


def silhouette_options(args: argparse.Namespace):
    from .silhouettes import SilhouetteOptions

    return SilhouetteOptions(
        method=args.silhouettes,
        level=args.silhouette_level,
        dilate=args.dilate,
        erode=args.erode,
        key=None if args.key is None else tuple(args.key),
        key_distance=args.key_distance,
        background=args.background,
    )


def load(args: argparse.Namespace):
    """The scene of ``args.scene``, its loader's notes printed (the backend and device are checked first)."""
    from .scene import load_scene

    backends.choose_backend(args.backend, args.device)
    scene = load_scene(args.scene, allow_truncated=args.allow_truncated)
    for note in scene.notes:
        print(f"scene: {note}")
    if getattr(args, "max_image_size", None) is not None:
        scene, line = scene.downscaled(args.max_image_size)
        print(f"scene: {line or f'no view is larger than --max-image-size {args.max_image_size}: used as they are'}")
    return scene


def run_inputs(args: argparse.Namespace, scene) -> list[Path]:
    """Every file the run reads: the scene's (images, masks, camera files) and ``--background`` frames."""
    from .io.images import folder_images
    from .pipelines import scene_files

    background = getattr(args, "background", None)
    return scene_files(scene) + (folder_images(background) if background else [])


def log(message: str) -> None:
    """Pipeline messages: warnings to stderr, the rest to stdout."""
    print(message, file=sys.stderr if message.startswith("warning:") else sys.stdout)


def hull_arguments(args: argparse.Namespace, scene) -> dict:
    """Keyword arguments of :func:`ibmgpu.pipelines.scene_hull` from the parsed options."""
    return dict(
        resolution=args.resolution,
        silhouettes=silhouette_options(args),
        views=parse_views(args.views, len(scene)),
        bbox=args.bbox,
        execution=execution(args),
    )


def execution(args: argparse.Namespace):
    """The :class:`ibmgpu.pipelines.Execution` of the parsed ``--backend``, ``--device``, ``--quiet``."""
    return Execution(backend=args.backend, device=args.device, progress=not args.quiet, log=log)


def options_from(args: argparse.Namespace, options_class) -> dict:
    """The parsed values of an options dataclass's fields (each option's ``dest`` is the field's name)."""
    return {
        field.name: getattr(args, field.name)
        for field in dataclasses.fields(options_class)
        if hasattr(args, field.name)
    }


def hull_options(args: argparse.Namespace) -> dict:
    from .visual_hull import HullOptions

    return options_from(args, HullOptions)


def print_hull(run) -> None:
    if run.cells_tested:
        print(f"octree: cells tested per level {run.cells_tested}")
    lo, hi = run.volume.occupied_bbox()
    print(
        f"hull: {run.volume.n_occupied} voxels in {run.seconds:.3f} s ({run.backend}); "
        f"occupied box {np.round(lo, 5).tolist()} - {np.round(hi, 5).tolist()}"
    )


def write_hull(run, outputs: list[Path], args: argparse.Namespace) -> None:
    from .pipelines import write_volume

    for path in outputs:
        colour = path.suffix.lower() in MESH_SUFFIXES and not args.no_color
        images = run.scene.images if colour else None
        summary = write_volume(run.volume, path, cameras=run.scene.cameras, images=images, smooth=args.smooth)
        print(f"wrote {path} ({summary})")


def texture_outputs(args: argparse.Namespace, out: Path) -> dict[str, Path]:
    """With ``--texture``: the files besides ``out`` (an OBJ's .mtl and .png) for the output checks; the output must
    be .glb or .obj (InputError otherwise). Without: none."""
    from .texture import textured_outputs

    return {f"--out ({p.suffix})": p for p in textured_outputs(out)[1:]} if getattr(args, "texture", False) else {}


def write_textured(args: argparse.Namespace, mesh, path: Path, cameras, images) -> None:
    """``--texture``: the mesh textured from the views (ibmgpu.texture; zero-area faces dropped), written to path."""
    from .texture import TextureOptions, write_textured_mesh

    options = TextureOptions(drop_degenerate=True)
    summary = write_textured_mesh(mesh, path, cameras, images, options, backend=args.backend, device=args.device)
    print(f"wrote {path} ({summary})")


def check_render(args: argparse.Namespace) -> Path | None:
    """The ``--render`` PNG path, checked (None without the option)."""
    return check_output(args.render, (".png",), "--render") if args.render else None


def write_render(args: argparse.Namespace, path: Path, results, scene, images, what: str) -> None:
    """``--render``: the result(s) (one, or {label: result}) seen from ``SHEET_VIEWS`` views spread around the first,
    each above its input image (:func:`ibmgpu.render.contact_sheet`), written to ``path``."""
    from .render import SHEET_VIEWS, contact_sheet, result_centre, save_png, spread_views

    first = next(iter(results.values())) if isinstance(results, dict) else results
    views = spread_views(scene.cameras, result_centre(first), SHEET_VIEWS)
    sheet = contact_sheet(
        results, scene.cameras, images, names=scene.names, views=views, title=what, backend=args.backend,
        device=args.device,
    )  # fmt: skip
    save_png(sheet, path)
    shown = ", ".join(scene.names[v] for v in views)
    print(f"wrote {path} ({sheet.shape[1]}x{sheet.shape[0]} px: views {shown} spread around the result, each above "
          "its image)")  # fmt: skip


def cmd_hull(args: argparse.Namespace) -> int:
    from .pipelines import scene_hull

    if Path(args.out).suffix.lower() == ".zarr" or args.tile or args.workers or args.scheduler or args.mesh:
        from .tiles import hull_verb  # the tiled path: zarr store, Dask cluster, marching cubes by blocks

        return hull_verb(args, load(args))
    out = check_output(args.out, (*VOLUME_SUFFIXES, ".zarr"))  # .zarr went to the tiled path above
    render = check_render(args)
    scene = load(args)
    check_outputs({"--out": out, "--render": render, **texture_outputs(args, out)}, run_inputs(args, scene))
    run = scene_hull(scene, octree=args.octree, **hull_arguments(args, scene), **hull_options(args))
    print_hull(run)
    if args.texture:
        write_textured(args, volume_surface(run.volume, args.smooth), out, run.scene.cameras, run.scene.images)
    else:
        write_hull(run, [out], args)
    if render is not None:
        write_render(args, render, {"hull": run.volume}, run.scene, run.scene.images,
                     f"visual hull: {run.volume.n_occupied} voxels")  # fmt: skip
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The bundled dinoSparseRing (or SCENE) through ``ibmgpu reconstruct`` (draft quality by default); the last
    line printed is the report's path. Folders of ``--out`` that do not exist are created (removed on failure)."""
    from .pipeline.cli import run_reconstruct

    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {out_dir}: is a file; demo writes a reconstruction folder")
    existing = next(p for p in (out_dir, *out_dir.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"--out {out_dir}: {existing} is not a writable folder")
    scene = args.scene or bundled_scene_path()
    created = [p for p in out_dir.parents if not p.exists()]
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    try:
        run_reconstruct(args, scene)
    except BaseException:
        for folder in created:  # leave no empty folders behind (innermost first)
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    return 0


def cmd_photo(args: argparse.Namespace) -> int:
    """Voxel colouring (``color``) or space carving (``carve``), then the outputs and a rendering."""
    from .photo import ConsistencyOptions
    from .pipelines import scene_photo, write_volume

    out = check_output(args.out, VOLUME_SUFFIXES)
    if args.points and out.suffix.lower() != ".ply":
        raise InputError("--points writes a .ply point cloud")
    render = check_render(args)
    scene = load(args)
    check_outputs({"--out": out, "--render": render, **texture_outputs(args, out)}, run_inputs(args, scene))
    run = scene_photo(
        scene, verb=args.verb, max_rounds=args.max_rounds, **options_from(args, ConsistencyOptions),
        **hull_arguments(args, scene),
    )  # fmt: skip
    for note in getattr(run.volume, "report", None).notes if getattr(run.volume, "report", None) else []:
        print(note)  # the consistency bound and where it came from, and any back-off of the collapse guard
    if run.report is not None:
        for round_index, direction, tested, carved in run.report.passes:
            print(f"  round {round_index} sweep {direction}: tested {tested}, carved {carved}")
    print(run.summary)
    if args.texture:
        write_textured(args, volume_surface(run.volume, args.smooth), out, run.scene.cameras, run.scene.images)
    else:
        print(f"wrote {out} ({write_volume(run.volume, out, smooth=args.smooth, points=args.points)})")
    if render is not None:
        label = "coloured" if args.verb == "color" else "carved"
        write_render(args, render, {label: run.volume}, run.scene, run.scene.images,
                     f"{'voxel colouring' if args.verb == 'color' else 'space carving'}: {run.volume.n_occupied} "
                     "voxels")  # fmt: skip
    return 0


def cmd_stereo(args: argparse.Namespace) -> int:
    """Plane sweep for one reference view (depth map or its points), or fused points over all views."""
    import numpy as np

    from .mesh import save_mesh, save_points
    from .pipelines import scene_stereo
    from .render import save_png
    from .stereo import FusionOptions, PlaneSweepOptions, colour_depth, write_pfm
    from .tsdf import TSDFOptions

    suffixes = {None: (".pfm", ".png", ".ply"), "points": (".ply",), "tsdf": VOLUME_SUFFIXES}
    suffixes = {**suffixes, "poisson": MESH_SUFFIXES}[args.fuse]
    out = check_output(args.out, suffixes)
    render = check_render(args)
    if args.texture and args.fuse != "tsdf":
        raise InputError("--texture needs --fuse tsdf (the verb's only mesh output)")
    scene = load(args)
    check_outputs({"--out": out, "--render": render, **texture_outputs(args, out)}, run_inputs(args, scene))
    views = parse_views(args.views, len(scene))
    n_used = len(scene) if views is None else len(views)
    of = "the scene has" if views is None else f"--views {args.views} gives"
    sources = parse_views(args.sources, n_used, "--sources", of)
    if args.fuse and args.ref is not None:
        raise InputError("--ref does not apply with --fuse (every view is a reference)")
    ref = 0 if args.ref is None else args.ref
    if not 0 <= ref < n_used:
        raise InputError(f"--ref {ref} does not exist: {of} views 0..{n_used - 1} (indices into the views used)")
    fuse = options_from(args, FusionOptions) if args.fuse in ("points", "poisson") else None
    if fuse is not None and fuse["min_agree"] is None:  # not given: the fusion's default
        del fuse["min_agree"]
    for flag, value in (("--resolution", args.resolution), ("--truncation", args.truncation)):
        if value is not None and args.fuse != "tsdf":
            raise InputError(f"{flag} applies only with --fuse tsdf (the grid the depth maps are fused on)")
    tsdf = (
        TSDFOptions(truncation=args.truncation, min_agree=args.min_agree, tolerance=args.tolerance)
        if args.fuse == "tsdf"
        else None
    )
    if args.workers is not None and args.scheduler is not None:
        raise InputError("give --workers N (a local cluster) or --scheduler tcp://HOST:PORT, not both")
    from .tiles import close, connect

    client = connect(args.scheduler, args.workers) if (args.scheduler or args.workers) else None
    try:
        run = scene_stereo(
            scene,
            refs=None if args.fuse else [ref],
            sources=sources,
            views=views,
            silhouettes=None if args.silhouettes is None else silhouette_options(args),
            bbox=args.bbox,
            depth_range=None if args.depth_range is None else tuple(args.depth_range),
            fuse=fuse,
            tsdf=tsdf,
            resolution=TSDF_RESOLUTION if args.resolution is None else args.resolution,
            client=client,
            execution=execution(args),
            **options_from(args, PlaneSweepOptions),
        )
    finally:
        if client is not None:
            close(client)
    sgm = f", SGM p1={args.smoothness[0]} p2={args.smoothness[1]}" if args.smoothness else ""
    print(f"{len(run.maps)} depth map(s), {args.n_planes} planes, {args.cost} w{args.window}{sgm}, {run.seconds:.2f} s")
    if run.fused is not None:
        points, colours, reprojection = run.fused
        for note in run.fused.notes:  # the tolerance and min_confidence chosen from the maps, and why
            print(note)
        if args.fuse == "poisson":
            from .poisson import poisson_mesh

            normals = run.fused.normals
            has = np.isfinite(normals).all(axis=1)  # the depth maps' normals, merged with the points
            print(f"poisson: {int(has.sum())} of {len(points)} fused points have a normal from their depth maps")
            mesh = poisson_mesh(points[has], normals[has], colors=colours[has], log=print)
            save_mesh(mesh, out)
            print(
                f"wrote {out} ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight={mesh.is_watertight})"
            )
            if render is not None:
                write_render(args, render, {"poisson": mesh}, run.scene, run.images,
                             f"screened Poisson mesh of the fused points: {len(mesh.faces)} faces")  # fmt: skip
            return 0
        save_points(points, out, colours, normals=run.fused.normals)
        print(f"wrote {out} ({len(points)} fused points with normals, median reprojection {reprojection:.3f} px)")
        if render is not None:
            import trimesh

            write_render(args, render, {"fused points": trimesh.PointCloud(points, colors=colours)}, run.scene,
                         run.images, f"fused stereo points: {len(points)}")  # fmt: skip
        return 0
    if run.tsdf is not None:  # its choices were logged as they were made
        if out.suffix.lower() == ".npz":
            run.tsdf.volume.save(out)
            print(f"wrote {out} ({run.tsdf.volume.n_occupied} voxels inside, the choices kept)")
            if render is not None:
                write_render(args, render, {"tsdf": run.tsdf.volume}, run.scene, run.images,
                             f"TSDF fusion: {run.tsdf.volume.n_occupied} voxels inside")  # fmt: skip
            return 0
        mesh = run.tsdf.to_mesh()
        if len(mesh.faces) == 0:
            raise InputError("the TSDF has no surface: no depth map measured the box (check the views and --bbox)")
        specks = mesh.metadata["specks"]
        if specks["pieces"]:
            print(
                f"tsdf: dropped {specks['pieces']} specks ({specks['faces']} faces, each under 1 % of the largest "
                "piece)"
            )
        if args.texture:
            write_textured(args, mesh, out, run.scene.cameras, run.images)
        else:
            save_mesh(mesh, out)
            print(
                f"wrote {out} ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight={mesh.is_watertight})"
            )
        if render is not None:
            write_render(args, render, {"tsdf": mesh}, run.scene, run.images,
                         f"TSDF fusion: the mesh of its zero level, {len(mesh.faces)} faces")  # fmt: skip
        return 0
    depth_map = run.maps[0]
    if out.suffix.lower() == ".pfm":
        write_pfm(out, depth_map.depth)
    elif out.suffix.lower() == ".png":
        save_png(colour_depth(depth_map.depth), out)
    else:
        points, colours = depth_map.points(run.images[depth_map.ref])
        save_points(points, out, colours)
    print(f"wrote {out} ({np.isfinite(depth_map.depth).mean() * 100:.1f} % of pixels with a depth)")
    if render is not None:
        from .render import TILE_SIDE, depth_picture

        picture = depth_picture(depth_map.depth, image=run.images[depth_map.ref], longest=TILE_SIDE)
        save_png(picture, render)
        print(f"wrote {render} ({picture.shape[1]}x{picture.shape[0]} px: {run.scene.names[depth_map.ref]} beside its "
              "depth map and the colour scale)")  # fmt: skip
    return 0


def cmd_graphcut(args: argparse.Namespace) -> int:
    """Silhouettes -> visual hull -> volumetric graph cut (Vogiatzis et al.) -> mesh coloured from the views."""
    from .graphcut import GraphCutOptions
    from .pipelines import scene_graphcut, scene_hull, write_volume

    out = check_output(args.out, VOLUME_SUFFIXES)
    render = check_render(args)
    scene = load(args)
    check_outputs({"--out": out, "--render": render, **texture_outputs(args, out)}, run_inputs(args, scene))
    options = GraphCutOptions(**options_from(args, GraphCutOptions))
    options.validate()  # before the hull: a bad option is known now
    hull_run = scene_hull(scene, octree=args.octree, **hull_arguments(args, scene), **hull_options(args))
    result = scene_graphcut(hull_run, options, execution=execution(args))
    print_hull(hull_run)
    stages = ", ".join(f"{name} {seconds:.2f} s" for name, seconds in result.timings.items())
    print(
        f"cut: {result.volume.n_occupied} voxels of the hull's {hull_run.volume.n_occupied} "
        f"(band {int(result.band.sum())}, inner surface {result.offset:.4g} deep); "
        f"flow {result.flow:.6g} = cut {result.cut_value:.6g}; {stages}"
    )
    colour = out.suffix.lower() in MESH_SUFFIXES and not args.no_color
    images = (
        [hull_run.scene.images[v] for v in range(len(hull_run.scene))] if colour or render or args.texture else None
    )
    if args.texture:
        write_textured(args, volume_surface(result.volume, args.smooth), out, hull_run.scene.cameras, images)
    else:
        summary = write_volume(
            result.volume, out, cameras=hull_run.scene.cameras, images=images if colour else None, smooth=args.smooth
        )
        print(f"wrote {out} ({summary})")
    if render is not None:
        what = f"graph cut: {result.volume.n_occupied} voxels of the hull's {hull_run.volume.n_occupied}"
        write_render(args, render, {"hull": hull_run.volume, "graph cut": result.volume}, hull_run.scene, images, what)
    return 0


def cmd_levelset(args: argparse.Namespace) -> int:
    """Silhouettes -> visual hull (-> graph cut) -> level-set evolution (Faugeras & Keriven) -> mesh of phi's zero."""
    from .graphcut import GraphCutOptions
    from .levelset import LevelSetOptions, volumetric_level_set
    from .mesh import save_mesh
    from .pipelines import scene_graphcut, scene_hull

    out = check_output(args.out, VOLUME_SUFFIXES)
    render = check_render(args)
    scene = load(args)
    check_outputs({"--out": out, "--render": render, **texture_outputs(args, out)}, run_inputs(args, scene))
    options = LevelSetOptions(
        smoothness=args.smoothness, threshold=args.threshold, band=args.band, depth=args.depth, steps=args.steps,
        graphcut=GraphCutOptions(sigma=args.sigma),
    )  # fmt: skip
    options.validate()  # before the hull: a bad option is known now
    hull_run = scene_hull(scene, octree=args.octree, **hull_arguments(args, scene), **hull_options(args))
    print_hull(hull_run)
    run = execution(args)
    initial = None
    if args.start == "graphcut":
        initial = scene_graphcut(hull_run, GraphCutOptions(), execution=run).volume
        print(f"start: the graph cut ({initial.n_occupied} voxels)")
    images = [hull_run.scene.images[v] for v in range(len(hull_run.scene))]
    result = volumetric_level_set(
        hull_run.scene.cameras, images, hull_run.volume, options, initial=initial, backend=run.backend,
        device=run.device, log=None if args.quiet else print,
    )  # fmt: skip
    stages = ", ".join(f"{name} {seconds:.2f} s" for name, seconds in result.timings.items())
    print(f"level set: {result.steps} steps of dt {result.dt:.3g}, energy {result.energies[-1][1]:.6g}; {stages}")
    mesh = result.to_mesh() if out.suffix.lower() != ".npz" or render is not None else None
    if out.suffix.lower() == ".npz":
        result.volume.save(out)
        print(f"wrote {out} ({result.volume.n_occupied} voxels)")
    elif args.texture:
        write_textured(args, mesh, out, hull_run.scene.cameras, images)
    else:
        save_mesh(mesh, out)
        print(f"wrote {out} ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight={mesh.is_watertight})")
    if render is not None:
        write_render(args, render, {"level set": mesh}, hull_run.scene, images,
                     f"level set: phi's zero level, {len(mesh.faces)} faces")  # fmt: skip
    return 0


def _board_size(text: str) -> tuple[int, int]:
    try:
        columns, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--board must be COLUMNSxROWS inner corners, e.g. 9x6, got {text!r}") from None
    if not (2 <= columns <= MAX_BOARD and 2 <= rows <= MAX_BOARD):
        raise InputError(f"--board needs 2..{MAX_BOARD} inner corners each way, got {text!r}")
    return columns, rows


def _image_list(patterns: list[str]) -> list[Path]:
    """Paths from file names, glob patterns or folders (their images, sorted); a file named twice is an error."""
    import glob

    from .io.images import folder_images

    paths: list[Path] = []
    for pattern in patterns:
        if Path(pattern).is_dir():
            found = folder_images(pattern)
        else:
            found = sorted(Path(p) for p in glob.glob(pattern)) or ([Path(pattern)] if Path(pattern).exists() else [])
        if not found:
            raise FileNotFoundError(f"no image matches {pattern!r}")
        paths += found
    seen: dict[Path, Path] = {}
    for path in paths:
        if path.resolve() in seen:
            raise InputError(f"{path} is given twice (also as {seen[path.resolve()]}): each view of the board once")
        seen[path.resolve()] = path
    return paths


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Chessboard images -> Zhang calibration (or a stereo pair) -> cameras.json (+ a residual picture)."""
    from .io.calibration_json import write_calibration
    from .pipelines import calibrate_images, residual_picture

    out = check_output(args.out, (".json",))
    render = check_output(args.render, (".png",), "--render") if args.render else None
    if not (np.isfinite(args.square) and 1e-9 <= args.square <= 1e9):
        raise InputError(f"--square must be a length in 1e-9..1e9 (the unit of the poses), got {args.square}")
    columns, rows = _board_size(args.board)
    right_paths = None
    if args.stereo:
        if args.images:
            raise InputError("give either IMAGES or --stereo LEFT RIGHT, not both")
        paths, right_paths = _image_list([args.stereo[0]]), _image_list([args.stereo[1]])
    else:
        paths = _image_list(args.images)
    check_outputs({"--out": out, "--render": render}, paths + (right_paths or []))
    run = calibrate_images(
        paths, (columns, rows, args.square), right_paths=right_paths,
        execution=Execution(progress=not args.quiet, log=log),
    )  # fmt: skip
    board_info = {"columns": columns, "rows": rows, "square": args.square}
    if run.pair is not None:
        pair = run.pair
        write_calibration(out, pair, paths, board_info, right_image_paths=right_paths)
        print(
            f"left RMS {pair.left.rms:.4f} px, right RMS {pair.right.rms:.4f} px, pair RMS {pair.rms:.4f} px; "
            f"t = {np.round(pair.t, 4).tolist()} (baseline {np.linalg.norm(pair.t):.4f} board units)"
        )
    else:
        write_calibration(out, run.calibration, paths, board_info)
    K, calibration = run.calibration.K, run.calibration
    print(
        f"{len(paths)} views: RMS {calibration.rms:.4f} px; fx {K[0, 0]:.3f} fy {K[1, 1]:.3f} cx {K[0, 2]:.3f} "
        f"cy {K[1, 2]:.3f}; dist {np.round(calibration.dist, 5).tolist()}"
    )
    print(f"wrote {out}")
    if render is not None:
        worst = residual_picture(render, paths, run.corners, calibration.residuals)
        print(f"wrote {render} (the worst view, {paths[worst].name})")
    return 0


def cmd_sfm(args: argparse.Namespace) -> int:
    """A folder of photos -> structure from motion -> a scene folder that every verb reads (COLMAP model)."""
    from .io.colmap import check_image_name
    from .io.images import folder_images
    from .outputs import check_output_folder
    from .structure_from_motion.incremental import IncrementalOptions
    from .structure_from_motion.pipeline import mask_files, sfm
    from .structure_from_motion.scene_folder import write_scene

    backends.choose_backend(args.backend, args.device)
    paths = folder_images(args.images)
    if not paths:
        raise InputError(f"no images (.png, .jpg, ...) in {args.images}")
    if not args.out.strip():
        raise InputError("--out must name a folder, got an empty string")
    out = check_output_folder(args.out, overwrite=args.overwrite)
    render = check_render(args)
    check_outputs({"--render": render}, paths)
    inputs = {"the images": Path(args.images), **({"the masks": Path(args.masks)} if args.masks else {})}
    for what, folder in inputs.items():  # the output folder is written anew: refuse before any work
        if folder.resolve().is_relative_to(out.resolve()) or out.resolve() == folder.resolve():
            raise InputError(f"--out {out} holds {what} ({folder}), and is written anew: choose another --out")
    if args.masks and not Path(args.masks).is_dir():
        raise InputError(f"--masks {args.masks}: the folder does not exist")
    if args.focal not in (None, "self") and not 1 <= args.focal <= 1e6:
        raise InputError(f"--focal must be a focal length in pixels in 1..1e6 (or self), got {args.focal:g}")
    for path in paths:  # names the scene folder cannot hold: refused before the work, not after it
        check_image_name(path.name, "sfm")
    options = IncrementalOptions(**options_from(args, IncrementalOptions))
    if args.workers is not None and args.scheduler is not None:
        raise InputError("give --workers N (a local cluster) or --scheduler tcp://HOST:PORT, not both")
    from .tiles import close, connect

    client = connect(args.scheduler, args.workers) if (args.scheduler or args.workers) else None
    try:
        result = sfm(
            paths, focal=args.focal, masks=args.masks, order=args.order, options=options,
            allow_truncated=args.allow_truncated, densify=args.densify, client=client, execution=execution(args),
        )  # fmt: skip
    finally:
        if client is not None:
            close(client)
    masks = mask_files(args.masks, [p.name for p in paths]) if args.masks else None
    write_scene(result, out, paths, link=args.link, overwrite=args.overwrite, mask_paths=masks)
    errors = result.reprojection_error[result.registered]
    print(
        f"registered {len(result.registered)} of {len(result.names)} images, {len(result.points)} points, "
        f"mean reprojection error {np.nanmean(errors):.3f} px; focal {result.choices['focal_px']} px "
        f"(from: {result.focal_source})"
    )
    print(f"wrote {out} (sparse/ COLMAP model, sparse/points.ply, images/{', masks/' if masks else ''}, sfm.json)")
    if render is not None:
        import trimesh

        from .scene import load_scene

        written = load_scene(out)  # the registered views, as every verb will read them
        cloud = trimesh.PointCloud(result.points, colors=result.colors)
        what = f"structure from motion: {len(result.points)} points, {len(written)} views registered"
        write_render(args, render, {"sparse points": cloud}, written, written.images, what)
    return 0


def cmd_bench(bench_args: list[str]) -> int:
    """Run the benchmarks in ``perf/`` (needs a source checkout); every argument goes to ``perf/run.py``."""
    runner = Path(__file__).resolve().parent.parent / "perf" / "run.py"
    if not runner.is_file():
        raise FileNotFoundError(f"perf/run.py not found next to the package ({runner}); bench needs a source checkout")
    import runpy

    sys.argv = [str(runner), *bench_args]
    runpy.run_path(str(runner), run_name="__main__")
    return 0


def _defaults(options_class) -> dict:
    """Field name -> default of an options dataclass (the CLI's defaults are the API's)."""
    return {f.name: f.default for f in dataclasses.fields(options_class)}


def _int_in(low: int, high: int | None = None):
    """An argparse type: a whole number in ``[low, high]``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(
                f"must be {low}..{high}, got {value}" if high else f"must be at least {low}, got {value}"
            )
        return value

    return parse


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not np.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _focal(text: str) -> float | str:
    """--focal: a number of pixels, or ``self``."""
    return "self" if text.strip().lower() == "self" else _finite(text)


class _DefaultsShown(argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows each option's default, except where there is none to show (None, or a required option)."""

    def _get_help_string(self, action):
        if action.default is None or action.required or action.default is argparse.SUPPRESS:
            return action.help
        return super()._get_help_string(action)


def add_options(parser, *rows: tuple) -> None:
    """Add options from rows ``(flag, kind, default, help)``: ``kind`` is a parser of the value (e.g.
    :func:`_finite`), ``bool`` for a flag, or a tuple of the allowed choices; ``flag`` may be ``"--lambda=balloon"``
    to store under another name; a row may end with a ``nargs`` count and its ``metavar`` names."""
    for flag, kind, default, text, *shape in rows:
        flag, _, dest = flag.partition("=")
        extra = {"dest": dest} if dest else {}
        if shape:
            extra.update(nargs=shape[0], metavar=shape[1])
        elif dest and kind is not bool:
            extra["metavar"] = flag.lstrip("-").upper()  # the option's name, not the field's
        if kind is bool:
            parser.add_argument(flag, action="store_true", help=text, **extra)
        elif isinstance(kind, tuple):
            parser.add_argument(flag, choices=kind, type=type(kind[0]), default=default, help=text, **extra)
        else:
            parser.add_argument(flag, type=kind, default=default, help=text, **extra)


def build_parser() -> argparse.ArgumentParser:
    from .graphcut import GraphCutOptions
    from .levelset import LEVEL_SET_SIGMA, LevelSetOptions
    from .photo import ConsistencyOptions, space_carving
    from .silhouettes import SilhouetteOptions
    from .stereo import FusionOptions, PlaneSweepOptions
    from .structure_from_motion.incremental import IncrementalOptions
    from .tsdf import MIN_AGREE
    from .visual_hull import HullOptions

    formatter = _DefaultsShown
    parser = argparse.ArgumentParser(prog="ibmgpu", description=__doc__.splitlines()[0], formatter_class=formatter)
    parser.add_argument("--version", action="version", version=f"ibmgpu {_version('ibmgpu')}")
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    hull, photo = _defaults(HullOptions), _defaults(ConsistencyOptions)
    sweep, fusion = _defaults(PlaneSweepOptions), _defaults(FusionOptions)
    cut, silhouette = _defaults(GraphCutOptions), _defaults(SilhouetteOptions)
    level = _defaults(LevelSetOptions)
    positive, whole = _int_in(1), _int_in(0)
    max_rounds = inspect.signature(space_carving).parameters["max_rounds"].default
    methods = ("auto", "masks", "threshold", "chroma", "background")

    def verb(name: str, description: str, run) -> argparse.ArgumentParser:
        sub = verbs.add_parser(name, help=description, description=description, formatter_class=formatter)
        sub._negative_number_matcher = NEGATIVE_NUMBER  # "--bbox -6.2e-02 ...": a value, not an option
        sub.set_defaults(run=run)
        return sub

    def scene_options(sub: argparse.ArgumentParser, *, grid: bool = True, scene_required: bool = True) -> None:
        sub.add_argument(
            "scene", nargs=None if scene_required else "?", default=None,
            help="scene folder (Middlebury, Oxford, COLMAP, NeRF, ibmgpu cameras.json)",
        )  # fmt: skip
        add_options(
            sub,
            ("--backend", (*backends.BACKENDS, "auto"), "auto", "kernel backend (auto: the fastest measured here)"),
            ("--device", str, "cpu", "cpu, cuda or cuda:N"),
            *([("--resolution", positive, 128, "voxels along the longest side of the box")] if grid else []),
            ("--bbox", _finite, None, "reconstruction box (default: from the silhouettes)", 6,
             ("X0", "Y0", "Z0", "X1", "Y1", "Z1")),
            ("--views", str, None, "views to use, e.g. 0,3,5 or 0-7 (default: all, or for silhouette-based passes "
             "the scene's list of views with good silhouettes)"),
            ("--allow-truncated", bool, False, "decode truncated image files (with a warning)"),
            ("--max-image-size", positive, None, "work on the views downscaled to this longer side, px (cameras "
             "scaled with them; default: full size)"),
            ("--quiet", bool, False, "no progress bars"),
        )  # fmt: skip

    def silhouette_options(sub: argparse.ArgumentParser, choices: tuple[str, ...] = methods) -> None:
        add_options(
            sub.add_argument_group("silhouettes"),
            ("--silhouettes", choices, silhouette["method"],
             "auto: the scene's masks/, else the method the image borders call for (printed)"),
            ("--silhouette-level", _finite, silhouette["level"], "threshold method: brightness level 0..1"),
            ("--dilate", whole, silhouette["dilate"], "threshold method: dilation, px"),
            ("--erode", whole, silhouette["erode"], "threshold method: erosion, px"),
            ("--key", _finite, None, "chroma method: backdrop colour 0..255 (default: from each image's border)", 3,
             ("R", "G", "B")),
            ("--key-distance", _finite, silhouette["key_distance"], "chroma method: chromaticity distance from the key "
             "beyond which a pixel is object"),
            ("--background", str, None, "background method: folder of empty-scene frames"),
        )  # fmt: skip

    def hull_options(sub: argparse.ArgumentParser) -> None:
        add_options(
            sub,
            ("--octree", bool, False, "octree (Szeliski 93) instead of the dense grid"),
            ("--conservative", bool, False, "test whole voxel footprints (the hull contains the object)"),
            ("--outside", ("keep", "carve"), hull["outside"], "a voxel outside an image: that view says nothing "
             "(keep) or carves it"),
            ("--min-views", positive, hull["min_views"], "keep voxels seen by at least K views"),
            ("--smooth", _int_in(0, MAX_SMOOTH_ITERATIONS), DEFAULT_SMOOTH_ITERATIONS, "Taubin smoothing steps of "
             "the mesh (the voxel staircase gone; 0: none)"),
            ("--no-color", bool, False, "mesh without vertex colours"),
        )  # fmt: skip
        silhouette_options(sub)

    volume_out = "output: .npz grid, or .ply / .obj / .glb mesh"
    texture_help = "a textured mesh (UV atlas baked from the views): --out .glb, or .obj (+ .mtl and .png beside it)"
    from .render import SHEET_VIEWS, SHEET_WIDTH, TILE_SIDE

    render_help = (
        f"also write a PNG: the result seen from {SHEET_VIEWS} views spread around it, each above its input image "
        f"(tiles <= {TILE_SIDE} px, the sheet <= {SHEET_WIDTH} px wide)"
    )
    sub = verb("hull", "visual hull of a scene", cmd_hull)
    scene_options(sub)
    hull_options(sub)
    sub.add_argument("--out", required=True, help=f"{volume_out}, or .zarr store (tiled, for grids beyond memory)")
    sub.add_argument("--texture", action="store_true", help=texture_help)
    sub.add_argument("--render", metavar="PNG", help=render_help)
    add_options(
        sub.add_argument_group("large grids (ibmgpu.tiles; needs pip install 'ibmgpu[distributed]')"),
        ("--tile", positive, None, "tile side in voxels (default: from the memory budget, printed)"),
        ("--workers", positive, None, "run the tiles on a local Dask cluster of N worker processes"),
        ("--scheduler", str, None, "run the tiles on the Dask scheduler at tcp://HOST:PORT (workers read the "
         "scene's mask files from shared storage)"),
        ("--mesh", str, None, "with a .zarr --out: also its mesh, marched by blocks (.ply / .obj / .glb)"),
    )  # fmt: skip

    for name, description in (
        ("color", "voxel colouring (Seitz & Dyer; cameras on one side of the volume)"),
        ("carve", "space carving to the photo hull (Kutulakos & Seitz)"),
    ):
        sub = verb(name, description, cmd_photo)
        scene_options(sub)
        silhouette_options(sub, (*methods, "none"))
        add_options(
            sub,
            ("--test", ("spread", "noise", "ncc"), photo["test"], "consistency test"),
            (
                "--threshold",
                _finite,
                photo["threshold"],
                "colour spread allowed, levels 0..255 (default: chosen from the images, printed and stored in an .npz)",
            ),
            ("--noise", _finite, photo["noise"], "image noise, levels (--test noise)"),
            (
                "--min-ncc",
                _finite,
                photo["min_ncc"],
                "correlation needed by --test ncc (-1..1; default: chosen from the images)",
            ),
            ("--min-views", positive, photo["min_views"], "judge a voxel only when this many views see it"),
            ("--max-rounds", positive, max_rounds, "carving: rounds of six sweeps at most"),
            ("--points", bool, False, "write the coloured voxels as PLY points"),
            (
                "--smooth",
                _int_in(0, MAX_SMOOTH_ITERATIONS),
                DEFAULT_SMOOTH_ITERATIONS,
                "Taubin smoothing steps of a mesh (the voxel staircase gone; 0: none)",
            ),
            ("--render", str, None, render_help, None, "PNG"),
            ("--out", str, None, "output: .npz grid with colours, .ply / .obj / .glb mesh, or .ply points"),
        )
        sub.add_argument("--texture", action="store_true", help=texture_help)
        sub.set_defaults(out=None)

    sub = verb("stereo", "plane-sweep multi-baseline stereo (depth map, or --fuse all views)", cmd_stereo)
    scene_options(sub, grid=False)
    silhouette_options(sub)
    sub.set_defaults(silhouettes=None)  # none unless asked for (or the scene has masks)
    add_options(
        sub,
        ("--ref", int, None, "reference view, an index into the views used (default: 0)"),
        ("--sources", str, None, "source views, e.g. 1,2 (default: the two nearest cameras)"),
        ("--depth-range", _finite, None, "plane depths (default: the box from the silhouettes or --bbox)", 2,
         ("NEAR", "FAR")),
        ("--planes=n_planes", _int_in(2), sweep["n_planes"], "planes, uniform in inverse depth"),
        ("--cost", ("sssd", "ssad", "sncc"), sweep["cost"], "matching cost"),
        ("--window", positive, sweep["window"], "odd window side, pixels"),
        ("--occlusion", ("sides", "mean"), sweep["occlusion"], "sides: a pixel's cost is the lower of the mean "
         "costs of the sources left and right of the reference (occluding contours); mean: of every source"),
        ("--sgm=smoothness", _finite, None, "semi-global smoothness over the cost volume (cost units; e.g. 0.2 2.0 "
         "for sncc)",
         2, ("P1", "P2")),
        ("--min-agree", _int_in(0), None, f"fusion: other depth maps that must confirm a depth (default: points "
         f"{fusion['min_agree']}; tsdf {MIN_AGREE}, or every other map where there are fewer; 0: tsdf integrates "
         "every depth)"),
        ("--tolerance", _finite, fusion["tolerance"], "fusion (points or tsdf): relative depth agreement (default: "
         "the maps' depth resolution, printed)"),
        ("--min-confidence", _finite, fusion["min_confidence"], "fusion: drop less confident depths (default: "
         "from the maps' confidences, printed)"),
        ("--merge-spacing", _finite, fusion["merge_spacing"], "fusion: merge the points in cells of this side, world "
         "units (default: a pixel's footprint on the surface, printed; 0: keep every point)"),
        ("--resolution", positive, None, f"--fuse tsdf: voxels along the longest side of the box (default "
         f"{TSDF_RESOLUTION})"),
        ("--truncation", _finite, None, "--fuse tsdf: the band's half-width, world units (default: the larger of 3 "
         "voxels and 3 plane steps, printed)"),
        ("--out", str, None, "depth.pfm | depth.png (colour map) | points.ply; with --fuse tsdf a mesh (.ply, .obj, "
         ".glb) or the grid (.npz)"),
    )  # fmt: skip
    add_options(
        sub.add_argument_group("distributed (needs pip install 'ibmgpu[distributed]')"),
        ("--workers", positive, None, "run the sweeps (one per reference) on a local Dask cluster of N workers"),
        ("--scheduler", str, None, "run the sweeps on the Dask scheduler at tcp://HOST:PORT (workers read the "
         "scene's files from shared storage)"),
    )  # fmt: skip
    sub.add_argument(
        "--fuse", nargs="?", const="points", choices=("points", "tsdf", "poisson"), default=None,
        help="every view as reference, fused into coloured points (--fuse, --fuse points), a TSDF whose zero level "
        "is the mesh (--fuse tsdf; closed by the silhouettes' hull when there are silhouettes), or the points' "
        "screened Poisson mesh (--fuse poisson; normals from the depth maps; Open3D, the extra ibmgpu[poisson])",
    )  # fmt: skip
    sub.add_argument("--texture", action="store_true", help=f"with --fuse tsdf: {texture_help}")
    sub.add_argument(
        "--render", metavar="PNG", help="also write a PNG: the reference image beside its depth map and the colour "
        f"scale (near / far labelled, grey = no depth); with --fuse: the fused points or mesh seen from {SHEET_VIEWS} "
        "views spread around it, each above its input image",
    )  # fmt: skip

    sub = verb("graphcut", "volumetric graph cut between the hull and an inner surface", cmd_graphcut)
    scene_options(sub)
    hull_options(sub)
    add_options(
        sub,
        ("--lambda=balloon", _finite, cut["balloon"], "ballooning per unit volume, lengths in units of the hull's "
         "size: blobs of radius > 2/lambda of it survive; 0: the minimal surface; default: from the data (printed)"),
        ("--offset", _finite, None, "depth of the inner surface below the hull (world units; default: from the "
         "photo-consistency along the hull's inward normals, printed)"),
        ("--sigma", _finite, cut["sigma"], "NCC -> cost sharpness"),
        ("--max-angle=max_angle_deg", _finite, cut["max_angle_deg"], "views within this angle of the hull normal, °"),
        ("--pair-angle=max_pair_angle_deg", _finite, cut["max_pair_angle_deg"], "correlate views within this angle, °"),
        ("--connectivity", (6, 26), cut["connectivity"], "edges per voxel (26: Cauchy-Crofton weights)"),
        ("--render", str, None, f"{render_help}; the hull's row above the cut's", None, "PNG"),
        ("--out", str, None, volume_out),
    )  # fmt: skip
    sub.add_argument("--texture", action="store_true", help=texture_help)

    sub = verb("levelset", "level-set surface evolution (Faugeras & Keriven) from the hull", cmd_levelset)
    scene_options(sub)
    hull_options(sub)
    add_options(
        sub,
        ("--start", ("hull", "graphcut"), "hull", "the starting surface"),
        ("--smoothness", _finite, level["smoothness"], "area (curvature) weight, a share of the hull's size"),
        ("--threshold", _finite, None, "cost below which matter is kept (default: from the band's costs, printed)"),
        ("--band", _finite, level["band"], "narrow band half-width, voxels"),
        ("--depth", _finite, None, "how far below the hull the surface may go (world units; default: the graph "
         "cut's inner surface)"),
        ("--steps", positive, None, "explicit steps (default: enough to cross the depth twice)"),
        ("--sigma", _finite, LEVEL_SET_SIGMA, "NCC -> cost sharpness"),
        ("--out", str, None, "output: .npz grid, or .ply / .obj / .glb mesh of phi's zero level"),
    )  # fmt: skip
    sub.add_argument("--texture", action="store_true", help=texture_help)
    sub.add_argument("--render", metavar="PNG", help=f"{render_help} (the mesh of phi's zero level)")

    sub = verb("calibrate", "Zhang calibration from chessboard images (or --stereo pair)", cmd_calibrate)
    sub.add_argument("images", nargs="*", help="chessboard images (files, glob patterns or a folder)")
    add_options(
        sub,
        ("--board", str, "9x6", "inner corners, COLUMNSxROWS"),
        ("--square", float, 1.0, "square side (the unit of the poses)"),
        ("--stereo", str, None, "calibrate a pair: two image sets", 2, ("LEFT", "RIGHT")),
        ("--render", str, None, "also write a PNG of the worst view's corners and residuals"),
        ("--quiet", bool, False, "no progress bars"),
        ("--out", str, None, "cameras.json (load_scene reads it)"),
    )

    sub = verb("sfm", "structure from motion: a folder of photos -> a calibrated scene folder", cmd_sfm)
    sub.add_argument("images", help="folder of photos (.png, .jpg, ...) of one object or scene")
    mapper = _defaults(IncrementalOptions)
    add_options(
        sub,
        ("--focal", _focal, None, "focal length in pixels of every image, held fixed; or 'self': from "
         "self-calibration of image triplets where they agree on one (default: EXIF, else a prior; either refined "
         "by bundle adjustment)"),
        ("--masks", str, None, "folder of masks (same file names): features on the object only"),
        ("--order", ("ring", "video", "unordered"), "unordered", "how the photos were taken (picks the pairs to "
         "match when there are many)"),
        ("--max-error", _finite, mapper["max_error"], "reprojection error (px) above which an observation is out"),
        ("--min-angle", _finite, mapper["min_angle"], "smallest triangulation angle of a new point, °"),
        ("--densify", bool, False, "add quasi-dense points by matching propagation between registered "
         "neighbours (low-texture objects; cameras unchanged)"),
        ("--link", bool, False, "link the images into SCENE_DIR/images instead of copying them"),
        ("--overwrite", bool, False, "replace an existing SCENE_DIR (written aside, then swapped in)"),
        ("--render", str, None, f"also write a PNG: the sparse points seen from {SHEET_VIEWS} registered views spread "
         "around them, each above its photo", None, "PNG"),
        ("--allow-truncated", bool, False, "decode truncated image files (with a warning)"),
        ("--workers", positive, None, "features and matching on a local Dask cluster of N worker processes"),
        ("--scheduler", str, None, "features and matching on the Dask scheduler at tcp://HOST:PORT (workers read "
         "the photos from shared storage)"),
        ("--backend", (*backends.BACKENDS, "auto"), "auto", "kernel backend (auto: the fastest measured here)"),
        ("--device", str, "cpu", "cpu, cuda or cuda:N"),
        ("--quiet", bool, False, "no progress bars"),
        ("--out", str, None, "SCENE_DIR to write (must not exist unless --overwrite)"),
    )  # fmt: skip

    from .cli_trifocal import add_trifocal_verb

    add_trifocal_verb(verbs, formatter)
    from .pipeline.cli import add_reconstruct_options, add_reconstruct_verb

    add_reconstruct_verb(verbs, formatter)
    from .cli_segment import add_segment_verb

    add_segment_verb(verbs, formatter)
    from .cli_structured_light import add_structured_light_verb

    add_structured_light_verb(verbs, formatter)
    from .cli_propagate import add_propagate_verb

    add_propagate_verb(verbs, formatter)
    sub = verb("demo", "the bundled dinoSparseRing through reconstruct (draft) and its report", cmd_demo)
    sub.add_argument("scene", nargs="?", default=None, help="another scene or photo folder (default: the bundled)")
    add_reconstruct_options(sub, quality="draft")
    sub.add_argument("--out", default="out/demo", help="the reconstruction folder (report.html in it)")

    verb("info", "versions, backends and devices found", cmd_info)
    sub = verb("bench", "run the perf/ benchmarks; every argument goes to perf/run.py (see its --help)", None)
    sub.add_argument("bench_args", nargs=argparse.REMAINDER, help="arguments of perf/run.py")
    for name in ("hull", "color", "carve", "stereo", "graphcut", "levelset", "calibrate", "sfm"):
        _require_out(verbs.choices[name])
    return parser


def _require_out(sub: argparse.ArgumentParser) -> None:
    """Make the verb's ``--out`` required (the option tables give every option a default)."""
    for action in sub._actions:
        if "--out" in action.option_strings:
            action.required = True


class _PipeSafe:
    """stdout that, once the reader has gone (a closed pipe), sends the rest of the output to /dev/null."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            os.dup2(os.open(os.devnull, os.O_WRONLY), self._stream.fileno())
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            os.dup2(os.open(os.devnull, os.O_WRONLY), self._stream.fileno())

    def __getattr__(self, name):
        return getattr(self._stream, name)


def one_line(error: BaseException) -> str:
    """The error's message on one line (a path may hold a newline)."""
    return str(error).replace("\n", "\\n")


def main(argv: list[str] | None = None) -> int:
    """Run one verb; the exit status: 0 done, 1 a write failed or an internal error, 2 bad input, 130 interrupted."""
    argv = sys.argv[1:] if argv is None else list(argv)
    install_signal_handlers()
    if hasattr(sys.stdout, "reconfigure"):  # paths that are not valid UTF-8 print escaped instead of failing
        sys.stdout.reconfigure(errors="backslashreplace")
    if sys.stdout is sys.__stdout__:
        sys.stdout = _PipeSafe(sys.stdout)  # `ibmgpu ... | head -1` must not stop the work at the second line
    verb = argv[0] if argv else "?"
    try:
        if verb == "bench":  # every argument, options included, belongs to perf/run.py
            return cmd_bench(argv[1:])
        args = build_parser().parse_args(argv)
        return args.run(args)
    except WriteError as error:
        return report_write_error(verb, error)
    except (InputError, BackendUnavailableError, MemoryBudgetError, FileNotFoundError) as error:
        print(f"ibmgpu {verb}: error: {one_line(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ibmgpu {verb}: interrupted", file=sys.stderr)
        return 130
    except OSError as error:
        return report_write_error(verb, error)
    except Exception as error:  # a bug: keep the traceback for the report
        traceback.print_exc()
        print(
            f"ibmgpu {verb}: internal error ({type(error).__name__}: {error}); please report it with the command",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
