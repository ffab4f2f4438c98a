"""Rasterization kernel (Warp): one thread per (view, triangle) over the pixel centres of its bounding box; vertices
projected and snapped in float64, coverage by exact int64 edge functions, depth interpolated in float32.

Two launches of one kernel make the z-buffer deterministic without 64-bit packed keys (warp 1.19 has int64
``atomic_min`` but no float-to-bits cast to build one): the first takes the atomic minimum of the depth, the second
the atomic minimum of the face index among the triangles whose depth equals it. Both run the same code up to that
point, so a triangle computes bit-identical depths in the two.

Contract: ``ibmgpu.kernels.numpy.raster``.
"""

import numpy as np
import warp as wp

from ..contract import NO_FACE, RASTER_GUARD, RASTER_NEAR, RASTER_SUBPIXEL, RASTER_UNSET
from ._common import to_device

SUBPIXEL = wp.constant(wp.float64(RASTER_SUBPIXEL))
GUARD = wp.constant(wp.float64(RASTER_GUARD))
NEAR = wp.constant(wp.float64(RASTER_NEAR))


@wp.func
def snap(P: wp.array3d(dtype=wp.float64), view: int, vertices: wp.array2d(dtype=wp.float64), index: int) -> wp.vec3d:
    """(x, y, depth) of a vertex in ``view``: its pixel in fixed point (whole numbers as float64) and its depth;
    depth -1 when the triangle must be skipped (at or behind the near plane, or beyond the guard band)."""
    X = vertices[index, 0]
    Y = vertices[index, 1]
    Z = vertices[index, 2]
    hx = P[view, 0, 0] * X + P[view, 0, 1] * Y + P[view, 0, 2] * Z + P[view, 0, 3]
    hy = P[view, 1, 0] * X + P[view, 1, 1] * Y + P[view, 1, 2] * Z + P[view, 1, 3]
    hz = P[view, 2, 0] * X + P[view, 2, 1] * Y + P[view, 2, 2] * Z + P[view, 2, 3]
    if hz <= NEAR:
        return wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(-1.0))
    u = hx / hz
    v = hy / hz
    if wp.abs(u) > GUARD or wp.abs(v) > GUARD:
        return wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(-1.0))
    return wp.vec3d(wp.floor(u * SUBPIXEL + wp.float64(0.5)), wp.floor(v * SUBPIXEL + wp.float64(0.5)), hz)


@wp.func
def owns_bias(ax: wp.int64, ay: wp.int64, bx: wp.int64, by: wp.int64) -> wp.int64:
    """1 for a top or left edge a -> b (its centres are inside), else 0: covered iff edge function + bias > 0."""
    if by < ay or (by == ay and bx > ax):
        return wp.int64(1)
    return wp.int64(0)


