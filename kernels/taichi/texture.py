"""Texture baking kernel (Taichi): one iteration per texel, projection in float64, the bilinear sample in float32.

Contract: ``ibmgpu.kernels.numpy.texture``.
"""

import numpy as np
import taichi as ti

from ..contract import RASTER_NEAR, TEXTURE_GAIN, TEXTURE_OFFSET


@ti.kernel
def texel_colours_kernel(
    P: ti.types.ndarray(dtype=ti.f64, ndim=3),
    images: ti.types.ndarray(dtype=ti.u8, ndim=4),
    points: ti.types.ndarray(dtype=ti.f64, ndim=2),
    views: ti.types.ndarray(dtype=ti.i32, ndim=1),
    gains: ti.types.ndarray(dtype=ti.f32, ndim=3),
    colours: ti.types.ndarray(dtype=ti.f32, ndim=2),
):
    for t in range(points.shape[0]):
        view = views[t]
        h = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
        for r in ti.static(range(3)):
            h[r] = P[view, r, 0] * points[t, 0] + P[view, r, 1] * points[t, 1] + P[view, r, 2] * points[t, 2]
            h[r] += P[view, r, 3]
        for c in ti.static(range(3)):
            colours[t, c] = 0.0
        if h[2] > ti.f64(RASTER_NEAR):
            height, width = images.shape[1], images.shape[2]
            u = ti.min(ti.max(h[0] / h[2], ti.f64(0.0)), ti.f64(width - 1))
            v = ti.min(ti.max(h[1] / h[2], ti.f64(0.0)), ti.f64(height - 1))
            col0 = ti.min(ti.i32(ti.floor(u)), width - 1)
            row0 = ti.min(ti.i32(ti.floor(v)), height - 1)
            fx = ti.f32(u - ti.f64(col0))
            fy = ti.f32(v - ti.f64(row0))
            col1, row1 = ti.min(col0 + 1, width - 1), ti.min(row0 + 1, height - 1)
            for c in ti.static(range(3)):
                top = (1.0 - fx) * ti.f32(images[view, row0, col0, c]) + fx * ti.f32(images[view, row0, col1, c])
                bottom = (1.0 - fx) * ti.f32(images[view, row1, col0, c]) + fx * ti.f32(images[view, row1, col1, c])
                sample = (1.0 - fy) * top + fy * bottom
                value = gains[view, c, TEXTURE_GAIN] * sample + gains[view, c, TEXTURE_OFFSET]
                colours[t, c] = ti.min(ti.max(value, 0.0), 255.0)


def texel_colours(P, images, points, views, gains, *, device="cpu"):
    colours = np.zeros((len(points), 3), np.float32)
    if len(points) == 0:
        return colours
    arrays = [
        np.ascontiguousarray(P, np.float64),
        np.ascontiguousarray(images, np.uint8),
        np.ascontiguousarray(points, np.float64),
        np.ascontiguousarray(views, np.int32),
        np.ascontiguousarray(gains, np.float32),
    ]
    texel_colours_kernel(*arrays, colours)
    return colours
