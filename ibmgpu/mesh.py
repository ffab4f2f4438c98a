"""Surfaces and point clouds: marching cubes on voxel grids, and PLY / OBJ / GLB writing.

Marching cubes is scikit-image's Lewiner implementation (compiled, topologically consistent, widely used):
meshing is a once-per-result step whose cost is small next to the reconstruction, so a kernel of our own in three
backends would add code without a measurable gain.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .grid import Volume, VoxelGrid

MESH_SUFFIXES = (".ply", ".obj", ".glb")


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
    import trimesh
    from skimage.measure import marching_cubes

    values = np.asarray(values, dtype=np.float32)
    if values.shape != grid.shape:
        raise ValueError(f"values must have the grid's shape {grid.shape}, got {values.shape}")
    if inside not in ("above", "below"):
        raise ValueError(f"inside must be 'above' or 'below', got {inside!r}")
    field = values if inside == "above" else -values
    level = level if inside == "above" else -level
    outside = min(float(field.min()), level) - 1.0
    padded = np.pad(field, 1, constant_values=outside)
    if not (padded.max() > level):
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    vertices, faces, normals, _ = marching_cubes(padded, level=level, gradient_direction="ascent")
    vertices = grid.origin + (vertices - 1.0 + 0.5) * grid.voxel_size  # padded index -> voxel centre -> world
    return trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False)


def occupancy_to_mesh(volume: Volume, *, smooth_iterations: int = 0):
    """Marching-cubes surface between occupied and empty voxel centres (iso-level 0.5).

    Args:
        volume: a :class:`Volume`.
        smooth_iterations: Taubin smoothing steps (volume-preserving, removes the voxel staircase); 0 = none.
    """
    import trimesh

    mesh = scalar_to_mesh(volume.occupancy.astype(np.float32), volume.grid, 0.5)
    if smooth_iterations and len(mesh.faces):
        trimesh.smoothing.filter_taubin(mesh, iterations=int(smooth_iterations))
    return mesh


def _atomic_export(export, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(descriptor)
    try:
        export(temporary)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def save_mesh(mesh, path: str | Path) -> None:
    """Write a mesh; the suffix picks the format (.ply, .obj, .glb). Written to a temporary name, then renamed."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"mesh file {path}: unknown format {suffix!r}, expected one of {', '.join(MESH_SUFFIXES)}")
    _atomic_export(lambda name: mesh.export(name, file_type=suffix[1:]), path)


def save_points(points, path: str | Path, colors=None) -> None:
    """Write a point cloud as PLY (binary), with optional per-point colours.

    Args:
        points: (N, 3) float world points.
        colors: (N, 3) uint8 RGB, or None.
    """
    import trimesh

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ValueError(f"point cloud file {path}: points are written as .ply")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape or colors.dtype != np.uint8:
            raise ValueError(f"colors must be uint8 of shape {points.shape}, got {colors.dtype} {colors.shape}")
        colors = np.hstack([colors, np.full((len(colors), 1), 255, np.uint8)])
    cloud = trimesh.PointCloud(points, colors=colors)
    _atomic_export(lambda name: cloud.export(name, file_type="ply"), path)
