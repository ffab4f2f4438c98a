"""Visibility by rasterization: a mesh rendered into each camera with a z-buffer (the nearest triangle and its depth
at every pixel centre), and what needs true visibility built on it: vertex colours from the views that see each
vertex, the mesh's silhouettes against the views' masks (an accuracy measure by reprojection), and the mesh drawn
over an input view.

The kernel (contract: :mod:`ibmgpu.kernels.numpy.raster`) snaps the projected vertices to 1/256 pixel and tests
pixel centres with exact integer edge functions and the top-left rule, so the faces of a closed mesh leave no crack
and cover no centre twice; depth is interpolated perspective-correctly. Triangles with a vertex at or behind the
camera's near plane are skipped (no clipping): the cameras of a reconstruction look at the model from outside.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from . import backends
from .camera import Camera, stack_projections
from .errors import InputError
from .kernels.contract import NO_FACE
from .memory import check_allocation
from .views import (
    as_array,
    check_cameras,
    check_flag,
    check_number,
    check_per_view,
    common_image_size,
    stack_silhouettes,
)

# the z-buffer's outputs per pixel and view (float32 depth, int32 face), and what a backend holds besides: the
# NumPy reference's float64 / int64 buffers and the device copies of the compiled backends
OUTPUT_BYTES_PER_PIXEL = 8
WORKING_BYTES_PER_PIXEL = {"numpy": 16, "warp": 8, "taichi": 0}
REFERENCE_CHUNK_BYTES = 256 << 20  # the NumPy reference's temporaries: 2^20 (triangle, pixel) pairs of ~200 bytes
VISIBILITY_EDGE_SHARE = 0.5  # default depth tolerance of visibility: this share of the mesh's median edge length
VISIBILITY_PIXELS = 2.0  # and at least this many pixels' footprint at the vertex (the z-buffer is read at a centre
# up to 0.71 px away from the vertex's projection: a surface sloping up to 70 degrees moves that much in depth)
UNSEEN_COLOUR = 160  # grey for a vertex no view sees


@dataclass
class Raster:
    """A mesh rendered into V views of one size.

    Attributes:
        depth: (V, H, W) float32 depth along each camera's axis of the nearest surface at the pixel centre (world
            units), +inf where the mesh covers nothing.
        face: (V, H, W) int32 index of that surface's triangle in the mesh's faces, -1 (``NO_FACE``) where none.
    """

    depth: np.ndarray
    face: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        """(V, H, W) bool: the mesh's silhouette in each view."""
        return self.face != NO_FACE