@wp.kernel
def rasterize_kernel(
    P: wp.array3d(dtype=wp.float64),
    vertices: wp.array2d(dtype=wp.float64),
    faces: wp.array2d(dtype=wp.int32),
    resolve_faces: int,
    depth: wp.array3d(dtype=wp.float32),
    face: wp.array3d(dtype=wp.int32),
):
    view, f = wp.tid()
    a = snap(P, view, vertices, faces[f, 0])
    b = snap(P, view, vertices, faces[f, 1])
    c = snap(P, view, vertices, faces[f, 2])
    if a[2] < wp.float64(0.0) or b[2] < wp.float64(0.0) or c[2] < wp.float64(0.0):
        return
    ax = wp.int64(a[0])
    ay = wp.int64(a[1])
    bx = wp.int64(b[0])
    by = wp.int64(b[1])
    cx = wp.int64(c[0])
    cy = wp.int64(c[1])
    inv_a = wp.float32(wp.float64(1.0) / a[2])
    inv_b = wp.float32(wp.float64(1.0) / b[2])
    inv_c = wp.float32(wp.float64(1.0) / c[2])
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    if area == wp.int64(0):
        return
    if area < wp.int64(0):  # clockwise on the screen: swap b and c
        swap_x = bx
        swap_y = by
        swap_inv = inv_b
        bx = cx
        by = cy
        inv_b = inv_c
        cx = swap_x
        cy = swap_y
        inv_c = swap_inv
        area = -area
    step = wp.int64(RASTER_SUBPIXEL)
    low_x = wp.min(ax, wp.min(bx, cx))
    low_y = wp.min(ay, wp.min(by, cy))
    high_x = wp.max(ax, wp.max(bx, cx))
    high_y = wp.max(ay, wp.max(by, cy))
    if high_x < wp.int64(0) or high_y < wp.int64(0):
        return
    height = depth.shape[1]
    width = depth.shape[2]
    col0 = int(0)
    row0 = int(0)
    if low_x > wp.int64(0):
        col0 = int((low_x + step - wp.int64(1)) // step)  # ceil of a positive quotient
    if low_y > wp.int64(0):
        row0 = int((low_y + step - wp.int64(1)) // step)
    col1 = wp.min(int(high_x // step), width - 1)
    row1 = wp.min(int(high_y // step), height - 1)
    bias_a = owns_bias(bx, by, cx, cy)  # the edge opposite a, and so on
    bias_b = owns_bias(cx, cy, ax, ay)
    bias_c = owns_bias(ax, ay, bx, by)
    scale = wp.float32(1.0) / wp.float32(area)
    px = wp.int64(col0) * step
    step_a = (cy - by) * step  # each edge function falls by this per column (exact: integers)
    step_b = (ay - cy) * step
    step_c = (by - ay) * step
    for row in range(row0, row1 + 1):
        py = wp.int64(row) * step
        ea = (cx - bx) * (py - by) - (cy - by) * (px - bx)
        eb = (ax - cx) * (py - cy) - (ay - cy) * (px - cx)
        ec = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
        entered = int(0)
        for col in range(col0, col1 + 1):
            if ea + bias_a > wp.int64(0) and eb + bias_b > wp.int64(0) and ec + bias_c > wp.int64(0):
                entered = 1
                inverse = (wp.float32(ea) * inv_a + wp.float32(eb) * inv_b + wp.float32(ec) * inv_c) * scale
                d = wp.float32(1.0) / inverse
                if resolve_faces == 0:
                    wp.atomic_min(depth, view, row, col, d)
                elif d == depth[view, row, col]:
                    wp.atomic_min(face, view, row, col, f)
            elif entered == 1:
                break  # a row crosses a convex triangle once
            ea -= step_a
            eb -= step_b
            ec -= step_c


@wp.kernel
def unset_faces_kernel(face: wp.array3d(dtype=wp.int32)):
    """Pixels no triangle reached get ``NO_FACE`` (on the device: no host pass over the buffer)."""
    view, row, col = wp.tid()
    if face[view, row, col] == RASTER_UNSET:
        face[view, row, col] = NO_FACE


def rasterize(P, vertices, faces, height, width, *, device="cpu"):
    shape = (len(P), int(height), int(width))
    depth = wp.full(shape, value=np.inf, dtype=wp.float32, device=device)
    face = wp.full(shape, value=RASTER_UNSET, dtype=wp.int32, device=device)
    inputs = [to_device(P, wp.float64, device), to_device(vertices, wp.float64, device)]
    inputs.append(to_device(np.reshape(faces, (-1, 3)), wp.int32, device))
    dim = (len(P), len(inputs[2]))
    if dim[0] and dim[1]:
        for resolve_faces in (0, 1):
            wp.launch(rasterize_kernel, dim=dim, inputs=[*inputs, resolve_faces], outputs=[depth, face], device=device)
    wp.launch(unset_faces_kernel, dim=shape, inputs=[face], device=device)
    return depth.numpy(), face.numpy()
