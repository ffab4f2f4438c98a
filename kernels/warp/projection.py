"""Batched projection of world points through cameras (Warp, float32)."""

from __future__ import annotations

import numpy as np
import warp as wp

from ._common import project, to_device


@wp.kernel
def project_points_kernel(
    P: wp.array3d(dtype=wp.float32),
    X: wp.array(dtype=wp.vec3),
    pixels: wp.array3d(dtype=wp.float32),
    depth: wp.array2d(dtype=wp.float32),
):
    view, point = wp.tid()
    projected = project(P, view, X[point])
    pixels[view, point, 0] = projected[0]
    pixels[view, point, 1] = projected[1]
    depth[view, point] = projected[2]


def project_points(P: np.ndarray, X: np.ndarray, *, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Project N points through V cameras; contract of ``kernels.numpy.projection.project_points`` (float32 out)."""
    views, points = P.shape[0], X.shape[0]
    P_device = to_device(P, wp.float32, device)
    X_device = to_device(X, wp.vec3, device)
    pixels = wp.empty((views, points, 2), dtype=wp.float32, device=device)
    depth = wp.empty((views, points), dtype=wp.float32, device=device)
    wp.launch(
        project_points_kernel, dim=(views, points), inputs=[P_device, X_device], outputs=[pixels, depth], device=device
    )
    return pixels.numpy(), depth.numpy()
