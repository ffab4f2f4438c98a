"""Camera calibration: DLT resection, lens distortion, Zhang's planar calibration, stereo calibration (the
projective building blocks are in :mod:`ibmgpu.projective`).

The estimation is ours (Hartley & Zisserman ch. 4, 7; Zhang 2000); OpenCV only finds chessboard corners and is
the reference the tests compare against. Conventions: pixels with integer centres (``ibmgpu.camera``); the lens
model is OpenCV's (k1, k2, p1, p2, k3) on normalised camera coordinates: ``r^2 = x^2 + y^2``,
``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)``,
``y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .errors import InputError
from .optimize import levenberg_marquardt
from .projective import homogeneous, homography_dlt, normalised_dlt, null_vector
from .views import check_flag, check_number


def _image_size(value) -> tuple[int, int]:
    """(width, height) as two whole numbers >= 1, else InputError."""
    wanted = "image_size must be (width, height): two whole numbers of pixels >= 1"
    if isinstance(value, str | bytes) or not hasattr(value, "__len__") or len(value) != 2:
        raise InputError(f"{wanted}, got {value!r}")
    try:
        return tuple(check_number(v, "image_size", at_least=1, whole=True) for v in value)
    except InputError:
        raise InputError(f"{wanted}, got {value!r}") from None


def resection_dlt(X: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(3, 4) projection matrix from N >= 6 world points (N, 3) and their pixels (N, 2), normalised DLT.

    The sign of P (known only up to scale from the DLT) is chosen so that most points have positive depth
    ``P[2] @ [X, 1]``: the points are in front of the camera it describes.

    Raises:
        ValueError: fewer than 6 points, or coplanar / collinear points (P is then not determined).
    """
    try:
        X, pixels = np.asarray(X, np.float64), np.asarray(pixels, np.float64)
    except (TypeError, ValueError):
        raise InputError("X must be (N, 3) world points and pixels (N, 2) pixels, arrays of numbers") from None
    if X.ndim != 2 or X.shape[1] != 3 or pixels.shape != (len(X), 2):
        raise InputError(f"need (N, 3) points and (N, 2) pixels, got {X.shape} and {pixels.shape}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(pixels))):
        raise InputError("the points and pixels must be finite (no NaN or infinity)")
    if len(X) < 6:
        raise InputError(f"resection needs at least 6 correspondences, got {len(X)}")
    centred = X - X.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    if singular[2] <= 1e-9 * singular[0]:
        raise InputError("the 3D points are coplanar (or collinear): DLT resection needs points spanning 3D")
    P = normalised_dlt(X, pixels, (3, 4), "resection")
    P = P / np.linalg.norm(P[2, :3])
    depths = homogeneous(X) @ P[2]
    return -P if np.count_nonzero(depths > 0) < np.count_nonzero(depths < 0) else P


# ---- rotations, distortion, projection ------------------------------------------------------------------------


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the axis-angle vector ``w`` (Rodrigues)."""
    w = np.asarray(w, np.float64)
    angle = np.linalg.norm(w)
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def vector_from_rotation(R: np.ndarray) -> np.ndarray:
    """The axis-angle vector (3,) of a rotation matrix."""
    R = np.asarray(R, np.float64)
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-12:
        return np.zeros(3)
    if np.pi - angle < 1e-6:  # near a half turn: the axis from R + I
        B = (R + np.eye(3)) / 2
        axis = np.sqrt(np.maximum(np.diag(B), 0))
        i = int(np.argmax(axis))
        axis = B[i] / np.sqrt(B[i, i])
        return axis / np.linalg.norm(axis) * angle
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


N_DISTORTION = 5  # k1, k2, p1, p2, k3


def distort(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(N, 2) normalised coordinates through the lens model (module docstring)."""
    k1, k2, p1, p2, k3 = np.pad(np.asarray(dist, np.float64), (0, N_DISTORTION - len(dist)))
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return np.stack(
        [x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y],
        axis=1,
    )


def undistort_points(pixels: np.ndarray, K: np.ndarray, dist: np.ndarray, iterations: int = 50) -> np.ndarray:
    """(N, 2) pixels with the lens distortion removed (same K): the model inverted by fixed-point iteration."""
    pixels = np.asarray(pixels, np.float64)
    iterations = check_number(iterations, "iterations", at_least=0, at_most=100_000, whole=True)
    distorted = (pixels - K[:2, 2]) / np.diag(K)[:2]
    distorted[:, 0] -= K[0, 1] / K[0, 0] * distorted[:, 1]
    xy = distorted.copy()
    for _ in range(iterations):
        xy = xy - (distort(xy, dist) - distorted)
    return xy @ K[:2, :2].T + K[:2, 2]


def undistort_image(image: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The image as the pinhole camera K would see it (same size; bilinear resampling)."""
    from .io._common import Undistorter

    height, width = image.shape[:2]
    return Undistorter(K, dist, width, height).image(np.ascontiguousarray(image))


def project(K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of world points (N, 3) through a camera with lens distortion."""
    camera = np.asarray(X, np.float64) @ R.T + t
    xy = distort(camera[:, :2] / camera[:, 2:3], dist)
    return xy @ K[:2, :2].T + K[:2, 2]


# ---- Zhang's planar calibration --------------------------------------------------------------------------------


def intrinsics_from_homographies(homographies: Sequence[np.ndarray]) -> np.ndarray:
    """Zhang's closed form: K (3, 3) from >= 3 plane-to-image homographies (the image of the absolute conic)."""
    if len(homographies) < 3:
        raise InputError(f"Zhang's closed form needs at least 3 views of the plane, got {len(homographies)}")

    def v(H, i, j):
        h_i, h_j = H[:, i], H[:, j]
        return np.array(
            [
                h_i[0] * h_j[0],
                h_i[0] * h_j[1] + h_i[1] * h_j[0],
                h_i[1] * h_j[1],
                h_i[2] * h_j[0] + h_i[0] * h_j[2],
                h_i[2] * h_j[1] + h_i[1] * h_j[2],
                h_i[2] * h_j[2],
            ]
        )

    rows = []
    for H in homographies:
        H = H / np.linalg.norm(H)
        rows += [v(H, 0, 1), v(H, 0, 0) - v(H, 1, 1)]
    b = null_vector(np.array(rows), 6, "Zhang's closed form (views of the plane too alike?)")
    B11, B12, B22, B13, B23, B33 = b
    v0 = (B12 * B13 - B11 * B23) / (B11 * B22 - B12 * B12)
    lam = B33 - (B13 * B13 + v0 * (B12 * B13 - B11 * B23)) / B11
    if lam / B11 <= 0 or lam * B11 / (B11 * B22 - B12 * B12) <= 0:
        raise InputError("Zhang's closed form found no real focal length: the homographies are inconsistent")
    alpha = np.sqrt(lam / B11)
    beta = np.sqrt(lam * B11 / (B11 * B22 - B12 * B12))
    gamma = -B12 * alpha * alpha * beta / lam
    u0 = gamma * v0 / beta - B13 * alpha * alpha / lam
    return np.array([[alpha, gamma, u0], [0.0, beta, v0], [0.0, 0.0, 1.0]])


def pose_from_homography(K: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the plane z = 0 from its homography and K; R made orthonormal (closest rotation), board in front."""
    M = np.linalg.solve(K, H)
    scale = 1.0 / np.linalg.norm(M[:, 0])
    if M[2, 2] * scale < 0:  # the board's origin must be in front of the camera
        scale = -scale
    r1, r2, t = M[:, 0] * scale, M[:, 1] * scale, M[:, 2] * scale
    U, _, Vt = np.linalg.svd(np.stack([r1, r2, np.cross(r1, r2)], axis=1))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    return R, t


@dataclass
class Calibration:
    """A calibrated camera and its views of the board.

    Attributes:
        K: (3, 3); dist: (5,) k1, k2, p1, p2, k3; rotations, translations: per view (3, 3), (3,) board to camera;
        rms: reprojection RMS over all corners (pixels, as OpenCV reports it); residuals: per view (M, 2);
        image_size: (width, height).
    """

    K: np.ndarray
    dist: np.ndarray
    rotations: list[np.ndarray]
    translations: list[np.ndarray]
    rms: float
    residuals: list[np.ndarray]
    image_size: tuple[int, int]

    def camera(self, view: int) -> Camera:
        """The view's pinhole camera (distortion not included) in the board's frame."""
        width, height = self.image_size
        return Camera(self.K, self.rotations[view], self.translations[view], width=width, height=height)


def _pack(K, dist, rotations, translations, skew: bool) -> np.ndarray:
    intrinsics = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + ([K[0, 1]] if skew else [])
    poses = [np.concatenate([vector_from_rotation(R), t]) for R, t in zip(rotations, translations, strict=True)]
    return np.concatenate([intrinsics, dist, *poses])


def _unpack(x: np.ndarray, n_views: int, skew: bool):
    n_k = 5 if skew else 4
    fx, fy, cx, cy = x[:4]
    K = np.array([[fx, x[4] if skew else 0.0, cx], [0, fy, cy], [0, 0, 1]])
    dist = x[n_k : n_k + N_DISTORTION]
    poses = x[n_k + N_DISTORTION :].reshape(n_views, 6)
    return K, dist, [rotation_from_vector(p[:3]) for p in poses], [p[3:] for p in poses]


def calibrate_planar(
    board: np.ndarray,
    views: Sequence[np.ndarray],
    image_size: tuple[int, int],
    *,
    skew: bool = False,
    max_iterations: int = 100,
) -> Calibration:
    """Zhang's calibration from V >= 3 images of a planar target.

    Args:
        board: (M, 3) target points with z = 0 (e.g. :func:`chessboard_points`). views: V arrays (M, 2) of their
            pixels. image_size: (width, height). skew: estimate K's skew too (default 0, as OpenCV).

    Per view the normalised-DLT homography, K by the closed form, each pose from its homography, then one
    Levenberg-Marquardt over K, the five distortion coefficients and every pose on the reprojection error.
    """
    image_size = _image_size(image_size)
    skew = check_flag(skew, "skew")
    max_iterations = check_number(max_iterations, "max_iterations", at_least=1, whole=True)
    board = np.asarray(board, np.float64)
    if board.ndim != 2 or board.shape[1] != 3 or np.any(np.abs(board[:, 2]) > 0):
        raise InputError("the board must be (M, 3) points on the plane z = 0")
    views = [np.asarray(v, np.float64) for v in views]
    for index, v in enumerate(views):
        if v.shape != (len(board), 2):
            raise InputError(f"view {index}: {v.shape} pixels for a board of {len(board)} points")
    homographies = [homography_dlt(board[:, :2], v) for v in views]
    K = intrinsics_from_homographies(homographies)
    if not skew:
        K[0, 1] = 0.0
    poses = [pose_from_homography(K, H) for H in homographies]
    rotations, translations = [p[0] for p in poses], [p[1] for p in poses]
    observed = np.concatenate(views)

    def residuals(x):
        K_, dist_, Rs, ts = _unpack(x, len(views), skew)
        predicted = np.concatenate([project(K_, dist_, R, t, board) for R, t in zip(Rs, ts, strict=True)])
        return (predicted - observed).ravel()

    x0 = _pack(K, np.zeros(N_DISTORTION), rotations, translations, skew)
    result = levenberg_marquardt(residuals, x0, max_iterations=max_iterations)
    K, dist, rotations, translations = _unpack(result.x, len(views), skew)
    per_view = residuals(result.x).reshape(len(views), len(board), 2)
    rms = float(np.sqrt(np.mean(np.sum(per_view**2, axis=2))))
    return Calibration(K, dist, rotations, translations, rms, list(per_view), tuple(image_size))


def chessboard_points(columns: int, rows: int, square: float = 1.0) -> np.ndarray:
    """(columns * rows, 3) inner-corner positions of a chessboard on z = 0, in OpenCV's corner order."""
    columns = check_number(columns, "columns", at_least=1, whole=True, unit="(inner corners)")
    rows = check_number(rows, "rows", at_least=1, whole=True, unit="(inner corners)")
    square = check_number(square, "square", above=0, unit="(the square's side)")
    grid = np.mgrid[0:columns, 0:rows].T.reshape(-1, 2)
    return np.hstack([grid * square, np.zeros((len(grid), 1))]).astype(np.float64)


def find_chessboard(image: np.ndarray, columns: int, rows: int) -> np.ndarray | None:
    """(columns * rows, 2) sub-pixel inner corners (integer pixel centres), or None when the board is not found."""
    import cv2

    columns = check_number(columns, "columns", at_least=2, whole=True, unit="(inner corners)")
    rows = check_number(rows, "rows", at_least=2, whole=True, unit="(inner corners)")
    grey = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCorners(grey, (columns, rows))
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    corners = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float64)


# ---- resection with refinement, stereo pairs ---------------------------------------------------------------------


def calibrate_from_points(
    X: np.ndarray, pixels: np.ndarray, image_size: tuple[int, int], *, distortion: bool = True
) -> Calibration:
    """One camera from N >= 6 non-coplanar world points (N, 3) and their pixels (N, 2): DLT, RQ into K [R | t],
    then Levenberg-Marquardt over K, R (axis-angle), t and (when ``distortion``) k1, k2, p1, p2, k3."""
    width, height = _image_size(image_size)
    distortion = check_flag(distortion, "distortion")
    P = resection_dlt(X, pixels)  # oriented: the points in front
    start = Camera.from_P(P, width=width, height=height)
    if start.cheirality < 0:
        raise InputError(
            "the DLT found a mirror-image camera (left-handed frame) for these points: check the correspondences"
        )
    n_dist = N_DISTORTION if distortion else 0
    X, pixels = np.asarray(X, np.float64), np.asarray(pixels, np.float64)

    def unpack(x):
        K = np.array([[x[0], x[4], x[2]], [0, x[1], x[3]], [0, 0, 1]])
        dist = np.zeros(N_DISTORTION)
        dist[:n_dist] = x[5 : 5 + n_dist]
        return K, dist, rotation_from_vector(x[5 + n_dist : 8 + n_dist]), x[8 + n_dist :]

    def residuals(x):
        K, dist, R, t = unpack(x)
        return (project(K, dist, R, t, X) - pixels).ravel()

    K0 = start.K
    x0 = np.concatenate(
        [[K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2], K0[0, 1]], np.zeros(n_dist), vector_from_rotation(start.R), start.t]
    )
    result = levenberg_marquardt(residuals, x0)
    K, dist, R, t = unpack(result.x)
    r = residuals(result.x).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum(r**2, axis=1))))
    return Calibration(K, dist, [R], [t], rms, [r], (width, height))


