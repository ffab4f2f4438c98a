"""Screened Poisson surface reconstruction (Kazhdan & Hoppe 2013) of oriented points, and the oriented normals of
fused stereo points taken from the depth maps they came from.

The solver is Open3D's ``TriangleMesh.create_from_point_cloud_poisson`` (Kazhdan's PoissonRecon inside), an
optional extra (``pip install "ibmgpu[poisson]"``): imported on first use, and a clear
:class:`~ibmgpu.errors.BackendUnavailableError` when it is missing. What the data decides, when not given:

- the octree depth: its finest cell about ``CELL_SPACINGS`` point spacings (the median distance of a point to its
  nearest neighbour) across the box the solver works in (the points' box times ``scale``);
- the density trim: the solver closes every hole in the data with a smooth patch; the vertices of such patches lie
  far from every point (farther than ``SUPPORT_CELLS`` finest cells and than the gaps the sampling leaves
  elsewhere, :func:`sampling_radii`) and have the lowest densities, so the vertices below
  the density quantile equal to the share of unsupported vertices are removed (none, and a watertight mesh, when
  the points cover the whole surface).

The choices are logged and kept in the mesh's ``metadata["poisson"]`` (and the log lines in
``metadata["poisson_notes"]``), so a run can be repeated with explicit options.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import BackendUnavailableError, InputError
from .memory import check_allocation
from .stereo import depth_map_normals
from .views import check_callback, check_number

POISSON_EXTRA = 'pip install "ibmgpu[poisson]"'
CELL_SPACINGS = 2.0  # the finest octree cell spans about this many point spacings (a few points per cell)
MIN_DEPTH, MAX_DEPTH = 5, 11  # the chosen octree depth stays in this range (11: ~2000 cells across the box)
SUPPORT_CELLS = 2.0  # a vertex farther than this many finest cells from every point is the solver's extrapolation,
REACH_NEIGHBOURS, REACH_QUANTILE = 8, 0.99  # or than the sampling's reach: p99 of the distance to the 8th neighbour
SPACING_SAMPLE = 20000  # points whose nearest-neighbour distances estimate the spacing (seeded subsample)
MIN_POINTS = 10
# the solver's peak memory per input point: measured 2.4-3.4 KB (Open3D 0.20; spheres of 20k-300k points at the chosen
# depth and up to 2 deeper: its octree adapts to the points, so the depth adds little)
POISSON_BYTES_PER_POINT = 4096


def load_open3d():
    """The ``open3d`` module, or BackendUnavailableError saying how to install or repair it."""
    try:
        import open3d
    except ModuleNotFoundError as error:
        if error.name != "open3d":
            raise BackendUnavailableError(
                f"open3d is installed but a module it needs is missing ({error}); reinstall it: {POISSON_EXTRA}"
            ) from error
        raise BackendUnavailableError(
            "Poisson surface reconstruction needs Open3D, an optional extra of ibmgpu: "
            f"{POISSON_EXTRA} (or pip install open3d-cpu, its CPU-only build)"
        ) from error
    except (ImportError, OSError) as error:  # a shared library of the wheel's is missing from the system
        raise BackendUnavailableError(
            f"open3d is installed but does not load ({error}); its Linux wheels need the system's libusb-1.0 "
            "(Debian / Ubuntu: apt-get install libusb-1.0-0)"
        ) from error
    return open3d


def _check_array(values, name: str, count: int | None = None) -> np.ndarray:
    """``values`` as an (N, 3) finite float64 array (N = ``count`` when given), else InputError naming it."""
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputError(f"{name} must be an (N, 3) array of numbers: {error}") from error
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"{name} must be an (N, 3) array, got shape {array.shape}")
    if count is not None and len(array) != count:
        raise InputError(f"{name} has {len(array)} rows but there are {count} points: one per point")
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        raise InputError(f"{name} has {int(bad.sum())} rows with NaN or inf (the first: row {int(np.argmax(bad))})")
    return np.ascontiguousarray(array)


def sampling_radii(points: np.ndarray) -> tuple[float, float]:
    """How densely the points sample their surface (world units), over a seeded subsample of up to
    ``SPACING_SAMPLE`` points, coincident points not counted: the spacing (the median distance from a point to its
    nearest other point) and the reach (the ``REACH_QUANTILE`` quantile of the distance to the ``REACH_NEIGHBOURS``-th
    nearest: the widest gap ordinary, irregular sampling leaves). InputError when every point coincides."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    rng = np.random.default_rng(0)
    sample = points if len(points) <= SPACING_SAMPLE else points[rng.choice(len(points), SPACING_SAMPLE, False)]
    distances, _ = tree.query(sample, k=min(REACH_NEIGHBOURS + 8, len(points)))
    apart = [row[row > 0] for row in distances if np.any(row > 0)]
    if not apart:
        raise InputError("the points all coincide: Poisson reconstruction needs points spread over a surface")
    spacing = float(np.median([row[0] for row in apart]))
    reach = float(np.quantile([row[min(REACH_NEIGHBOURS, len(row)) - 1] for row in apart], REACH_QUANTILE))
    return spacing, reach


