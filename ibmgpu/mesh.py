"""Surfaces and point clouds: marching cubes on voxel grids, and PLY / OBJ / GLB writing.

Marching cubes is scikit-image's Lewiner implementation (compiled, topologically consistent, widely used):
meshing is a once-per-result step whose cost is small next to the reconstruction, so a kernel of our own in three
backends would add code without a measurable gain.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError
from .grid import Volume, VoxelGrid, require_grid, require_volume
from .memory import check_allocation
from .outputs import write_with
from .views import as_points, check_number

MESH_SUFFIXES = (".ply", ".obj", ".glb")
# Peak memory of meshing, measured (ru_maxrss) on spheres 128^3-512^3, random 64^3-128^3 and slabs 128^3-256^3:
# the float32 field and its padded copy per voxel, and per voxel face between solid and empty (marching cubes
# makes two triangles of each: scikit-image's vertex and face lists, trimesh's copies and normals) 170-210 B;
# Taubin smoothing's Laplacian adds up to 300 B per face (random 128^3: 486 B in all)
MESH_BYTES_PER_VOXEL = 8
MESH_BYTES_PER_FACE = 220
SMOOTHING_BYTES_PER_FACE = 300
# Taubin steps: on a 64^3 sphere 10 take the voxel staircase (radial spread) from 0.8 % to 0.5 %, 50 to 0.3 %, 1000
# to 0.14 % (0.2 s); a hostile-input probe's millions ran for hours and shrank a hull's mesh by 94 %
MAX_SMOOTH_ITERATIONS = 1000
# the verbs' occupancy meshes (hull, carve, color, graphcut) are smoothed by this many Taubin steps unless --smooth
# says otherwise: the voxel staircase is a voxel high whatever the scene, and 10 steps lower the vertices' median
# distance to the true surface on a 64^3 hull of 24 views: sphere 0.24 -> 0.20 voxels, torus 0.72 -> 0.66, dented
# box 1.334 -> 1.327 (its error is the hull's, not the staircase's)
DEFAULT_SMOOTH_ITERATIONS = 10
# a connected piece of the mesh with fewer faces than this share of the largest piece's is a speck, dropped: the
# temple's TSDF at 128^3 had 2795 pieces, the largest 108880 faces, the next 400; the dino carved at 64^3 23, the
# largest 25668 faces, the next 328 (a second object of a scene keeps its own)
SPECK_SHARE = 0.01


def exposed_faces(solid: np.ndarray) -> int:
    """Voxel faces between a solid voxel and an empty one or the grid's exterior, of an (nx, ny, nz) bool solid
    (about half the triangles of its marching-cubes surface). Temporary memory: one bool copy of the grid."""
    count = 0
    for axis in range(3):
        count += int(np.count_nonzero(np.diff(solid, axis=axis)))
        count += int(np.count_nonzero(np.take(solid, 0, axis=axis)))
        count += int(np.count_nonzero(np.take(solid, -1, axis=axis)))
    return count


def check_mesh_memory(solid: np.ndarray, *, smoothing: bool = False) -> None:
    """Raise MemoryBudgetError when meshing the (nx, ny, nz) bool ``solid`` (and smoothing the mesh) would not fit
    the memory budget, before any of it is allocated."""
    faces = exposed_faces(solid)
    padded = int(np.prod(np.array(solid.shape, np.int64) + 2))
    per_face = MESH_BYTES_PER_FACE + (SMOOTHING_BYTES_PER_FACE if smoothing else 0)
    check_allocation(
        MESH_BYTES_PER_VOXEL * padded + per_face * faces,
        f"the mesh of a {'x'.join(map(str, solid.shape))} grid ({faces} voxel faces on its surface"
        f"{', smoothed' if smoothing else ''})",
    )


def scalar_to_mesh(values: np.ndarray, grid: VoxelGrid, level: float, *, inside: str = "above"):
    """Iso-surface of a scalar field sampled at voxel centres.

    Args:
        values: (nx, ny, nz) float field on ``grid``.
        grid: its :class:`VoxelGrid` (vertices come out in world units).
        level: the iso-value.
        inside: "above" if the solid is where ``values > level`` (occupancy-like), "below" for a signed distance.

    Returns:
        A watertight ``trimesh.Trimesh`` with outward normals when the solid stays inside the grid (the field is
        padded with one layer of outside values, so the surface closes at the grid's border).
    """
    grid = require_grid(grid)
    try:
        values = np.asarray(values, dtype=np.float32)
    except (TypeError, ValueError):
        raise InputError(f"values must be an array of numbers, got {type(values).__name__}") from None
    if values.shape != grid.shape:
        raise InputError(f"values must have the grid's shape {grid.shape}, got {values.shape}")
    if inside not in ("above", "below"):
        raise InputError(f"inside must be 'above' or 'below', got {inside!r}")
    if not np.all(np.isfinite(values)):
        raise InputError("values contain NaN or infinity: marching cubes needs a finite field")
    level = check_number(level, "level")
    field = values if inside == "above" else -values
    level = level if inside == "above" else -level
    check_mesh_memory(field > level)
    return _surface(field, grid, level)


def signed_distance_mesh(values: np.ndarray, grid: VoxelGrid, known: np.ndarray, *, level: float = 0.0):
    """Marching cubes of a signed distance's ``level`` (negative inside), kept only where it crosses between two
    ``known`` (nx, ny, nz) bool voxels: an open mesh where the field is known in part (e.g. a TSDF where no view
    looked; unknown voxels count as outside and their faces are dropped), world units, sub-voxel."""
    grid = require_grid(grid)
    values, known = np.asarray(values, np.float32), np.asarray(known, bool)
    if values.shape != grid.shape or known.shape != grid.shape:
        raise InputError(f"values and known must have the grid's shape {grid.shape}")
    field = np.where(known, values, np.float32(max(float(values.max()), level) + 1.0))
    mesh = scalar_to_mesh(field, grid, level, inside="below")
    if len(mesh.faces) == 0:
        return mesh
    # a vertex lies on the edge between the voxels floor(x) and ceil(x) (index space): both must be known
    index = grid.to_index_space(np.asarray(mesh.vertices)) - 0.5  # voxel indices: centres at integers
    shape = np.array(grid.shape) - 1
    low = np.clip(np.floor(index + 1e-6).astype(np.int64), 0, shape)
    high = np.clip(np.ceil(index - 1e-6).astype(np.int64), 0, shape)
    kept_vertices = known[tuple(low.T)] & known[tuple(high.T)]
    mesh.update_faces(np.all(kept_vertices[mesh.faces], axis=1))
    mesh.remove_unreferenced_vertices()
    return mesh


def _surface(field: np.ndarray, grid: VoxelGrid, level: float):
    """:func:`scalar_to_mesh` of a checked float32 field whose solid is ``field > level``."""
    import trimesh
    from skimage.measure import marching_cubes

    outside = min(float(field.min()), level) - 1.0
    padded = np.pad(field, 1, constant_values=outside)
    if not (padded.max() > level):
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    vertices, faces, normals, _ = marching_cubes(
        padded, level=level, gradient_direction="ascent", allow_degenerate=False
    )
    vertices = grid.index_to_world(vertices - 1.0)  # padded index -> the grid's voxel index -> world
    return trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False)


def occupancy_to_mesh(volume: Volume, *, smooth_iterations: int = 0):
    """Marching-cubes surface between occupied and empty voxel centres (iso-level 0.5).

    Args:
        volume: a :class:`Volume`.
        smooth_iterations: Taubin smoothing steps (volume-preserving, removes the voxel staircase); 0 = none, at
            most ``MAX_SMOOTH_ITERATIONS``.

    Raises:
        InputError: a bad argument. MemoryBudgetError: the mesh would not fit (checked before meshing).
    """
    import trimesh

    volume = require_volume(volume, "volume")
    smooth_iterations = check_number(
        smooth_iterations,
        "smooth_iterations (Taubin steps: tens remove most of the voxel staircase, more run long and shrink)",
        at_least=0,
        at_most=MAX_SMOOTH_ITERATIONS,
        whole=True,
    )
    check_mesh_memory(volume.occupancy, smoothing=smooth_iterations > 0)  # before the float copies
    # just below 0.5: ambiguous faces (diagonal voxels) resolve as connected instead of tying, which would leave
    # edges shared by four faces; vertices move by 1e-3 voxel
    mesh = _surface(volume.occupancy.astype(np.float32), volume.grid, 0.5 - 1e-3)
    if smooth_iterations and len(mesh.faces):
        trimesh.smoothing.filter_taubin(mesh, iterations=smooth_iterations)
    return mesh


def without_specks(mesh):
    """``mesh`` without its connected pieces of fewer than ``SPECK_SHARE`` of the largest piece's faces (the noise
    of single depth maps that no other view contradicted, voxels carving left floating); ``metadata["specks"]``
    counts what went."""
    pieces = mesh.split(only_watertight=False) if len(mesh.faces) else []
    if len(pieces) <= 1:
        mesh.metadata["specks"] = {"pieces": 0, "faces": 0}
        return mesh
    import trimesh

    largest = max(len(piece.faces) for piece in pieces)
    kept = [piece for piece in pieces if len(piece.faces) >= SPECK_SHARE * largest]
    result = trimesh.util.concatenate(kept)
    result.metadata["specks"] = {
        "pieces": len(pieces) - len(kept),
        "faces": int(len(mesh.faces) - len(result.faces)),
    }
    return result


def volume_surface(volume: Volume, smooth: int | None = None):
    """The mesh the verbs write of a volume: the surface of what it encloses (:meth:`Volume.enclosed`: voxel
    colouring's shell with the inside no view sees behind it, one surface rather than a double wall), ``smooth``
    Taubin steps (None: :data:`DEFAULT_SMOOTH_ITERATIONS`), pieces under :data:`SPECK_SHARE` of the largest dropped
    (:func:`without_specks`: ``metadata["specks"]``); ``metadata["smooth_iterations"]`` says how many steps ran."""
    smooth = DEFAULT_SMOOTH_ITERATIONS if smooth is None else smooth
    mesh = without_specks(occupancy_to_mesh(Volume(volume.grid, volume.enclosed()), smooth_iterations=smooth))
    mesh.metadata["smooth_iterations"] = smooth
    return mesh


def save_mesh(mesh, path: str | Path) -> None:
    """Write a mesh; the suffix picks the format (.ply, .obj, .glb). Written to a temporary name, then renamed."""
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        raise InputError(f"mesh must be a trimesh.Trimesh (e.g. from occupancy_to_mesh), got {type(mesh).__name__}")
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"mesh file {path}: unknown format {suffix!r}, expected one of {', '.join(MESH_SUFFIXES)}")
    write_with(path, lambda name: mesh.export(name, file_type=suffix[1:]))


def save_points(points, path: str | Path, colors=None, normals=None) -> None:
    """Write a point cloud as PLY (binary), with optional per-point colours and normals.

    Args:
        points: (N, 3) float world points.
        colors: (N, 3) uint8 RGB, or None.
        normals: (N, 3) float unit normals (``nx ny nz``; a NaN row, a point without one, is written as 0 0 0), or
            None.
    """
    import trimesh

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise InputError(f"point cloud file {path}: points are written as .ply")
    points = as_points(points)
    if len(points) == 0:
        raise InputError(f"point cloud file {path}: no points to write (the point cloud is empty)")
    if not np.all(np.isfinite(points)):
        raise InputError(f"point cloud file {path}: the points contain NaN or infinity")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape or colors.dtype != np.uint8:
            raise InputError(f"colors must be uint8 of shape {points.shape}, got {colors.dtype} {colors.shape}")
        colors = np.hstack([colors, np.full((len(colors), 1), 255, np.uint8)])
    if normals is not None:
        normals = np.asarray(normals, np.float64)
        if normals.shape != points.shape:
            raise InputError(f"normals must be of shape {points.shape}, got {normals.shape}")
        write_with(path, lambda name: _write_oriented_ply(name, points, normals, colors))
        return
    cloud = trimesh.PointCloud(points, colors=colors)
    write_with(path, lambda name: cloud.export(name, file_type="ply"))


def _write_oriented_ply(path: Path, points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None) -> None:
    """Binary little-endian PLY of vertices with double x y z, float nx ny nz and (with ``colors`` (N, 4) uint8)
    red green blue alpha, as trimesh writes a coloured cloud plus the normals (which it leaves out)."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
    rows = np.empty(len(points), dtype=fields)
    for k, axis in enumerate("xyz"):
        rows[axis] = points[:, k]
        rows["n" + axis] = np.nan_to_num(normals[:, k], nan=0.0)
    if colors is not None:
        for k, channel in enumerate(("red", "green", "blue", "alpha")):
            rows[channel] = colors[:, k]
    kinds = {"<f8": "double", "<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property {kinds[kind]} {name}" for name, kind in fields] + ["end_header", ""]
    with open(path, "wb") as stream:
        stream.write("\n".join(header).encode("ascii"))
        stream.write(rows.tobytes())


def render_mask(mesh, camera) -> np.ndarray:
    """(H, W) bool: the pixels whose centres the mesh covers in ``camera``'s image (its silhouette).

    Triangles are filled one by one (1/16-pixel precision), so overlapping faces never cancel; faces with a vertex
    behind the camera are skipped.
    """
    import cv2

    if camera.image_size is None:
        raise InputError("render_mask needs a camera with an image size")
    width, height = camera.image_size
    image = np.zeros((height, width), np.uint8)
    if len(mesh.faces) == 0:
        return image.astype(bool)
    pixels, depth = camera.project(np.asarray(mesh.vertices))
    in_front = np.all(depth[mesh.faces] > 0, axis=1)
    limit = 4 * max(width, height)  # keeps fixed-point coordinates in range; such faces are off-image anyway
    triangles = np.clip(pixels[mesh.faces[in_front]], -limit, limit)
    for triangle in np.round(triangles * 16).astype(np.int32):
        cv2.fillConvexPoly(image, triangle, 1, lineType=cv2.LINE_8, shift=4)
    return image.astype(bool)


def vertex_colors_from_views(mesh, volume: Volume, cameras, images, *, candidates: int = 3) -> np.ndarray:
    """(N, 3) uint8 colour of each vertex from the best-facing view that sees it.

    For each vertex the views are ranked by the cosine between its normal and the direction to the camera; the
    first of the ``candidates`` best whose line of sight leaves the volume without crossing an occupied voxel gives
    the colour (bilinear sample). Vertices no candidate sees take the best-facing view's colour anyway.

    Args:
        mesh: the surface of ``volume`` (outward normals). cameras, images: V views, images (H, W, 3) uint8.
    """
    import cv2

    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    if len(vertices) == 0:
        return np.zeros((0, 3), np.uint8)
    centres = np.stack([camera.center for camera in cameras])  # (V, 3)
    to_camera = centres[None] - vertices[:, None]  # (N, V, 3)
    facing = np.einsum("nvk,nk->nv", to_camera, normals) / np.linalg.norm(to_camera, axis=2)
    projected = [camera.project(vertices) for camera in cameras]
    for view, (pixels, depth) in enumerate(projected):
        width, height = cameras[view].image_size
        inside = (
            (depth > 0) & np.all(pixels >= -0.5, axis=1) & (pixels[:, 0] < width - 0.5) & (pixels[:, 1] < height - 0.5)
        )
        facing[~inside, view] = -np.inf
    ranked = np.argsort(-facing, axis=1)[:, :candidates]
    chosen = ranked[:, 0].copy()
    decided = np.zeros(len(vertices), bool)
    grid = volume.grid
    step = 0.5 * grid.voxel_size
    n_steps = int(np.ceil(np.linalg.norm(np.array(grid.shape)) * grid.voxel_size / step)) + 1
    for rank in range(ranked.shape[1]):
        todo = np.flatnonzero(~decided)
        if len(todo) == 0:
            break
        views = ranked[todo, rank]
        direction = centres[views] - vertices[todo]
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        blocked = np.zeros(len(todo), bool)
        for s in range(3, n_steps):  # start 1.5 voxels out: clear of the vertex's own voxels
            points = vertices[todo] + direction * (s * step)
            index = grid.world_to_index(points)
            valid = np.all((index >= 0) & (index < np.array(grid.shape)), axis=1)
            if not valid.any():
                break
            hit = np.zeros(len(todo), bool)
            hit[valid] = volume.occupancy[tuple(index[valid].T)]
            blocked |= hit
        visible = ~blocked & np.isfinite(facing[todo, views])
        chosen[todo[visible]] = views[visible]
        decided[todo[visible]] = True
    colors = np.zeros((len(vertices), 3), np.uint8)
    for view in np.unique(chosen):
        members = np.flatnonzero(chosen == view)
        pixels = projected[view][0][members].astype(np.float32)
        sampled = cv2.remap(
            np.asarray(images[view]),
            pixels[:, 0:1],
            pixels[:, 1:2],
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        colors[members] = sampled.reshape(-1, 3)
    return colors
