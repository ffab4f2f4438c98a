"""Rasterization kernel (Taichi): one iteration per (view, triangle) over the pixel centres of its bounding box;
vertices projected and snapped in float64, coverage by exact int64 edge functions, depth interpolated in float32.

The z-buffer is made deterministic as in the Warp kernel: one kernel run twice, first the atomic minimum of the
depth, then the atomic minimum of the face index among the triangles whose depth equals it. On CUDA the buffers are
Taichi ndarrays, on the GPU from the first launch to the one copy back (NumPy arguments would be copied in and out
at each launch); on the CPU they are NumPy arrays, used in place.

Contract: ``ibmgpu.kernels.numpy.raster``.
"""

import numpy as np
import taichi as ti

from ..contract import NO_FACE, RASTER_GUARD, RASTER_NEAR, RASTER_SUBPIXEL, RASTER_UNSET
from ._common import to_device


@ti.func
def snap(P: ti.template(), view: ti.i32, vertices: ti.template(), index: ti.i32) -> ti.types.vector(3, ti.f64):
    """(x, y, depth) of a vertex in ``view``: its pixel in fixed point (whole numbers as float64) and its depth;
    depth -1 when the triangle must be skipped (at or behind the near plane, or beyond the guard band)."""
    h = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
    for r in ti.static(range(3)):
        h[r] = (
            P[view, r, 0] * vertices[index, 0]
            + P[view, r, 1] * vertices[index, 1]
            + P[view, r, 2] * vertices[index, 2]
            + P[view, r, 3]
        )
    result = ti.Vector([0.0, 0.0, -1.0], dt=ti.f64)
    if h[2] > ti.f64(RASTER_NEAR):
        u, v = h[0] / h[2], h[1] / h[2]
        if ti.abs(u) <= ti.f64(float(RASTER_GUARD)) and ti.abs(v) <= ti.f64(float(RASTER_GUARD)):
            scale = ti.f64(float(RASTER_SUBPIXEL))
            result = ti.Vector([ti.floor(u * scale + ti.f64(0.5)), ti.floor(v * scale + ti.f64(0.5)), h[2]], dt=ti.f64)
    return result


@ti.func
def owns_bias(ax: ti.i64, ay: ti.i64, bx: ti.i64, by: ti.i64) -> ti.i64:
    """1 for a top or left edge a -> b (its centres are inside), else 0: covered iff edge function + bias > 0."""
    bias = ti.i64(0)
    if by < ay or (by == ay and bx > ax):
        bias = ti.i64(1)
    return bias