def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) float64, faces (F, 3) int32) of a ``trimesh.Trimesh`` or a (vertices, faces) pair, checked:
    at least one face, finite vertices, face indices in range. Degenerate (zero-area) faces are allowed: they cover
    no pixel."""
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        vertices, faces = mesh.vertices, mesh.faces
    elif isinstance(mesh, tuple | list) and len(mesh) == 2:
        vertices, faces = mesh
    else:
        raise InputError(f"mesh must be a trimesh.Trimesh or a (vertices, faces) pair, got {type(mesh).__name__}")
    vertices, faces = as_array(vertices, "the mesh's vertices"), as_array(faces, "the mesh's faces")
    if vertices.dtype.kind not in "iuf" or vertices.ndim != 2 or vertices.shape[1] != 3:
        raise InputError(
            f"the mesh's vertices must be an (N, 3) array of numbers, got {vertices.dtype} {vertices.shape}"
        )
    if not np.all(np.isfinite(vertices)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(vertices), axis=1))[0])
        raise InputError(f"the mesh's vertex {bad} is not finite ({vertices[bad].tolist()}); remove or fix it")
    if faces.size == 0:
        raise InputError("the mesh has no faces: there is nothing to render")
    if faces.dtype.kind not in "iu" or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"the mesh's faces must be an (F, 3) array of vertex indices, got {faces.dtype} {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        bad = int(np.flatnonzero(np.any((faces < 0) | (faces >= len(vertices)), axis=1))[0])
        raise InputError(
            f"the mesh's face {bad} has vertex indices {faces[bad].tolist()} outside 0..{len(vertices) - 1}"
        )
    if len(faces) >= 2**31 - 1:
        raise InputError(f"the mesh has {len(faces)} faces; the z-buffer indexes at most 2^31 - 2")
    return np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int32)


def render_depth_and_faces(cameras: Sequence[Camera], mesh, *, backend: str = "auto", device: str = "cpu") -> Raster:
    """Render ``mesh`` into every camera with a z-buffer.

    Args:
        cameras: V cameras with one image size (width, height). mesh: a ``trimesh.Trimesh`` or (vertices (N, 3)
            world units, faces (F, 3) vertex indices).

    Returns:
        A :class:`Raster`: per view and pixel the nearest triangle and its depth.

    Raises:
        InputError: no cameras, cameras without or of different image sizes, a mesh with no faces, non-finite
            vertices, face indices out of range. MemoryBudgetError: the buffers would exceed the memory budget.
    """
    cameras = check_cameras(cameras, "rasterization")
    width, height = common_image_size(cameras, "rasterization")
    vertices, faces = mesh_arrays(mesh)
    name = backends.choose_backend(backend, device, "rasterize")
    pixels = len(cameras) * height * width
    estimate = pixels * (OUTPUT_BYTES_PER_PIXEL + WORKING_BYTES_PER_PIXEL[name])
    estimate += REFERENCE_CHUNK_BYTES if name == "numpy" else 0
    check_allocation(estimate, f"the z-buffers of {len(cameras)} views of {width}x{height}", advice="use fewer views")
    rasterize = backends.resolve("rasterize", name, device)
    depth, face = rasterize(stack_projections(cameras), vertices, faces, height, width)
    return Raster(np.asarray(depth, np.float32), np.asarray(face, np.int32))


def _normals(mesh, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) unit vertex normals (area-weighted face normals; zero for vertices on no non-degenerate face)."""
    if hasattr(mesh, "vertex_normals"):
        return np.asarray(mesh.vertex_normals, np.float64)
    corners = vertices[faces]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def vertex_visibility(
    cameras: Sequence[Camera],
    mesh,
    raster: Raster | None = None,
    *,
    tolerance: float | None = None,
    footprint: Literal["pixel", "bilinear"] = "pixel",
    **execution,
) -> np.ndarray:
    """(V, N) bool: whether each view sees each vertex of ``mesh``.

    A vertex is seen when it is in front of the camera, projects into the image, and its depth is at most the
    z-buffer's at its pixel (``(floor(v + 0.5), floor(u + 0.5))``) plus a tolerance: the larger of ``tolerance``
    and ``VISIBILITY_PIXELS`` pixels' footprint at its depth. A vertex whose pixel the mesh does not cover is on the
    silhouette and not seen: its pixel shows what lies behind the mesh. With ``footprint="bilinear"`` the test holds
    at each of the four pixel centres around its projection, the pixels a bilinear sample reads (so a colour taken
    there is the surface's, not a mix with an occluder or the background across a silhouette).

    Args:
        raster: the mesh's :class:`Raster` in these cameras (of one image size); None: rendered here with
            ``execution`` (``backend=``, ``device=``), one raster per image size when the cameras' sizes differ.
        tolerance: world units; None: ``VISIBILITY_EDGE_SHARE`` of the mesh's median edge length (an occluder closer
            than that to the surface is not told apart from it).
    """
    cameras = check_cameras(cameras, "vertex visibility")
    vertices, faces = mesh_arrays(mesh)
    if tolerance is None:
        edges = vertices[faces[:, [1, 2, 0]]] - vertices[faces]
        tolerance = VISIBILITY_EDGE_SHARE * float(np.median(np.linalg.norm(edges, axis=2)))
    else:
        tolerance = check_number(tolerance, "tolerance (world units, or None)", at_least=0)
    if footprint not in ("pixel", "bilinear"):
        raise InputError(f"footprint must be 'pixel' or 'bilinear', got {footprint!r}")
    if raster is not None and raster.depth.shape[0] != len(cameras):
        raise InputError(f"the raster has {raster.depth.shape[0]} views but {len(cameras)} cameras were given")
    groups = {None: list(range(len(cameras)))}
    if raster is None:
        groups = {}
        for view, camera in enumerate(cameras):
            groups.setdefault(camera.image_size, []).append(view)
    seen = np.zeros((len(cameras), len(vertices)), bool)
    for views in groups.values():
        depths = raster.depth if raster is not None else None
        if depths is None:
            depths = render_depth_and_faces([cameras[v] for v in views], (vertices, faces), **execution).depth
        _, height, width = depths.shape
        for index, view in enumerate(views):
            pixels, depth = cameras[view].project(vertices)
            slack = np.maximum(tolerance, VISIBILITY_PIXELS * depth / cameras[view].K[0, 0])
            if footprint == "pixel":
                corners = [np.floor(pixels + 0.5)]
            else:
                low = np.floor(pixels)
                corners = [low + offset for offset in ((0, 0), (1, 0), (0, 1), (1, 1))]
            seen[view] = depth > 0
            for corner in corners:
                col, row = corner[:, 0], corner[:, 1]
                inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
                col, row = np.where(inside, col, 0).astype(np.int64), np.where(inside, row, 0).astype(np.int64)
                surface = depths[index, row, col]  # +inf where the mesh does not cover the pixel
                seen[view] &= inside & np.isfinite(surface) & (depth <= surface + slack)
    return seen


