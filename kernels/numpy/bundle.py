"""Bundle adjustment reference, float64: reprojection residuals and their analytic Jacobians, one row per observation.

All three backends share this contract (module ``bundle``, same names and arguments):

- ``reprojection_jacobians(poses, intrinsics, points, pose_index, intrinsic_index, point_index, pixels)``:
  ``poses`` (I, 6) float64, axis-angle ``w`` (3) then ``t`` (3), ``R = exp([w]x)`` (Rodrigues,
  ``R = I + a [w]x + b [w]x^2`` with ``a = sin(theta) / theta``, ``b = 2 sin^2(theta / 2) / theta^2``, their
  two-term series below ``SERIES_ANGLE``), camera point ``X_c = R X + t`` (camera looks along +z);
  ``intrinsics`` (C, 5) float64 ``f, cx, cy, k1, k2``, COLMAP's RADIAL model in ibmgpu's pixel convention (pixel
  centres at integer coordinates): ``x = X_c0 / X_c2``, ``y = X_c1 / X_c2``, ``r2 = x^2 + y^2``,
  ``d = 1 + k1 r2 + k2 r2^2``, ``u = f d x + cx``, ``v = f d y + cy``; ``points`` (P, 3) float64 world points;
  ``pose_index``, ``intrinsic_index``, ``point_index`` (O,) int32 and ``pixels`` (O, 2) float64, the measured
  pixel of each observation.

  Returns ``residuals`` (O, 2) = projected - measured (pixels), ``J_pose`` (O, 2, 6), the derivative with respect
  to a *left* perturbation of the camera frame ``X_c' = exp([dw]x) X_c + dt`` (so ``dX_c / dw = -[X_c]x``,
  ``dX_c / dt = I``; the host updates ``R <- exp(dw) R``, ``t <- exp(dw) t + dt``), ``J_intrinsics`` (O, 2, 5)
  in the order ``f, cx, cy, k1, k2``, and ``J_point`` (O, 2, 3) = ``dX_c/dX = R`` through the projection.
  Observations with ``X_c2 <= 0`` get whatever the formulas give (infinities, NaN at 0): the host excludes them.
"""

import numpy as np

SERIES_ANGLE = 1.0e-4  # below this angle (radians) the Rodrigues coefficients come from their series (exact in f64)


def hat(v):
    """(N, 3, 3) cross-product matrices ``[v]x`` of (N, 3) vectors: ``[v]x a = v x a``."""
    zero = np.zeros(len(v))
    return np.stack(
        [
            np.stack([zero, -v[:, 2], v[:, 1]], axis=1),
            np.stack([v[:, 2], zero, -v[:, 0]], axis=1),
            np.stack([-v[:, 1], v[:, 0], zero], axis=1),
        ],
        axis=1,
    )


def rotation_matrices(omega):
    """(N, 3, 3) rotations ``exp([w]x)`` of (N, 3) axis-angle vectors (module docstring), stable as ``|w| -> 0``."""
    omega = np.asarray(omega, np.float64).reshape(-1, 3)
    theta2 = np.sum(omega * omega, axis=1)
    theta = np.sqrt(theta2)
    series = theta < SERIES_ANGLE
    safe = np.where(series, 1.0, theta)
    a = np.where(series, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    half = np.sin(0.5 * safe) / safe
    b = np.where(series, 0.5 - theta2 / 24.0, 2.0 * half * half)
    K = hat(omega)
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def reprojection_jacobians(
    poses, intrinsics, points, pose_index, intrinsic_index, point_index, pixels, *, device="cpu"
):
    """Residuals (O, 2) and Jacobians (O, 2, 6), (O, 2, 5), (O, 2, 3) of O observations (module docstring)."""
    poses = np.asarray(poses, np.float64)
    intrinsics = np.asarray(intrinsics, np.float64)[np.asarray(intrinsic_index)]
    pixels = np.asarray(pixels, np.float64)
    pose_index = np.asarray(pose_index)
    R = rotation_matrices(poses[:, :3])[pose_index]  # (O, 3, 3)
    X_c = np.einsum("oij,oj->oi", R, np.asarray(points, np.float64)[np.asarray(point_index)]) + poses[pose_index, 3:]
    f, cx, cy, k1, k2 = intrinsics.T
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inverse_depth = 1.0 / X_c[:, 2]
        x = X_c[:, 0] * inverse_depth
        y = X_c[:, 1] * inverse_depth
        r2 = x * x + y * y
        d = 1.0 + k1 * r2 + k2 * r2 * r2
        slope = k1 + 2.0 * k2 * r2  # dd / dr2
        residuals = np.stack([f * d * x + cx - pixels[:, 0], f * d * y + cy - pixels[:, 1]], axis=1)
        # d(u, v) / d(x, y), then d(x, y) / dX_c
        cross = 2.0 * f * x * y * slope
        distortion = np.stack(
            [np.stack([f * (d + 2.0 * x * x * slope), cross], 1), np.stack([cross, f * (d + 2.0 * y * y * slope)], 1)],
            axis=1,
        )
        zero = np.zeros_like(x)
        projection = np.stack(
            [
                np.stack([inverse_depth, zero, -x * inverse_depth], axis=1),
                np.stack([zero, inverse_depth, -y * inverse_depth], axis=1),
            ],
            axis=1,
        )
        A = distortion @ projection  # (O, 2, 3) d(u, v) / dX_c
        J_pose = np.concatenate([A @ hat(-X_c), A], axis=2)
        J_point = A @ R
        one = np.ones_like(x)
        J_intrinsics = np.stack(
            [
                np.stack([d * x, one, zero, f * x * r2, f * x * r2 * r2], axis=1),
                np.stack([d * y, zero, one, f * y * r2, f * y * r2 * r2], axis=1),
            ],
            axis=1,
        )
    return residuals, J_pose, J_intrinsics, J_point