def choose_depth(points: np.ndarray, scale: float, spacing: float) -> tuple[int, str]:
    """The octree depth whose finest cell is about ``CELL_SPACINGS`` times the point ``spacing`` across the solver's
    box (the points' box times ``scale``), and the evidence."""
    extent = float(np.max(np.ptp(points, axis=0))) * scale
    wanted = math.ceil(math.log2(max(extent / (CELL_SPACINGS * spacing), 1.0)))
    depth = min(max(wanted, MIN_DEPTH), MAX_DEPTH)
    clipped = "" if depth == wanted else f", clipped from {wanted} to [{MIN_DEPTH}, {MAX_DEPTH}]"
    return depth, (
        f"finest cell {extent / 2**depth:.4g} ~ {CELL_SPACINGS:g} x the median point spacing {spacing:.4g} "
        f"across the box {extent:.4g}{clipped}"
    )


def poisson_mesh(
    points,
    normals,
    *,
    colors=None,
    depth: int | None = None,
    density_quantile: float | None = None,
    scale: float = 1.1,
    log: Callable[[str], None] | None = None,
):
    """Screened Poisson surface of oriented points (Open3D's solver; the optional extra ``ibmgpu[poisson]``).

    Args:
        points: (N, 3) float64 world points on the surface. normals: (N, 3) their outward normals (any length but 0;
            normalised here), e.g. :func:`oriented_points`'s. colors: (N, 3) uint8 RGB, interpolated onto the
            vertices, or None.
        depth: octree depth (the finest cell is the box / 2**depth); None: chosen from the point spacing
            (:func:`choose_depth`). density_quantile: the vertices below this quantile of the solver's densities
            are removed (0: none, the mesh stays closed); None: the share of vertices farther from every point than
            both ``SUPPORT_CELLS`` finest cells and the sampling's reach (:func:`sampling_radii`).
        scale: the solver's box over the points' box.
        log: receives one line per choice and the result's size.

    Returns:
        trimesh.Trimesh in world units, with ``metadata["poisson"]`` (the choices) and ``metadata["poisson_notes"]``.

    Raises:
        InputError: no or too few points, NaN / inf, normals (or colours) not one per point, zero normals, a bad
        option. MemoryBudgetError: the solver's estimate (``POISSON_BYTES_PER_POINT`` a point) is over the budget.
        BackendUnavailableError: Open3D is not installed or does not load.
    """
    import trimesh
    from scipy.spatial import cKDTree

    points = _check_array(points, "points")
    if len(points) < MIN_POINTS:
        raise InputError(f"Poisson reconstruction needs at least {MIN_POINTS} points, got {len(points)}")
    normals = _check_array(normals, "normals", len(points))
    lengths = np.linalg.norm(normals, axis=1)
    if np.any(lengths == 0):
        raise InputError(f"normals has {int(np.sum(lengths == 0))} zero rows: every point needs a direction")
    normals = normals / lengths[:, None]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape or colors.dtype != np.uint8:
            raise InputError(f"colors must be (N, 3) uint8 like the points, got {colors.shape} {colors.dtype}")
    if depth is not None:
        check_number(depth, "depth (octree levels, or None)", at_least=1, at_most=16, whole=True)
    if density_quantile is not None:
        check_number(density_quantile, "density_quantile (or None)", at_least=0, below=1)
    check_number(scale, "scale", at_least=1)
    check_callback(log, "log")
    check_allocation(
        POISSON_BYTES_PER_POINT * len(points), f"Poisson reconstruction of {len(points)} points",
        advice="use fewer points (e.g. every k-th one, or fuse fewer depth maps)",
    )  # fmt: skip
    o3d = load_open3d()
    notes: list[str] = []

    def say(line: str) -> None:
        notes.append(line)
        if log is not None:
            log(line)

    spacing, reach = sampling_radii(points)
    if depth is None:
        depth, depth_source = choose_depth(points, scale, spacing)
    else:
        depth, depth_source = int(depth), "given"
    cell = float(np.max(np.ptp(points, axis=0))) * scale / 2**depth
    support = max(SUPPORT_CELLS * cell, reach)
    say(f"poisson: octree depth {depth} ({depth_source})")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    if colors is not None:
        cloud.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    solved, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        cloud, depth=depth, scale=scale, linear_fit=False
    )
    vertices, faces = np.asarray(solved.vertices), np.asarray(solved.triangles)
    densities = np.asarray(densities)
    if len(faces) == 0:
        raise InputError(f"Poisson reconstruction of {len(points)} points gave no surface: check the normals")
    distances, _ = cKDTree(points).query(vertices)
    unsupported = float(np.mean(distances > support))
    if density_quantile is None:
        quantile = unsupported
        quantile_source = (
            f"the share of vertices farther than {support:.4g} from every point: the larger of {SUPPORT_CELLS:g} "
            f"finest cells and the p{100 * REACH_QUANTILE:g} distance to a point's {REACH_NEIGHBOURS}th neighbour"
        )
    else:
        quantile, quantile_source = float(density_quantile), "given"
    threshold = float(np.quantile(densities, quantile)) if quantile > 0 else float(densities.min())
    keep = densities >= threshold
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if colors is not None:
        mesh.visual.vertex_colors = np.round(np.asarray(solved.vertex_colors) * 255).astype(np.uint8)
    if not keep.all():
        if not keep[faces].all(axis=1).any():
            raise InputError(
                f"the density trim at quantile {quantile:.3g} ({quantile_source}) leaves no face: the points do not "
                "sample one surface; pass density_quantile=0 to keep the solver's whole surface"
            )
        mesh.update_faces(keep[faces].all(axis=1))
        mesh.remove_unreferenced_vertices()
    say(
        f"poisson: density trim at quantile {quantile:.3g} ({quantile_source}): density {threshold:.4g}, "
        f"{int((~keep).sum())} of {len(vertices)} vertices removed; {len(mesh.faces)} faces, "
        f"{'watertight' if mesh.is_watertight else 'open'}"
    )
    mesh.metadata["poisson"] = {
        "depth": depth,
        "depth_source": depth_source,
        "point_spacing": spacing,
        "finest_cell": cell,
        "scale": float(scale),
        "density_quantile": quantile,
        "density_quantile_source": quantile_source,
        "density_threshold": threshold,
        "support_distance": support,
        "unsupported_share": unsupported,
        "vertices_removed": int((~keep).sum()),
    }
    mesh.metadata["poisson_notes"] = notes
    return mesh