def visible_vertex_colours(
    mesh,
    cameras: Sequence[Camera],
    images,
    *,
    tolerance: float | None = None,
    fill_unseen: bool = True,
    raster: Raster | None = None,
    **execution,
) -> np.ndarray:
    """(N, 3) uint8 colour of each vertex: the mean of its bilinear samples in the views that see all four pixels
    of the sample (:func:`vertex_visibility` with ``footprint="bilinear"``), each weighted by the cosine between
    the vertex normal and the direction to the camera (views behind the surface or grazing it count nothing);
    a vertex no view counts for takes the colour of the nearest vertex that has one (``fill_unseen``; the parts no
    camera saw, such as an object's underside seen from a ring above it), else ``UNSEEN_COLOUR`` grey.

    Args:
        mesh: a ``trimesh.Trimesh`` (its vertex normals) or (vertices, faces) with outward (counter-clockwise seen
            from outside) faces. cameras, images: V views, images (H, W, 3) uint8 RGB of their cameras' sizes.
        tolerance, raster, execution: as :func:`vertex_visibility`.
    """
    import cv2

    check_flag(fill_unseen, "fill_unseen")

    cameras = check_cameras(cameras, "vertex colours")
    check_per_view(images, "images", len(cameras))
    vertices, faces = mesh_arrays(mesh)
    seen = vertex_visibility(cameras, (vertices, faces), raster, tolerance=tolerance, footprint="bilinear", **execution)
    normals = _normals(mesh, vertices, faces)
    total = np.zeros((len(vertices), 3))
    weight_sum = np.zeros(len(vertices))
    for view, camera in enumerate(cameras):
        image = as_array(images[view], f"image {view}")
        width, height = camera.image_size
        if image.dtype != np.uint8 or image.shape != (height, width, 3):
            raise InputError(
                f"image {view} is {image.dtype} {image.shape}; its camera needs ({height}, {width}, 3) uint8"
            )
        to_camera = camera.center - vertices
        cosine = np.sum(to_camera * normals, axis=1) / np.maximum(np.linalg.norm(to_camera, axis=1), 1e-300)
        weight = np.where(seen[view], np.maximum(cosine, 0.0), 0.0)
        members = np.flatnonzero(weight > 0)
        if len(members) == 0:
            continue
        pixels = camera.project(vertices[members])[0].astype(np.float32)
        sampled = cv2.remap(
            image.astype(np.float32),
            pixels[:, 0:1],
            pixels[:, 1:2],
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        ).reshape(-1, 3)
        total[members] += weight[members, None] * sampled
        weight_sum[members] += weight[members]
    colours = np.full((len(vertices), 3), UNSEEN_COLOUR, np.uint8)
    counted = weight_sum > 0
    colours[counted] = np.clip(np.round(total[counted] / weight_sum[counted, None]), 0, 255).astype(np.uint8)
    if fill_unseen and counted.any() and not counted.all():
        from scipy.spatial import cKDTree

        _, nearest = cKDTree(vertices[counted]).query(vertices[~counted])
        colours[~counted] = colours[counted][nearest]
    return colours


