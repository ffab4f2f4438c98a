"""Rasterization reference (z-buffer), float64: which triangle of a mesh each pixel of each view sees, and how far.

Contract (module ``raster``, same names and arguments in every backend):

- ``rasterize(P, vertices, faces, height, width)``: render a triangle mesh into V views of ``height`` x ``width``
  pixels. ``P`` (V, 3, 4) camera projections ``pixel ~ P [X; 1]`` whose third row gives the depth along the
  camera's axis (``P = K [R | t]`` with ``K[2, 2] = 1``); ``vertices`` (N, 3) world; ``faces`` (F, 3) vertex
  indices (valid: the host checks). Returns ``depth`` (V, H, W) (float64 here, float32 in the compiled backends):
  the depth of the nearest surface at each pixel centre, +inf where none, and ``face`` (V, H, W) int32: the
  index of that surface's triangle, ``NO_FACE`` where none.

  Per view, each vertex is projected to (u, v) = (h0 / h2, h1 / h2), h = P [X; 1], and snapped to the fixed-point
  grid of ``RASTER_SUBPIXEL`` steps per pixel, ``floor(u * RASTER_SUBPIXEL + 0.5)``. A triangle is skipped when a
  vertex has depth h2 <= ``RASTER_NEAR`` (no clipping at the near plane) or |u| or |v| > ``RASTER_GUARD``, and when
  its snapped area is zero (degenerate: it covers nothing). Both orientations are drawn (no back-face culling).
  Pixel (row, col) has its centre at (u, v) = (col, row) (the project's convention); it is covered when the
  centre lies inside the snapped triangle, decided exactly with integer edge functions. A centre on an edge (or a
  vertex) is decided by the top-left rule (Direct3D's): it belongs to the triangle that holds the point an
  infinitesimal step right of it (and, for horizontal edges, a smaller step down), i.e. the triangle's own top and
  left edges include their centres, its right and bottom edges do not. So the triangles of a closed mesh cover
  every pixel centre inside its silhouette exactly as many times as the surface crosses the centre's ray: no
  cracks and no double coverage along shared edges.
  The depth at a covered centre is perspective-correct: 1 / z interpolated linearly in the screen with the centre's
  barycentric coordinates in the snapped triangle. The nearest (smallest depth) triangle wins; among triangles at
  exactly the same computed depth, the smallest face index. (The compiled backends project and snap in float64
  and test coverage in int64, as here, but interpolate the depth in float32, so where two triangles' depths agree
  to float32 rounding they may pick the other one.)
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from ..contract import NO_FACE, RASTER_GUARD, RASTER_NEAR, RASTER_SUBPIXEL

CANDIDATES_PER_CHUNK = 1 << 20  # (triangle, pixel) pairs tested at once: ~200 bytes of temporaries each


def snapped_triangles(P, vertices, faces) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One view's drawable triangles: their face indices (T,), snapped vertices (T, 3, 2) int64 in fixed-point
    pixels, ordered counter-clockwise on the screen (positive area: y points down, so "counter-clockwise" is
    ``(b - a) x (c - a) > 0``), the vertices' depths (T, 3) and the doubled areas (T,) int64."""
    h = vertices @ P[:, :3].T + P[:, 3]
    z = h[:, 2]
    in_front = z > RASTER_NEAR
    safe = np.where(in_front, z, 1.0)
    uv = h[:, :2] / safe[:, None]
    usable = in_front & np.all(np.abs(uv) <= RASTER_GUARD, axis=1)
    fixed = np.floor(np.where(usable[:, None], uv, 0.0) * RASTER_SUBPIXEL + 0.5).astype(np.int64)
    drawn = np.flatnonzero(np.all(usable[faces], axis=1))
    corners, depths = fixed[faces[drawn]], z[faces[drawn]]  # (T, 3, 2), (T, 3)
    area = edge_function(corners[:, 0], corners[:, 1], corners[:, 2])
    flip = area < 0  # clockwise on the screen: swap the last two vertices
    corners[flip] = corners[flip][:, [0, 2, 1]]
    depths[flip] = depths[flip][:, [0, 2, 1]]
    keep = area != 0
    return drawn[keep], corners[keep], depths[keep], np.abs(area[keep])