@dataclass
class OrientedPoints:
    """Points with outward normals.

    Attributes:
        points: (N, 3) float64 world points. normals: (N, 3) float64 unit normals, each towards the camera of the
            depth map it was measured in. colors: (N, 3) uint8 or None. views: (N,) int64, the ``ref`` of that map.
        notes: the log lines (how many points got a normal).
    """

    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None
    views: np.ndarray
    notes: list[str] = field(default_factory=list)


def oriented_points(
    points,
    depth_maps: Sequence,
    *,
    colors=None,
    log: Callable[[str], None] | None = None,
) -> OrientedPoints:
    """The normals of points measured in ``depth_maps`` (e.g. ``fuse_depth_maps(depth_maps, images)``'s points),
    each from the map it was measured in: the map whose pixel, back-projected, lies nearest the point, within the
    pixel's footprint (its depth over the focal length); a fused point is exactly such a pixel of its own map. Each
    normal is the map's surface normal there (:func:`depth_map_normals`), turned towards that map's camera: better
    than normals fitted to neighbouring points, which know no inside from outside.

    Args:
        points: (N, 3) world points. depth_maps: :class:`ibmgpu.stereo.DepthMap` the points came from.
        colors: (N, 3) uint8 of the points, kept for those with a normal. log: receives the count line.

    Returns:
        :class:`OrientedPoints` of the points that got a normal (a point no map measured, or at a pixel with no
        neighbours, is left out, counted in ``notes``).

    Raises:
        InputError: bad points or colours, no depth maps, or no point with a normal.
    """
    from .stereo import DepthMap

    points = _check_array(points, "points")
    check_callback(log, "log")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape or colors.dtype != np.uint8:
            raise InputError(f"colors must be (N, 3) uint8 like the points, got {colors.shape} {colors.dtype}")
    depth_maps = list(depth_maps)
    if not depth_maps:
        raise InputError("oriented_points needs the depth maps the points came from")
    for index, depth_map in enumerate(depth_maps):
        if not isinstance(depth_map, DepthMap):
            raise InputError(f"depth_maps[{index}] must be an ibmgpu DepthMap, got {type(depth_map).__name__}")
    best = np.full(len(points), np.inf)  # distance over the footprint, of the nearest measured pixel so far
    normals = np.full(points.shape, np.nan)
    views = np.full(len(points), -1, np.int64)
    for depth_map in depth_maps:
        camera = depth_map.camera
        map_normals = depth_map_normals(depth_map)
        height, width = np.shape(depth_map.depth)
        pixels, z = camera.project(points)
        col, row = np.floor(pixels[:, 0] + 0.5), np.floor(pixels[:, 1] + 0.5)
        inside = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        index = np.flatnonzero(inside)
        col, row = col[index].astype(np.int64), row[index].astype(np.int64)
        measured = np.asarray(depth_map.depth, np.float64)[row, col]
        normal = map_normals[row, col]
        usable = np.isfinite(measured) & np.isfinite(normal).all(axis=1)
        index, col, row, measured, normal = index[usable], col[usable], row[usable], measured[usable], normal[usable]
        seen = camera.backproject(np.stack([col, row], 1).astype(np.float64), measured)
        footprint = measured / float(min(camera.K[0, 0], camera.K[1, 1]))
        relative = np.linalg.norm(seen - points[index], axis=1) / footprint
        better = (relative <= 1.0) & (relative < best[index])
        chosen = index[better]
        best[chosen], normals[chosen], views[chosen] = relative[better], normal[better], depth_map.ref
    found = np.isfinite(best)
    if not found.any():
        raise InputError(
            f"none of the {len(points)} points lies on a pixel of the {len(depth_maps)} depth maps: pass the maps "
            "the points were fused from"
        )
    line = (
        f"oriented points: {int(found.sum())} of {len(points)} points got the normal of the depth map they were "
        f"measured in ({int((~found).sum())} left out: no map measured them with neighbours)"
    )
    if log is not None:
        log(line)
    return OrientedPoints(
        points[found], normals[found], None if colors is None else colors[found], views[found], [line]
    )
