"""Public batched projection: many points through many cameras, on any backend."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from . import backends
from .camera import Camera, stack_projections
from .errors import InputError
from .memory import check_allocation
from .views import as_points, check_cameras

Backend = Literal["numpy", "warp", "taichi", "auto"]


def project_points(
    cameras: Sequence[Camera] | np.ndarray,
    points,
    *,
    backend: Backend = "auto",
    device: str = "cpu",
) -> tuple[np.ndarray, np.ndarray]:
    """Project N world points through V cameras.

    Args:
        cameras: V :class:`Camera` objects, or a (V, 3, 4) array of projection matrices whose third row gives depth.
        points: (N, 3) world points.
        backend: "numpy" (float64), "warp", "taichi" (float32) or "auto".
        device: "cpu", "cuda" or "cuda:N".

    Returns:
        pixels (V, N, 2) ``(u, v)`` with pixel centres at integers, and depth (V, N) (camera-frame z);
        float64 from NumPy, float32 from Warp and Taichi.
    """
    if isinstance(cameras, np.ndarray):
        P = np.asarray(cameras, dtype=np.float64)
        if P.ndim != 3 or P.shape[1:] != (3, 4):
            raise InputError(f"cameras must be a list of Camera or a (V, 3, 4) array, got shape {P.shape}")
    else:
        P = stack_projections(check_cameras(cameras, "project_points", sized=False))
    X = as_points(points)
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(X))):
        raise InputError("cameras and points must be finite (found NaN or infinity)")
    check_allocation(P.shape[0] * X.shape[0] * 3 * 8, f"projection of {X.shape[0]} points through {P.shape[0]} views")
    implementation = backends.resolve("project_points", backend, device)
    return implementation(np.ascontiguousarray(P), X)