def silhouette_iou_of_mesh(
    mesh, cameras: Sequence[Camera], masks, *, raster: Raster | None = None, **execution
) -> np.ndarray:
    """(V,) float64 intersection over union of the mesh's rendered silhouette and each view's mask: the accuracy of
    a reconstruction by reprojection into the input views (1: the outlines agree to the pixel).

    Args:
        mesh: a ``trimesh.Trimesh`` or (vertices, faces). cameras, masks: V views of one size, masks (H, W), non-zero
            = object (neither empty nor all object). raster, execution: as :func:`vertex_visibility`.
    """
    silhouettes = stack_silhouettes(cameras, masks, what="the silhouette IoU") != 0
    if raster is None:
        raster = render_depth_and_faces(cameras, mesh, **execution)
    covered = raster.covered
    if covered.shape != silhouettes.shape:
        raise InputError(f"the raster is {covered.shape} but the masks are {silhouettes.shape}")
    union = np.count_nonzero(covered | silhouettes, axis=(1, 2))
    return np.count_nonzero(covered & silhouettes, axis=(1, 2)) / union


SHADE_DARK, SHADE_RANGE = 40.0, 200.0  # render_over_view's grey: 40 (surface edge-on) to 240 (facing the camera)


def render_over_view(
    mesh,
    camera: Camera,
    image,
    *,
    colours=None,
    opacity: float = 0.7,
    raster: Raster | None = None,
    **execution,
) -> np.ndarray:
    """(H, W, 3) uint8: the mesh drawn over an input view, to judge a result against the photograph.

    Each pixel the mesh covers blends ``opacity`` of the surface's colour over the image: the nearest face's mean
    vertex colour when ``colours`` (N, 3) uint8 are given, else flat grey shading under a headlight,
    ``SHADE_DARK + SHADE_RANGE * |n . axis|`` with n the face's unit normal and axis the camera's viewing direction.
    Pixels the mesh does not cover keep the image.

    Args:
        mesh: a ``trimesh.Trimesh`` or (vertices, faces). camera: a sized camera; image: its (H, W, 3) uint8 RGB.
        raster: the mesh's :class:`Raster` in ``[camera]`` (rendered here when None, with ``execution``).
    """
    check_cameras([camera], "render_over_view")
    width, height = camera.image_size
    image = as_array(image, "image")
    if image.dtype != np.uint8 or image.shape != (height, width, 3):
        raise InputError(f"image is {image.dtype} {image.shape}; its camera needs ({height}, {width}, 3) uint8 RGB")
    opacity = check_number(opacity, "opacity", at_least=0, at_most=1)
    vertices, faces = mesh_arrays(mesh)
    if raster is None:
        raster = render_depth_and_faces([camera], (vertices, faces), **execution)
    if raster.face.shape != (1, height, width):
        raise InputError(f"the raster is {raster.face.shape}; render_over_view needs one view of {height}x{width}")
    if colours is None:
        corners = vertices[faces]
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        length = np.linalg.norm(normals, axis=1)
        cosine = np.abs(normals @ camera.R[2]) / np.where(length > 0, length, 1.0)
        face_colours = np.repeat((SHADE_DARK + SHADE_RANGE * cosine)[:, None], 3, axis=1)
    else:
        colours = as_array(colours, "colours")
        if colours.dtype != np.uint8 or colours.shape != (len(vertices), 3):
            raise InputError(f"colours must be ({len(vertices)}, 3) uint8 (one per vertex), got {colours.dtype} "
                             f"{colours.shape}")  # fmt: skip
        face_colours = colours[faces].astype(np.float64).mean(axis=1)
    face = raster.face[0]
    covered = face != NO_FACE
    out = image.astype(np.float64)
    out[covered] = (1 - opacity) * out[covered] + opacity * face_colours[face[covered]]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)
