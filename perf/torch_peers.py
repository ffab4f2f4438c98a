"""Plain PyTorch versions of the benchmarked kernels: the peer a GPU user would write instead of ibmgpu.

Each function takes NumPy in and gives NumPy out, like the ibmgpu API rows it is timed against (uploads and the
download are inside the call), and is written the way a PyTorch user would: tensor ops, ``grid_sample`` and
``avg_pool2d``, loops only where memory forces them (views for the hull, chunks of planes for the sweep, chunks of
models for scoring). float32 where ibmgpu's kernels use float32, float64 where they use float64. They run on any
torch device (``"cpu"`` too, which is how they are checked against ibmgpu on a machine without a GPU).

Not written for voxel colouring / space carving (their per-layer visibility update is sequential, not a tensor
op) nor the graph-cut setup (an exact Euclidean distance transform and per-voxel patch correlation have no plain
PyTorch form): those families have no PyTorch row.
"""

from __future__ import annotations

import numpy as np

FLAT = 1e-2  # as the sweep reference: windows with less variance (grey levels^2) carry no NCC evidence


def project_points(P: np.ndarray, X: np.ndarray, device: str):
    """(V, N, 2) pixels and (V, N) depths of points X (N, 3) through P (V, 3, 4), float32."""
    import torch

    P = torch.as_tensor(P, dtype=torch.float32, device=device)
    X = torch.as_tensor(X, dtype=torch.float32, device=device)
    h = torch.einsum("vij,nj->vni", P[:, :, :3], X) + P[:, None, :, 3]
    return (h[..., :2] / h[..., 2:3]).cpu().numpy(), h[..., 2].cpu().numpy()


def visual_hull(P: np.ndarray, masks: np.ndarray, origin, voxel_size: float, shape, device: str) -> np.ndarray:
    """Occupancy (shape) bool: a voxel centre is carved by any view whose silhouette is background at its nearest
    pixel; outside an image it is kept (partial visibility). One pass over the whole grid per view."""
    import torch

    n_views, height, width = masks.shape
    P = torch.as_tensor(P, dtype=torch.float32, device=device)
    silhouettes = torch.as_tensor(masks, dtype=torch.bool, device=device).reshape(n_views, -1)
    axes = [
        float(origin[a]) + (torch.arange(n, device=device, dtype=torch.float32) + 0.5) * voxel_size
        for a, n in enumerate(shape)
    ]
    x, y, z = torch.meshgrid(*axes, indexing="ij")
    centres = torch.stack([x.reshape(-1), y.reshape(-1), z.reshape(-1)], dim=1)
    keep = torch.ones(len(centres), dtype=torch.bool, device=device)
    for v in range(n_views):
        h = centres @ P[v, :, :3].T + P[v, :, 3]
        u = torch.floor(h[:, 0] / h[:, 2] + 0.5).long()
        w = torch.floor(h[:, 1] / h[:, 2] + 0.5).long()
        inside = (h[:, 2] > 0) & (u >= 0) & (u < width) & (w >= 0) & (w < height)
        pixel = torch.where(inside, w * width + u, torch.zeros_like(u))
        keep &= ~inside | silhouettes[v, pixel]
    return keep.reshape(tuple(shape)).cpu().numpy()


