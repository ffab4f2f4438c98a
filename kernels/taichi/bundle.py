"""Bundle adjustment kernel (Taichi): reprojection residuals and analytic Jacobians, one iteration per observation.
Contract: ``ibmgpu.kernels.numpy.bundle``. Float64 throughout (Taichi has f64 on the CPU and CUDA; the normal
equations square the Jacobian's condition, which float32 cannot hold). Taichi's literals are f32 here
(``default_fp``, KERNELS.md): every constant below is exact in f32 (integers, halves) or divides an f64 value, and
``SERIES_ANGLE`` (a threshold) only decides which exact formula runs."""

import numpy as np
import taichi as ti

from ..numpy import bundle as reference

SERIES_ANGLE = reference.SERIES_ANGLE
vec3d = ti.types.vector(3, ti.f64)
mat3d = ti.types.matrix(3, 3, ti.f64)


@ti.func
def skew(w: vec3d) -> mat3d:
    return mat3d([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


@ti.func
def rotation(w: vec3d) -> mat3d:
    """``exp([w]x)`` by Rodrigues, the coefficients from their series below SERIES_ANGLE."""
    theta2 = w.dot(w)
    theta = ti.sqrt(theta2)
    a = 1.0 - theta2 / 6.0
    b = 0.5 - theta2 / 24.0
    if theta >= ti.f64(SERIES_ANGLE):
        a = ti.sin(theta) / theta
        half = ti.sin(0.5 * theta) / theta
        b = 2.0 * half * half
    K = skew(w)
    return ti.Matrix.identity(ti.f64, 3) + a * K + b * (K @ K)


@ti.kernel
def reprojection_kernel(
    poses: ti.types.ndarray(dtype=ti.f64, ndim=2),
    intrinsics: ti.types.ndarray(dtype=ti.f64, ndim=2),
    points: ti.types.ndarray(dtype=ti.f64, ndim=2),
    pose_index: ti.types.ndarray(dtype=ti.i32, ndim=1),
    intrinsic_index: ti.types.ndarray(dtype=ti.i32, ndim=1),
    point_index: ti.types.ndarray(dtype=ti.i32, ndim=1),
    pixels: ti.types.ndarray(dtype=ti.f64, ndim=2),
    residuals: ti.types.ndarray(dtype=ti.f64, ndim=2),
    J_pose: ti.types.ndarray(dtype=ti.f64, ndim=3),
    J_intrinsics: ti.types.ndarray(dtype=ti.f64, ndim=3),
    J_point: ti.types.ndarray(dtype=ti.f64, ndim=3),
):
    for o in range(pixels.shape[0]):
        i, c, p = pose_index[o], intrinsic_index[o], point_index[o]
        R = rotation(vec3d(poses[i, 0], poses[i, 1], poses[i, 2]))
        X_c = R @ vec3d(points[p, 0], points[p, 1], points[p, 2]) + vec3d(poses[i, 3], poses[i, 4], poses[i, 5])
        f, k1, k2 = intrinsics[c, 0], intrinsics[c, 3], intrinsics[c, 4]
        inverse_depth = 1.0 / X_c[2]
        x = X_c[0] * inverse_depth
        y = X_c[1] * inverse_depth
        r2 = x * x + y * y
        d = 1.0 + k1 * r2 + k2 * r2 * r2
        slope = k1 + 2.0 * k2 * r2
        residuals[o, 0] = f * d * x + intrinsics[c, 1] - pixels[o, 0]
        residuals[o, 1] = f * d * y + intrinsics[c, 2] - pixels[o, 1]
        cross = 2.0 * f * x * y * slope
        distortion = ti.Matrix([[f * (d + 2.0 * x * x * slope), cross], [cross, f * (d + 2.0 * y * y * slope)]], ti.f64)
        projection = ti.Matrix(
            [[inverse_depth, 0.0, -x * inverse_depth], [0.0, inverse_depth, -y * inverse_depth]], ti.f64
        )
        A = distortion @ projection  # d(u, v) / dX_c
        A_rotation = A @ skew(-X_c)
        A_point = A @ R
        for row, k in ti.static(ti.ndrange(2, 3)):
            J_pose[o, row, k] = A_rotation[row, k]
            J_pose[o, row, 3 + k] = A[row, k]
            J_point[o, row, k] = A_point[row, k]
        J_intrinsics[o, 0, 0] = d * x
        J_intrinsics[o, 0, 1] = 1.0
        J_intrinsics[o, 0, 2] = 0.0
        J_intrinsics[o, 0, 3] = f * x * r2
        J_intrinsics[o, 0, 4] = f * x * r2 * r2
        J_intrinsics[o, 1, 0] = d * y
        J_intrinsics[o, 1, 1] = 0.0
        J_intrinsics[o, 1, 2] = 1.0
        J_intrinsics[o, 1, 3] = f * y * r2
        J_intrinsics[o, 1, 4] = f * y * r2 * r2


def reprojection_jacobians(
    poses, intrinsics, points, pose_index, intrinsic_index, point_index, pixels, *, device="cpu"
):
    n = len(pixels)
    residuals = np.empty((n, 2), np.float64)
    J_pose = np.empty((n, 2, 6), np.float64)
    J_intrinsics = np.empty((n, 2, 5), np.float64)
    J_point = np.empty((n, 2, 3), np.float64)
    if n:
        reprojection_kernel(
            np.ascontiguousarray(np.reshape(poses, (-1, 6)), np.float64),
            np.ascontiguousarray(np.reshape(intrinsics, (-1, 5)), np.float64),
            np.ascontiguousarray(np.reshape(points, (-1, 3)), np.float64),
            np.ascontiguousarray(pose_index, np.int32),
            np.ascontiguousarray(intrinsic_index, np.int32),
            np.ascontiguousarray(point_index, np.int32),
            np.ascontiguousarray(pixels, np.float64),
            residuals,
            J_pose,
            J_intrinsics,
            J_point,
        )
    return residuals, J_pose, J_intrinsics, J_point