def edge_function(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(b - a) x (p - a) for (..., 2) int64 points: positive when p lies left of a -> b on the screen (y down: the
    interior side of a counter-clockwise triangle's edge)."""
    return (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (p[..., 0] - a[..., 0])


def owns_its_centres(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether the counter-clockwise edge a -> b is a top or left edge (top-left rule): its own centres are inside.
    The interior holds the point a step right of the centre when the edge runs up the screen (dy < 0), or, for a
    horizontal edge, a step down when it runs right (dx > 0)."""
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return (dy < 0) | ((dy == 0) & (dx > 0))


def covered_pixels(P, vertices, faces, height: int, width: int) -> Iterator[tuple[np.ndarray, ...]]:
    """Every (triangle, pixel) pair of one view where the triangle covers the pixel's centre, in chunks: (face
    indices, rows, columns, depths), each (M,). ``P`` (3, 4); the rest as :func:`rasterize`."""
    ids, corners, depths, area = snapped_triangles(P, vertices, faces)
    step = RASTER_SUBPIXEL
    low, high = corners.min(axis=1), corners.max(axis=1)  # (T, 2) fixed point
    first = np.maximum(-(-low // step), 0)  # the first pixel centre at or after the low corner, clipped
    last = np.minimum(high // step, [width - 1, height - 1])
    spans = np.maximum(last - first + 1, 0)
    # a box of more than CANDIDATES_PER_CHUNK pixels is cut into bands of rows (each band then one entry)
    band_rows = np.maximum(CANDIDATES_PER_CHUNK // np.maximum(spans[:, 0], 1), 1)
    bands = np.maximum(-(-spans[:, 1] // band_rows), 1)
    entry = np.repeat(np.arange(len(ids)), bands)
    band = np.arange(len(entry)) - np.repeat(np.cumsum(bands) - bands, bands)
    first = first[entry] + np.stack([np.zeros_like(band), band * band_rows[entry]], axis=-1)
    spans = np.stack([spans[entry, 0], np.minimum(band_rows[entry], spans[entry, 1] - band * band_rows[entry])], -1)
    ids, corners, depths, area = ids[entry], corners[entry], depths[entry], area[entry]
    counts = spans[:, 0] * spans[:, 1]
    hit = np.flatnonzero(counts > 0)
    ends = np.cumsum(counts[hit])
    start = 0
    while start < len(hit):
        base = ends[start] - counts[hit[start]]
        stop = max(start + 1, int(np.searchsorted(ends, base + CANDIDATES_PER_CHUNK, side="right")))
        chunk = hit[start:stop]
        start = stop
        n = counts[chunk]
        owner = np.repeat(np.arange(len(chunk)), n)
        offset = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        cols = first[chunk, 0][owner] + offset % spans[chunk, 0][owner]
        rows = first[chunk, 1][owner] + offset // spans[chunk, 0][owner]
        centre = np.stack([cols, rows], axis=-1) * step
        tri = corners[chunk][owner]  # (M, 3, 2)
        weights = []
        inside = np.ones(len(owner), bool)
        for i in range(3):  # the weight of vertex i is the edge function of the edge opposite it
            a, b = tri[:, (i + 1) % 3], tri[:, (i + 2) % 3]
            e = edge_function(a, b, centre)
            inside &= (e > 0) | ((e == 0) & owns_its_centres(a, b))
            weights.append(e)
        weights = np.stack(weights, axis=-1)[inside] / area[chunk][owner[inside], None]
        inverse_depth = np.sum(weights / depths[chunk][owner[inside]], axis=-1)
        yield ids[chunk][owner[inside]], rows[inside], cols[inside], 1.0 / inverse_depth


def rasterize(P, vertices, faces, height, width, *, device="cpu"):
    """Z-buffer of V views: depth (V, H, W) float64 (+inf: no surface) and face (V, H, W) int32 (``NO_FACE``)."""
    P, vertices = np.asarray(P, np.float64), np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    height, width = int(height), int(width)
    depth = np.full((len(P), height * width), np.inf)
    face = np.full((len(P), height * width), NO_FACE, np.int64)
    for view in range(len(P)):
        for ids, rows, cols, d in covered_pixels(P[view], vertices, faces, height, width):
            pixel = rows * width + cols
            order = np.lexsort((ids, d, pixel))  # per pixel: nearest first, then the smallest face index
            pixel, d, ids = pixel[order], d[order], ids[order]
            first = np.ones(len(pixel), bool)
            first[1:] = pixel[1:] != pixel[:-1]
            pixel, d, ids = pixel[first], d[first], ids[first]
            held_depth, held_face = depth[view, pixel], face[view, pixel]
            better = (d < held_depth) | ((d == held_depth) & (ids < held_face))
            depth[view, pixel[better]] = d[better]
            face[view, pixel[better]] = ids[better]
    shape = (len(P), height, width)
    return depth.reshape(shape), face.reshape(shape).astype(np.int32)
