"""Batched projection of world points through cameras (Taichi, float32)."""

import numpy as np
import taichi as ti

from ._common import project


@ti.kernel
def project_points_kernel(
    P: ti.types.ndarray(dtype=ti.f32, ndim=3),
    X: ti.types.ndarray(dtype=ti.f32, ndim=2),
    pixels: ti.types.ndarray(dtype=ti.f32, ndim=3),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=2),
):
    for view, point in ti.ndrange(P.shape[0], X.shape[0]):
        projected = project(P, view, ti.math.vec3(X[point, 0], X[point, 1], X[point, 2]))
        pixels[view, point, 0] = projected[0]
        pixels[view, point, 1] = projected[1]
        depth[view, point] = projected[2]


def project_points(P: np.ndarray, X: np.ndarray, *, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Project N points through V cameras; contract of ``kernels.numpy.projection.project_points`` (float32 out).

    ``device`` was started by the registry (Taichi holds one arch per process); NumPy arrays cross to the GPU and
    back inside the call.
    """
    P32 = np.ascontiguousarray(P, dtype=np.float32)
    X32 = np.ascontiguousarray(X, dtype=np.float32)
    pixels = np.empty((P.shape[0], X.shape[0], 2), dtype=np.float32)
    depth = np.empty((P.shape[0], X.shape[0]), dtype=np.float32)
    project_points_kernel(P32, X32, pixels, depth)
    return pixels, depth
