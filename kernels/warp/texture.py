"""Texture baking kernel (Warp): one thread per texel, projection in float64, the bilinear sample in float32.

Contract: ``ibmgpu.kernels.numpy.texture``.
"""

import numpy as np
import warp as wp

from ..contract import RASTER_NEAR, TEXTURE_GAIN, TEXTURE_OFFSET
from ._common import to_device

NEAR = wp.constant(wp.float64(RASTER_NEAR))


@wp.kernel
def texel_colours_kernel(
    P: wp.array3d(dtype=wp.float64),
    images: wp.array4d(dtype=wp.uint8),
    points: wp.array2d(dtype=wp.float64),
    views: wp.array1d(dtype=wp.int32),
    gains: wp.array3d(dtype=wp.float32),
    colours: wp.array2d(dtype=wp.float32),
):
    t = wp.tid()
    view = views[t]
    h = wp.vec3d()
    for r in range(3):
        h[r] = (
            P[view, r, 0] * points[t, 0] + P[view, r, 1] * points[t, 1] + P[view, r, 2] * points[t, 2] + P[view, r, 3]
        )
    if h[2] <= NEAR:
        for c in range(3):
            colours[t, c] = 0.0
        return
    height = images.shape[1]
    width = images.shape[2]
    u = wp.clamp(h[0] / h[2], wp.float64(0.0), wp.float64(width - 1))
    v = wp.clamp(h[1] / h[2], wp.float64(0.0), wp.float64(height - 1))
    col0 = wp.min(int(wp.floor(u)), width - 1)
    row0 = wp.min(int(wp.floor(v)), height - 1)
    fx = float(u - wp.float64(col0))
    fy = float(v - wp.float64(row0))
    col1 = wp.min(col0 + 1, width - 1)
    row1 = wp.min(row0 + 1, height - 1)
    for c in range(3):
        top = (1.0 - fx) * float(images[view, row0, col0, c]) + fx * float(images[view, row0, col1, c])
        bottom = (1.0 - fx) * float(images[view, row1, col0, c]) + fx * float(images[view, row1, col1, c])
        sample = (1.0 - fy) * top + fy * bottom
        colours[t, c] = wp.clamp(gains[view, c, TEXTURE_GAIN] * sample + gains[view, c, TEXTURE_OFFSET], 0.0, 255.0)


def texel_colours(P, images, points, views, gains, *, device="cpu"):
    colours = wp.empty((len(points), 3), dtype=wp.float32, device=device)
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    inputs = [
        to_device(P, wp.float64, device),
        to_device(images, wp.uint8, device),
        to_device(points, wp.float64, device),
        to_device(views, wp.int32, device),
        to_device(gains, wp.float32, device),
    ]
    wp.launch(texel_colours_kernel, dim=len(points), inputs=inputs, outputs=[colours], device=device)
    return colours.numpy()
