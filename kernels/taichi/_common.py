"""ti.func math shared by the Taichi kernels (projection, ...), and NumPy -> Taichi ndarray copies."""

import numpy as np
import taichi as ti


def to_device(array: np.ndarray, dtype):
    """A Taichi ndarray of ``dtype`` holding a copy of ``array`` (resident on the GPU under CUDA)."""
    field = ti.ndarray(dtype, array.shape)
    field.from_numpy(np.ascontiguousarray(array))
    return field


@ti.func
def project(P: ti.template(), view: ti.i32, X: ti.math.vec3) -> ti.math.vec3:
    """(u, v, depth) of world point X in camera ``view`` of P (V, 3, 4); u, v are NaN when the depth is 0."""
    x = P[view, 0, 0] * X[0] + P[view, 0, 1] * X[1] + P[view, 0, 2] * X[2] + P[view, 0, 3]
    y = P[view, 1, 0] * X[0] + P[view, 1, 1] * X[1] + P[view, 1, 2] * X[2] + P[view, 1, 3]
    z = P[view, 2, 0] * X[0] + P[view, 2, 1] * X[1] + P[view, 2, 2] * X[2] + P[view, 2, 3]
    result = ti.math.vec3(ti.math.nan, ti.math.nan, z)
    if z != 0.0:
        result = ti.math.vec3(x / z, y / z, z)
    return result


@ti.func
def rect_count(counts: ti.template(), view: ti.i32, r0: ti.i32, c0: ti.i32, r1: ti.i32, c1: ti.i32) -> ti.i32:
    """Object pixels in the inclusive rectangle rows r0..r1, columns c0..c1 of a summed-area table (V, H+1, W+1)."""
    return counts[view, r1 + 1, c1 + 1] - counts[view, r0, c1 + 1] - counts[view, r1 + 1, c0] + counts[view, r0, c0]


bounds5 = ti.types.vector(5, ti.f32)


@ti.func
def projected_bounds(Q: ti.template(), view: ti.i32, low: ti.math.vec3, size: ti.f32) -> bounds5:
    """Projection of the cube [low, low + size] (index space) in one view: (n_front, umin, umax, vmin, vmax), the
    number of the 8 corners in front (depth > 0) and the bounds of those corners' pixels."""
    umin, umax, vmin, vmax = 1.0e30, -1.0e30, 1.0e30, -1.0e30
    n_front = 0
    for corner in range(8):
        offset = ti.math.vec3(corner // 4, (corner // 2) % 2, corner % 2) * size
        p = project(Q, view, low + offset)
        if p[2] > 0.0:
            n_front += 1
            umin, umax = ti.min(umin, p[0]), ti.max(umax, p[0])
            vmin, vmax = ti.min(vmin, p[1]), ti.max(vmax, p[1])
    return bounds5(n_front, umin, umax, vmin, vmax)


@ti.func
def pixel_index(x: ti.f32, size: ti.i32) -> ti.i32:
    """The pixel whose centre ``x`` rounds to, ``floor(x + 0.5)``, clamped to [-1, size] first (before clipping)."""
    return ti.cast(ti.floor(ti.math.clamp(x, -1.0, size) + 0.5), ti.i32)


@ti.func
def bilinear(images: ti.template(), view: ti.i32, u: ti.f32, v: ti.f32) -> ti.f32:
    """Bilinear sample of image ``view`` of (V, H, W) at (u, v) inside [0, W - 1] x [0, H - 1]."""
    u0 = ti.min(ti.cast(ti.floor(u), ti.i32), images.shape[2] - 2)
    v0 = ti.min(ti.cast(ti.floor(v), ti.i32), images.shape[1] - 2)
    fu, fv = u - u0, v - v0
    return (1.0 - fv) * ((1.0 - fu) * images[view, v0, u0] + fu * images[view, v0, u0 + 1]) + fv * (
        (1.0 - fu) * images[view, v0 + 1, u0] + fu * images[view, v0 + 1, u0 + 1]
    )
