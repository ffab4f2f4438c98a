"""Batched projection of world points through cameras (float64 reference)."""

from __future__ import annotations

import numpy as np


def project_points(P: np.ndarray, X: np.ndarray, *, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Project N points through V cameras.

    Args:
        P: (V, 3, 4) float64 projection matrices ``K [R | t]`` (third row = depth, as :attr:`Camera.P`).
        X: (N, 3) float64 world points.

    Returns:
        pixels (V, N, 2) float64 ``(u, v)``, pixel centres at integers (NaN where the depth is 0);
        depth (V, N) float64, camera-frame z (negative behind the camera).
    """
    homogeneous = np.einsum("vij,nj->vni", P[:, :, :3], X) + P[:, None, :, 3]
    depth = homogeneous[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = homogeneous[..., :2] / depth[..., None]
    pixels[depth == 0] = np.nan
    return pixels, depth