def plane_sweep_sncc(
    ref: np.ndarray, sources: np.ndarray, homographies: np.ndarray, window: int, device: str, chunk: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Winner-take-all SNCC plane sweep: (best plane index (H, W) int64, best cost (H, W) float32).

    ref (H, W) and sources (S, Hs, Ws) grey float32; homographies (D, S, 3, 3) map reference pixels to source
    pixels (pixel centres at integers). Per plane: bilinear ``grid_sample`` of every source, window means by
    ``avg_pool2d`` (clipped at the border), zero-mean NCC where the whole window is valid and both windows are
    textured, the cost the mean of 1 - NCC over those sources (+inf where none).
    """
    import torch
    import torch.nn.functional as F

    height, width = ref.shape
    n_sources, source_height, source_width = sources.shape
    x = torch.as_tensor(ref, dtype=torch.float32, device=device)[None, None]
    images = torch.as_tensor(sources, dtype=torch.float32, device=device)[:, None]
    H = torch.as_tensor(homographies, dtype=torch.float32, device=device)
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=torch.float32),
        torch.arange(width, device=device, dtype=torch.float32),
        indexing="ij",
    )
    pixels = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # (H, W, 3)

    def window_mean(t):
        return F.avg_pool2d(t, window, stride=1, padding=window // 2, count_include_pad=False)

    mean_x, mean_xx = window_mean(x), window_mean(x * x)
    var_x = mean_xx - mean_x * mean_x
    best = torch.full((height, width), float("inf"), device=device)
    best_index = torch.zeros((height, width), dtype=torch.long, device=device)
    for start in range(0, len(H), chunk):
        block = H[start : start + chunk]  # (d, S, 3, 3)
        d = len(block)
        h = torch.einsum("dsij,hwj->dshwi", block, pixels)
        su, sv = h[..., 0] / h[..., 2], h[..., 1] / h[..., 2]
        valid = (h[..., 2] > 0) & (su >= 0) & (su <= source_width - 1) & (sv >= 0) & (sv <= source_height - 1)
        grid = torch.stack([2 * su / (source_width - 1) - 1, 2 * sv / (source_height - 1) - 1], dim=-1)
        grid = torch.where(valid[..., None], grid, torch.zeros_like(grid)).reshape(d * n_sources, height, width, 2)
        y = F.grid_sample(images.repeat(d, 1, 1, 1), grid, mode="bilinear", align_corners=True)
        y = y.reshape(d, n_sources, height, width) * valid
        means = window_mean(torch.stack([y, y * y, x[0, 0] * y, valid.float()], dim=2).reshape(-1, 1, height, width))
        mean_y, mean_yy, mean_xy, mean_valid = means.reshape(d, n_sources, 4, height, width).unbind(2)
        var_y = mean_yy - mean_y * mean_y
        counting = (mean_valid > 1 - 1e-4) & (var_x[0, 0] > FLAT) & (var_y > FLAT)
        ncc = (mean_xy - mean_x[0, 0] * mean_y) / torch.sqrt(torch.where(counting, var_x[0, 0] * var_y, 1.0))
        n = counting.sum(dim=1)
        cost = torch.where(counting, 1 - ncc, 0.0).sum(dim=1) / n.clamp(min=1)
        cost = torch.where(n > 0, cost, float("inf"))
        value, index = cost.min(dim=0)
        better = value < best
        best = torch.where(better, value, best)
        best_index = torch.where(better, index + start, best_index)
    return best_index.cpu().numpy(), best.cpu().numpy()


def score_hypotheses(
    models: np.ndarray, x1: np.ndarray, x2: np.ndarray, threshold: float, device: str, chunk: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """Inlier counts (M,) and MSAC costs (M,) of fundamental matrices (M, 3, 3) by squared Sampson error,
    float64."""
    import torch

    F_ = torch.as_tensor(models, dtype=torch.float64, device=device)
    ones = torch.ones((len(x1), 1), dtype=torch.float64, device=device)
    h1 = torch.cat([torch.as_tensor(x1, dtype=torch.float64, device=device), ones], dim=1)
    h2 = torch.cat([torch.as_tensor(x2, dtype=torch.float64, device=device), ones], dim=1)
    limit = float(threshold) ** 2
    counts, costs = [], []
    for start in range(0, len(F_), chunk):
        block = F_[start : start + chunk]
        mapped = torch.einsum("mij,nj->mni", block, h1)
        back = torch.einsum("mji,nj->mni", block, h2)
        numerator = torch.einsum("mni,ni->mn", mapped, h2) ** 2
        denominator = mapped[..., 0] ** 2 + mapped[..., 1] ** 2 + back[..., 0] ** 2 + back[..., 1] ** 2
        error = torch.where(denominator > 0, numerator / denominator, float("inf"))
        counts.append((error < limit).sum(dim=1))
        costs.append(error.clamp(max=limit).sum(dim=1))
    return torch.cat(counts).cpu().numpy(), torch.cat(costs).cpu().numpy()


def triangulate_linear(P: np.ndarray, pixels: np.ndarray, device: str) -> np.ndarray:
    """(N, 3) linear (DLT, inhomogeneous) triangulation of pixels (N, V, 2) seen in every view of P (V, 3, 4):
    least squares of the unit-normalised rows ``u P_3 - P_1``, ``v P_3 - P_2`` by batched normal equations,
    float64."""
    import torch

    P = torch.as_tensor(P, dtype=torch.float64, device=device)
    x = torch.as_tensor(pixels, dtype=torch.float64, device=device)
    rows = torch.cat(
        [x[..., 0:1] * P[None, :, 2] - P[None, :, 0], x[..., 1:2] * P[None, :, 2] - P[None, :, 1]], dim=1
    )  # (N, 2V, 4)
    rows = rows / torch.linalg.norm(rows, dim=2, keepdim=True)
    A, b = rows[..., :3], -rows[..., 3:]
    normal = A.transpose(1, 2) @ A
    return torch.linalg.solve(normal, A.transpose(1, 2) @ b)[..., 0].cpu().numpy()
