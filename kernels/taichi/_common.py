"""ti.func math shared by the Taichi kernels (projection, ...)."""

import taichi as ti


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
