"""Bundle adjustment kernel (Warp): reprojection residuals and analytic Jacobians, one thread per observation.
Contract: ``ibmgpu.kernels.numpy.bundle``. Float64 throughout (Warp has float64 on the CPU and CUDA): the normal
equations of bundle adjustment square the Jacobian's condition, which float32 cannot hold."""

import numpy as np
import warp as wp

from ..numpy import bundle as reference
from ._common import to_device

SERIES_ANGLE = wp.constant(wp.float64(reference.SERIES_ANGLE))


@wp.func
def rotation(w: wp.vec3d) -> wp.mat33d:
    """``exp([w]x)`` by Rodrigues, the coefficients from their series below SERIES_ANGLE."""
    one = wp.float64(1.0)
    theta2 = wp.dot(w, w)
    theta = wp.sqrt(theta2)
    a = one - theta2 / wp.float64(6.0)
    b = wp.float64(0.5) - theta2 / wp.float64(24.0)
    if theta >= SERIES_ANGLE:
        a = wp.sin(theta) / theta
        half = wp.sin(wp.float64(0.5) * theta) / theta
        b = wp.float64(2.0) * half * half
    K = wp.skew(w)
    return wp.identity(n=3, dtype=wp.float64) + a * K + b * (K * K)


@wp.kernel
def reprojection_kernel(
    poses: wp.array2d(dtype=wp.float64),
    intrinsics: wp.array2d(dtype=wp.float64),
    points: wp.array2d(dtype=wp.float64),
    pose_index: wp.array(dtype=wp.int32),
    intrinsic_index: wp.array(dtype=wp.int32),
    point_index: wp.array(dtype=wp.int32),
    pixels: wp.array2d(dtype=wp.float64),
    residuals: wp.array2d(dtype=wp.float64),
    J_pose: wp.array3d(dtype=wp.float64),
    J_intrinsics: wp.array3d(dtype=wp.float64),
    J_point: wp.array3d(dtype=wp.float64),
):
    o = wp.tid()
    i = pose_index[o]
    c = intrinsic_index[o]
    p = point_index[o]
    one = wp.float64(1.0)
    two = wp.float64(2.0)
    R = rotation(wp.vec3d(poses[i, 0], poses[i, 1], poses[i, 2]))
    X_c = R * wp.vec3d(points[p, 0], points[p, 1], points[p, 2]) + wp.vec3d(poses[i, 3], poses[i, 4], poses[i, 5])
    f = intrinsics[c, 0]
    k1 = intrinsics[c, 3]
    k2 = intrinsics[c, 4]
    inverse_depth = one / X_c[2]
    x = X_c[0] * inverse_depth
    y = X_c[1] * inverse_depth
    r2 = x * x + y * y
    d = one + k1 * r2 + k2 * r2 * r2
    slope = k1 + two * k2 * r2
    residuals[o, 0] = f * d * x + intrinsics[c, 1] - pixels[o, 0]
    residuals[o, 1] = f * d * y + intrinsics[c, 2] - pixels[o, 1]
    cross = two * f * x * y * slope
    distortion = wp.mat22d(f * (d + two * x * x * slope), cross, cross, f * (d + two * y * y * slope))
    zero = wp.float64(0.0)
    projection = wp.matrix(
        inverse_depth, zero, -x * inverse_depth, zero, inverse_depth, -y * inverse_depth, shape=(2, 3), dtype=wp.float64
    )
    A = distortion * projection  # d(u, v) / dX_c
    A_rotation = A * wp.skew(-X_c)
    A_point = A * R
    for row in range(2):
        for k in range(3):
            J_pose[o, row, k] = A_rotation[row, k]
            J_pose[o, row, 3 + k] = A[row, k]
            J_point[o, row, k] = A_point[row, k]
    J_intrinsics[o, 0, 0] = d * x
    J_intrinsics[o, 0, 1] = one
    J_intrinsics[o, 0, 2] = zero
    J_intrinsics[o, 0, 3] = f * x * r2
    J_intrinsics[o, 0, 4] = f * x * r2 * r2
    J_intrinsics[o, 1, 0] = d * y
    J_intrinsics[o, 1, 1] = zero
    J_intrinsics[o, 1, 2] = one
    J_intrinsics[o, 1, 3] = f * y * r2
    J_intrinsics[o, 1, 4] = f * y * r2 * r2


def reprojection_jacobians(
    poses, intrinsics, points, pose_index, intrinsic_index, point_index, pixels, *, device="cpu"
):
    n = len(pixels)
    residuals = wp.empty((n, 2), dtype=wp.float64, device=device)
    J_pose = wp.empty((n, 2, 6), dtype=wp.float64, device=device)
    J_intrinsics = wp.empty((n, 2, 5), dtype=wp.float64, device=device)
    J_point = wp.empty((n, 2, 3), dtype=wp.float64, device=device)
    if n:
        wp.launch(
            reprojection_kernel,
            dim=n,
            inputs=[
                to_device(np.reshape(poses, (-1, 6)), wp.float64, device),
                to_device(np.reshape(intrinsics, (-1, 5)), wp.float64, device),
                to_device(np.reshape(points, (-1, 3)), wp.float64, device),
                to_device(pose_index, wp.int32, device),
                to_device(intrinsic_index, wp.int32, device),
                to_device(point_index, wp.int32, device),
                to_device(pixels, wp.float64, device),
            ],
            outputs=[residuals, J_pose, J_intrinsics, J_point],
            device=device,
        )
    return residuals.numpy(), J_pose.numpy(), J_intrinsics.numpy(), J_point.numpy()