@ti.kernel
def rasterize_kernel(
    P: ti.types.ndarray(dtype=ti.f64, ndim=3),
    vertices: ti.types.ndarray(dtype=ti.f64, ndim=2),
    faces: ti.types.ndarray(dtype=ti.i32, ndim=2),
    resolve_faces: ti.i32,
    depth: ti.types.ndarray(dtype=ti.f32, ndim=3),
    face: ti.types.ndarray(dtype=ti.i32, ndim=3),
):
    for view, f in ti.ndrange(P.shape[0], faces.shape[0]):
        a = snap(P, view, vertices, faces[f, 0])
        b = snap(P, view, vertices, faces[f, 1])
        c = snap(P, view, vertices, faces[f, 2])
        if a[2] >= 0.0 and b[2] >= 0.0 and c[2] >= 0.0:
            ax, ay = ti.i64(a[0]), ti.i64(a[1])
            bx, by = ti.i64(b[0]), ti.i64(b[1])
            cx, cy = ti.i64(c[0]), ti.i64(c[1])
            inv_a, inv_b, inv_c = ti.f32(1.0 / a[2]), ti.f32(1.0 / b[2]), ti.f32(1.0 / c[2])
            area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
            if area < 0:  # clockwise on the screen: swap b and c
                bx, cx = cx, bx
                by, cy = cy, by
                inv_b, inv_c = inv_c, inv_b
                area = -area
            step = ti.i64(RASTER_SUBPIXEL)
            high_x, high_y = ti.max(ax, bx, cx), ti.max(ay, by, cy)
            if area > 0 and high_x >= 0 and high_y >= 0:
                low_x, low_y = ti.min(ax, bx, cx), ti.min(ay, by, cy)
                col0, row0 = 0, 0
                if low_x > 0:
                    col0 = ti.i32((low_x + step - 1) // step)  # ceil of a positive quotient
                if low_y > 0:
                    row0 = ti.i32((low_y + step - 1) // step)
                col1 = ti.min(ti.i32(high_x // step), depth.shape[2] - 1)
                row1 = ti.min(ti.i32(high_y // step), depth.shape[1] - 1)
                bias_a = owns_bias(bx, by, cx, cy)  # the edge opposite a, and so on
                bias_b = owns_bias(cx, cy, ax, ay)
                bias_c = owns_bias(ax, ay, bx, by)
                scale = ti.f32(1.0) / ti.f32(area)
                px = ti.i64(col0) * step
                # each edge function falls by these per column (exact: integers)
                step_a, step_b, step_c = (cy - by) * step, (ay - cy) * step, (by - ay) * step
                for row in range(row0, row1 + 1):
                    py = ti.i64(row) * step
                    ea = (cx - bx) * (py - by) - (cy - by) * (px - bx)
                    eb = (ax - cx) * (py - cy) - (ay - cy) * (px - cx)
                    ec = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
                    entered = False
                    for col in range(col0, col1 + 1):
                        if ea + bias_a > 0 and eb + bias_b > 0 and ec + bias_c > 0:
                            entered = True
                            inverse = (ti.f32(ea) * inv_a + ti.f32(eb) * inv_b + ti.f32(ec) * inv_c) * scale
                            d = ti.f32(1.0) / inverse
                            if resolve_faces == 0:
                                ti.atomic_min(depth[view, row, col], d)
                            elif d == depth[view, row, col]:
                                ti.atomic_min(face[view, row, col], f)
                        elif entered:
                            break  # a row crosses a convex triangle once
                        ea -= step_a
                        eb -= step_b
                        ec -= step_c


@ti.kernel
def unset_faces_kernel(face: ti.types.ndarray(dtype=ti.i32, ndim=3)):
    """Pixels no triangle reached get ``NO_FACE`` (on the device: no host pass over the buffer)."""
    for view, row, col in face:
        if face[view, row, col] == RASTER_UNSET:
            face[view, row, col] = NO_FACE


def rasterize(P, vertices, faces, height, width, *, device="cpu"):
    shape = (len(P), int(height), int(width))
    P, vertices = np.ascontiguousarray(P, np.float64), np.ascontiguousarray(vertices, np.float64)
    faces = np.ascontiguousarray(np.reshape(faces, (-1, 3)), np.int32)
    on_cpu = str(device) == "cpu"
    if on_cpu:  # NumPy arrays are used in place (KERNELS.md); Taichi's ndarray copies back are slow here
        depth, face = np.full(shape, np.inf, np.float32), np.full(shape, RASTER_UNSET, np.int32)
    else:  # on the device from the first launch to the one copy back
        depth, face = ti.ndarray(ti.f32, shape), ti.ndarray(ti.i32, shape)
        depth.fill(np.inf)
        face.fill(RASTER_UNSET)
        P, vertices, faces = to_device(P, ti.f64), to_device(vertices, ti.f64), to_device(faces, ti.i32)
    if shape[0] and faces.shape[0]:
        for resolve_faces in (0, 1):
            rasterize_kernel(P, vertices, faces, resolve_faces, depth, face)
    if on_cpu:
        face[face == RASTER_UNSET] = NO_FACE
        return depth, face
    unset_faces_kernel(face)
    return depth.to_numpy(), face.to_numpy()