@dataclass
class StereoCalibration:
    """A calibrated pair: the right camera's pose relative to the left, ``x_right = R x_left + t``.

    Attributes:
        left, right: each camera's :class:`Calibration`; R (3, 3), t (3,): the relative pose (board units);
        rms: reprojection RMS over both cameras' corners with the joint poses (pixels).
    """

    left: Calibration
    right: Calibration
    R: np.ndarray
    t: np.ndarray
    rms: float


def calibrate_stereo(
    board: np.ndarray, left_views: Sequence[np.ndarray], right_views: Sequence[np.ndarray], image_size
) -> StereoCalibration:
    """Each camera by :func:`calibrate_planar`, then the relative pose: started from the per-view poses (rotation
    averaged by SVD, translation by the mean) and refined by Levenberg-Marquardt over it and the left board poses
    on both cameras' reprojection errors, intrinsics fixed (OpenCV's ``CALIB_FIX_INTRINSIC``)."""
    if len(left_views) != len(right_views):
        raise InputError(f"{len(left_views)} left views but {len(right_views)} right views: pairs are needed")
    left = calibrate_planar(board, left_views, image_size)
    right = calibrate_planar(board, right_views, image_size)
    relative = [Rr @ Rl.T for Rl, Rr in zip(left.rotations, right.rotations, strict=True)]
    U, _, Vt = np.linalg.svd(np.sum(relative, axis=0))
    R0 = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    t0 = np.mean([tr - R0 @ tl for tl, tr in zip(left.translations, right.translations, strict=True)], axis=0)
    n = len(left_views)
    observed = np.concatenate([np.concatenate(left_views), np.concatenate(right_views)])

    def residuals(x):
        R, t = rotation_from_vector(x[:3]), x[3:6]
        poses = x[6:].reshape(n, 6)
        Rls = [rotation_from_vector(p[:3]) for p in poses]
        predicted_left = [project(left.K, left.dist, Rl, p[3:], board) for Rl, p in zip(Rls, poses, strict=True)]
        predicted_right = [
            project(right.K, right.dist, R @ Rl, R @ p[3:] + t, board) for Rl, p in zip(Rls, poses, strict=True)
        ]
        return (np.concatenate(predicted_left + predicted_right) - observed).ravel()

    x0 = np.concatenate(
        [vector_from_rotation(R0), t0]
        + [np.concatenate([vector_from_rotation(R), t]) for R, t in zip(left.rotations, left.translations, strict=True)]
    )
    result = levenberg_marquardt(residuals, x0)
    rms = float(np.sqrt(np.mean(np.sum(residuals(result.x).reshape(-1, 2) ** 2, axis=1))))
    return StereoCalibration(left, right, rotation_from_vector(result.x[:3]), result.x[3:6], rms)
